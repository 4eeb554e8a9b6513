"""Plane geometry on numpy arrays: angles, frames (Eq. 1), polylines and Frenet projection."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from diffplan.errors import DataError

FloatArray = NDArray[np.float64]

#: most points a resampling may produce: 1000 km of lane at 1 m (a larger count comes from a corrupted
#: polyline, e.g. two points 1e9 m apart, and would allocate gigabytes)
MAX_RESAMPLE_POINTS = 1_000_000


class PolylineSizeError(DataError, ValueError):
    """A resampling that would produce more than ``MAX_RESAMPLE_POINTS`` points (or a non-finite
    polyline). A DataError, so the CLI prints it as one line; a ValueError, so code that guards
    numeric input with ``except ValueError`` catches it too. Loaders re-raise it naming their file."""

    def __init__(self, field: str, value: object, reason: str) -> None:
        super().__init__("<polyline>", field, value, reason)


def wrap_angle(angle: NDArray[np.floating] | float) -> NDArray[np.float64]:
    """Wrap angles to [-pi, pi)."""
    return (np.asarray(angle, dtype=np.float64) + np.pi) % (2.0 * np.pi) - np.pi


def rotation(theta: float) -> FloatArray:
    """2x2 rotation matrix R(theta)."""
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s], [s, c]])


def to_local(points: NDArray[np.floating], origin: NDArray[np.floating], theta: float) -> FloatArray:
    """p~ = R(-theta)(p - origin) for points (..., 2): the frame of a subject at ``origin``."""
    return (np.asarray(points, dtype=np.float64) - origin) @ rotation(theta)


def to_global(points: NDArray[np.floating], origin: NDArray[np.floating], theta: float) -> FloatArray:
    """Inverse of :func:`to_local`."""
    return np.asarray(points, dtype=np.float64) @ rotation(theta).T + origin


def arc_length(polyline: NDArray[np.floating]) -> FloatArray:
    """Cumulative arc length (P,) of a polyline (P, 2), starting at 0."""
    seg = np.linalg.norm(np.diff(polyline, axis=0), axis=-1)
    return np.concatenate([[0.0], np.cumsum(seg)])


def polyline_headings(polyline: NDArray[np.floating]) -> FloatArray:
    """Heading (P,) of each point: the direction of the segment leaving it (the last repeats)."""
    d = np.diff(polyline, axis=0)
    if len(d) == 0:
        return np.zeros(len(polyline))
    h = np.arctan2(d[:, 1], d[:, 0])
    return np.concatenate([h, h[-1:]])


def dedupe_polyline(polyline: NDArray[np.floating], eps: float = 1e-6) -> FloatArray:
    """Drop consecutive points closer than ``eps``."""
    pl = np.asarray(polyline, dtype=np.float64)
    if len(pl) < 2:
        return pl
    keep = np.concatenate([[True], np.linalg.norm(np.diff(pl, axis=0), axis=-1) > eps])
    return pl[keep]


def resample_polyline(polyline: NDArray[np.floating], num_points: int) -> FloatArray:
    """Resample a polyline (P, 2) to ``num_points`` points equally spaced in arc length."""
    if not 1 <= num_points <= MAX_RESAMPLE_POINTS:
        raise PolylineSizeError("num_points", num_points, f"outside [1, {MAX_RESAMPLE_POINTS}]")
    pl = dedupe_polyline(polyline)
    if len(pl) == 1:
        return np.repeat(pl, num_points, axis=0)
    s = arc_length(pl)
    t = np.linspace(0.0, s[-1], num_points)
    return np.stack([np.interp(t, s, pl[:, 0]), np.interp(t, s, pl[:, 1])], axis=-1)


def resample_by_spacing(polyline: NDArray[np.floating], spacing: float) -> FloatArray:
    """Resample a polyline at a fixed arc-length ``spacing`` (the last point is kept).

    Raises PolylineSizeError when that takes more than ``MAX_RESAMPLE_POINTS`` points."""
    pl = dedupe_polyline(polyline)
    if len(pl) == 1:
        return pl
    s = arc_length(pl)
    if not (math.isfinite(spacing) and spacing > 0):
        raise PolylineSizeError("spacing", spacing, "must be a positive finite number of metres")
    if not math.isfinite(s[-1]) or s[-1] / spacing >= MAX_RESAMPLE_POINTS:
        raise PolylineSizeError("length", float(s[-1]), f"resampling every {spacing:g} m would take more than "
                                f"{MAX_RESAMPLE_POINTS} points")
    t = np.arange(0.0, s[-1], spacing)
    if s[-1] - t[-1] > 1e-6:
        t = np.append(t, s[-1])
    return np.stack([np.interp(t, s, pl[:, 0]), np.interp(t, s, pl[:, 1])], axis=-1)


def project_to_polyline(
    points: NDArray[np.floating], polyline: NDArray[np.floating]
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Frenet projection of points (N, 2) onto a polyline (P >= 2, 2).

    Returns ``(s, d, heading)``: arc length of the foot point, signed lateral offset (positive
    to the left of the direction of travel) and the polyline heading at the foot point.
    Points beyond the ends project onto the extended first/last segment.
    """
    pts = np.atleast_2d(np.asarray(points, dtype=np.float64))
    pl = dedupe_polyline(polyline)
    if len(pl) < 2:
        raise ValueError("polyline needs at least two distinct points")
    a, b = pl[:-1], pl[1:]
    ab = b - a
    seg_len = np.linalg.norm(ab, axis=-1)
    s0 = np.concatenate([[0.0], np.cumsum(seg_len)])[:-1]
    ap = pts[:, None, :] - a[None]
    u = np.einsum("nsk,sk->ns", ap, ab) / seg_len**2
    u_in = np.clip(u, 0.0, 1.0)
    foot = a[None] + u_in[..., None] * ab[None]
    dist = np.linalg.norm(pts[:, None, :] - foot, axis=-1)
    seg = np.argmin(dist, axis=1)
    idx = np.arange(len(pts))
    uu = u[idx, seg]
    # allow extrapolation only off the two ends
    uu = np.where((seg == 0) & (uu < 0), uu, np.where((seg == len(ab) - 1) & (uu > 1), uu, u_in[idx, seg]))
    s = s0[seg] + uu * seg_len[seg]
    t = ab[seg] / seg_len[seg, None]
    rel = pts - (a[seg] + uu[:, None] * ab[seg])
    d = t[:, 0] * rel[:, 1] - t[:, 1] * rel[:, 0]
    heading = np.arctan2(t[:, 1], t[:, 0])
    return s, d, heading


