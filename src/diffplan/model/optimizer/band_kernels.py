"""Banded Cholesky factorisation and solve of many scenes at once, compiled with numba.

LAPACK's ``dpbtrf`` on one scene is bound by the latency of its column-after-column dependency
chain, not by arithmetic: a 320-column band of width 12 takes about as long per column as a whole
batch of scenes would if they advanced together. These kernels do exactly that. The band of
scene b is stored "scene last", ``lanes[c, k, b] = H_b[c + k, c]`` (LAPACK's lower band storage,
transposed so that the scenes are the contiguous axis), and every step of the column recursion
runs over all scenes in one vectorised inner loop. The arithmetic is the unblocked right-looking
Cholesky of LAPACK's ``dpbtf2`` and the two triangular band solves of ``dpbtrs``, in float64.

A scene whose pivot is not positive (or NaN) is flagged as failed; its lane goes on with a unit
pivot so that the others are unaffected, and the caller discards its solution.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numpy.typing import NDArray


@numba.njit(cache=True, nogil=True)
def cholesky_lanes(lanes: NDArray[np.float64]) -> NDArray[np.bool_]:
    """Factor ``lanes`` (n, w, B) in place into L (same storage); returns the failed scenes (B,)."""
    n, width, scenes = lanes.shape
    failed = np.zeros(scenes, dtype=np.bool_)
    inverse = np.empty(scenes)
    for j in range(n):
        for b in range(scenes):
            pivot = lanes[j, 0, b]
            if not pivot > 0.0:
                failed[b] = True
                pivot = 1.0
            pivot = math.sqrt(pivot)
            lanes[j, 0, b] = pivot
            inverse[b] = 1.0 / pivot
        reach = min(width - 1, n - 1 - j)
        for i in range(1, reach + 1):
            for b in range(scenes):
                lanes[j, i, b] *= inverse[b]
        # rank-1 update of the trailing band: H[j + p, j + q] -= L[j + p, j] L[j + q, j], q <= p
        for q in range(1, reach + 1):
            for p in range(q, reach + 1):
                for b in range(scenes):
                    lanes[j + q, p - q, b] -= lanes[j, p, b] * lanes[j, q, b]
    return failed


@numba.njit(cache=True, nogil=True)
def substitute_lanes(lanes: NDArray[np.float64], rhs: NDArray[np.float64]) -> NDArray[np.float64]:
    """x (n, B) with L L^T x = rhs (n, B), L from :func:`cholesky_lanes`."""
    n, width, scenes = lanes.shape
    x = rhs.copy()
    for j in range(n):  # L y = rhs
        for b in range(scenes):
            x[j, b] /= lanes[j, 0, b]
        for i in range(1, min(width - 1, n - 1 - j) + 1):
            for b in range(scenes):
                x[j + i, b] -= lanes[j, i, b] * x[j, b]
    for j in range(n - 1, -1, -1):  # L^T x = y
        for i in range(1, min(width - 1, n - 1 - j) + 1):
            for b in range(scenes):
                x[j, b] -= lanes[j, i, b] * x[j + i, b]
        for b in range(scenes):
            x[j, b] /= lanes[j, 0, b]
    return x


@numba.njit(cache=True, nogil=True)
def gather_lanes(columns: NDArray[np.float64], plan: NDArray[np.int64], width: int, damping: NDArray[np.float64],
                 ellipsoidal: bool, eps: float) -> NDArray[np.float64]:
    """Damped lanes (n, width, B) from the bands' entries ``columns`` (T * 48, B), scenes last.

    ``plan`` (n * width,) holds the row of ``columns`` of each lanes entry, -1 where the entry is
    zero (entry (c, 0) is H[c, c]). The diagonal gets ``damping[b] * H[c, c] + eps`` added
    (ellipsoidal damping) or ``damping[b]``.
    """
    scenes = columns.shape[1]
    n = plan.shape[0] // width
    lanes = np.empty((n, width, scenes))
    for c in range(n):
        for k in range(width):
            src = plan[c * width + k]
            if src < 0:
                lanes[c, k, :] = 0.0
            elif k == 0 and ellipsoidal:
                for b in range(scenes):
                    value = columns[src, b]
                    lanes[c, k, b] = value + (damping[b] * value + eps)
            elif k == 0:
                for b in range(scenes):
                    lanes[c, k, b] = columns[src, b] + damping[b]
            else:
                lanes[c, k, :] = columns[src, :]
    return lanes


@numba.njit(cache=True, nogil=True)
def band_gradient(g: NDArray[np.float64], x: NDArray[np.float64], out: NDArray[np.floating]) -> None:
    """The gradient of a loss w.r.t. the band (B, T, 3, 4, 4) of H from x = H^-1 r, written into ``out``.

    ``g`` = H^-1 dL/dx and ``x``, both (4T, B). Block (i, d) pairs step i with step i + d:
    -(g_i x_{i+d}^T + x_i g_{i+d}^T), halved on the diagonal blocks (d = 0), zero past the horizon.
    """
    scenes, horizon = out.shape[0], out.shape[1]
    for b in range(scenes):
        for i in range(horizon):
            for d in range(3):
                scale = -0.5 if d == 0 else -1.0
                j = i + d
                for r in range(4):
                    for c in range(4):
                        if j < horizon:
                            value = g[4 * i + r, b] * x[4 * j + c, b] + x[4 * i + r, b] * g[4 * j + c, b]
                            out[b, i, d, r, c] = scale * value
                        else:
                            out[b, i, d, r, c] = 0.0