def interpolate_pose(polyline: NDArray[np.floating], s: NDArray[np.floating]) -> FloatArray:
    """Poses (N, 3) = (x, y, heading) at arc lengths ``s`` along a polyline (clamped to its ends)."""
    pl = dedupe_polyline(polyline)
    cum = arc_length(pl)
    ss = np.clip(np.asarray(s, dtype=np.float64), 0.0, cum[-1])
    x = np.interp(ss, cum, pl[:, 0])
    y = np.interp(ss, cum, pl[:, 1])
    seg = np.clip(np.searchsorted(cum, ss, side="right") - 1, 0, len(pl) - 2)
    d = pl[seg + 1] - pl[seg]
    return np.stack([x, y, np.arctan2(d[:, 1], d[:, 0])], axis=-1)


def shift_along_heading(poses: NDArray[np.floating], d: float) -> FloatArray:
    """x, y (..., 2) of poses (..., 3) moved ``d`` metres along their headings (e.g. a vehicle's
    rear axle to its box centre)."""
    p = np.asarray(poses, dtype=np.float64)
    return np.stack([p[..., 0] + d * np.cos(p[..., 2]), p[..., 1] + d * np.sin(p[..., 2])], axis=-1)


def box_corners(x: NDArray[np.floating], y: NDArray[np.floating], heading: NDArray[np.floating],
                length: NDArray[np.floating], width: NDArray[np.floating]) -> FloatArray:
    """Corners (..., 4, 2) of oriented boxes centred at (x, y): front-left, rear-left, rear-right, front-right."""
    c, s = np.cos(heading), np.sin(heading)
    hl, hw = np.asarray(length) / 2.0, np.asarray(width) / 2.0
    signs = np.array([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]])
    lon = signs[:, 0] * hl[..., None]
    lat = signs[:, 1] * hw[..., None]
    cx = np.asarray(x)[..., None] + lon * c[..., None] - lat * s[..., None]
    cy = np.asarray(y)[..., None] + lon * s[..., None] + lat * c[..., None]
    return np.stack([cx, cy], axis=-1)
