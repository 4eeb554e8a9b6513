"""Refinement problems built from the real Argoverse 2 forecasting sample (CC BY-NC-SA 4.0).

Read directly with pyarrow/json (not through the diffplan loaders, which are written separately):

- ego = the AV track; "predicted" agents = the other vehicle/bus tracks' logged futures;
- reference line = the lane the AV is on at the current step (nearest vehicle-lane centreline with
  a compatible heading), one predecessor when the AV is near its start, then successors (the one
  the AV later drives on, else the straightest) up to 150 m ahead, resampled at 1 m;
- everything in the AV's frame at the current step; init = the AV's logged future plus smooth
  seeded noise so the solver has work to do.

AV2 maps carry no speed limits: every reference point gets 25 mph (11.176 m/s), a common urban
default in Austin. AV2 tracks carry no sizes: vehicles are 4.5 x 2.0 m, buses 12.0 x 2.6 m.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import torch
from numpy.typing import NDArray

from diffplan.geometry import polyline_headings, project_to_polyline, resample_by_spacing, to_local, wrap_angle
from diffplan.model.optimizer import RefinementProblem

SCENARIO_DIR = "av2/forecasting_0a1e6f0a"
SPEED_LIMIT = 11.176
HORIZON = 80
AGENT_SIZES = {"vehicle": (4.5, 2.0), "bus": (12.0, 2.6)}
LOOK_BEHIND, LOOK_AHEAD = 10.0, 150.0

F = NDArray[np.float64]


@dataclass(frozen=True)
class Track:
    kind: str
    xy: F  # (S, 2) city frame
    heading: F  # (S,)
    speed: F  # (S,)
    valid: NDArray[np.bool_]  # (S,)


@dataclass(frozen=True)
class Lane:
    centre: F  # (K, 2)
    successors: tuple[str, ...]
    predecessors: tuple[str, ...]


@dataclass(frozen=True)
class Log:
    tracks: dict[str, Track]
    lanes: dict[str, Lane]


@dataclass(frozen=True)
class RealScenes:
    problem: RefinementProblem
    expert: torch.Tensor  # (B, T, 4) the AV's logged future in its frame


@lru_cache(maxsize=2)
def load_log(data_root: Path) -> Log:
    folder = data_root / SCENARIO_DIR
    table = pq.read_table(next(folder.glob("scenario_*.parquet"))).to_pydict()
    steps = int(max(table["timestep"])) + 1
    rows: dict[str, list[int]] = {}
    for i, tid in enumerate(table["track_id"]):
        rows.setdefault(tid, []).append(i)
    tracks = {}
    for tid, idx in rows.items():
        xy, heading, speed = np.zeros((steps, 2)), np.zeros(steps), np.zeros(steps)
        valid = np.zeros(steps, dtype=bool)
        for i in idx:
            t = int(table["timestep"][i])
            xy[t] = table["position_x"][i], table["position_y"][i]
            heading[t] = table["heading"][i]
            speed[t] = math.hypot(table["velocity_x"][i], table["velocity_y"][i])
            valid[t] = True
        tracks[tid] = Track(table["object_type"][idx[0]], xy, heading, speed, valid)
    archive = json.loads(next(folder.glob("log_map_archive_*.json")).read_text())
    lanes = {
        str(lid): Lane(np.array([[p["x"], p["y"]] for p in seg["centerline"]]),
                       tuple(str(s) for s in seg["successors"]), tuple(str(s) for s in seg["predecessors"]))
        for lid, seg in archive["lane_segments"].items()
        if seg["lane_type"] in ("VEHICLE", "BUS")
    }
    return Log(tracks, lanes)


def _lane_cost(lane: Lane, xy: F, heading: float) -> float:
    s, d, h = project_to_polyline(xy[None], lane.centre)
    within = -1.0 <= s[0] <= float(np.linalg.norm(np.diff(lane.centre, axis=0), axis=1).sum()) + 1.0
    if not within or abs(float(wrap_angle(h[0] - heading))) > math.pi / 2:
        return math.inf
    return abs(float(d[0]))


def _matched_lane(log: Log, xy: F, heading: float) -> str:
    return min(log.lanes, key=lambda lid: _lane_cost(log.lanes[lid], xy, heading))


def _lane_sequence(log: Log, av: Track, step: int) -> list[str]:
    later = {_matched_lane(log, av.xy[t], float(av.heading[t])) for t in range(step, len(av.valid), 5)
             if av.valid[t]}
    earlier = [_matched_lane(log, av.xy[t], float(av.heading[t])) for t in range(0, step) if av.valid[t]]
    start = _matched_lane(log, av.xy[step], float(av.heading[step]))
    seq = [start]
    s_ego, _, _ = project_to_polyline(av.xy[step][None], log.lanes[start].centre)
    preds = [p for p in log.lanes[start].predecessors if p in log.lanes]
    if s_ego[0] < LOOK_BEHIND and preds:
        seq.insert(0, next((p for p in reversed(earlier) if p in preds), preds[0]))
    length = 0.0
    while length < LOOK_AHEAD + LOOK_BEHIND:
        succ = [s for s in log.lanes[seq[-1]].successors if s in log.lanes and s not in seq]
        if not succ:
            break
        seq.append(next((s for s in succ if s in later), min(succ, key=lambda s: _turn(log, seq[-1], s))))
        length += float(np.linalg.norm(np.diff(log.lanes[seq[-1]].centre, axis=0), axis=1).sum())
    return seq


def _turn(log: Log, a: str, b: str) -> float:
    ha = polyline_headings(log.lanes[a].centre)[-2]
    hb = polyline_headings(log.lanes[b].centre)[-2]
    return abs(float(wrap_angle(hb - ha)))


def _reference(log: Log, av: Track, step: int) -> F:
    """(P, 2) reference polyline in the AV frame, 1 m spacing, from 10 m behind to 150 m ahead."""
    centre = np.concatenate([log.lanes[lid].centre for lid in _lane_sequence(log, av, step)])
    local = resample_by_spacing(to_local(centre, av.xy[step], float(av.heading[step])), 1.0)
    if len(local) > 2 and np.linalg.norm(local[-1] - local[-2]) < 0.5:
        # resampling leaves a stub last segment; its direction defines the extension beyond the end
        local = np.delete(local, -2, axis=0)
    s, _, _ = project_to_polyline(np.zeros((1, 2)), local)
    keep = int(max(s[0] - LOOK_BEHIND, 0.0)), int(s[0] + LOOK_AHEAD) + 1
    return local[keep[0] : keep[1]]


def _ego_states(av: Track, step: int, times: NDArray[np.int64]) -> F:
    xy = to_local(av.xy[times], av.xy[step], float(av.heading[step]))
    heading = wrap_angle(av.heading[times] - av.heading[step])
    return np.concatenate([xy, heading[:, None], av.speed[times, None]], axis=1)


def _agents(log: Log, step: int, max_agents: int) -> tuple[F, F, NDArray[np.bool_]]:
    av = log.tracks["AV"]
    future = np.arange(step + 1, step + 1 + HORIZON)
    rows = []
    for tid, tr in log.tracks.items():
        if tid == "AV" or tr.kind not in AGENT_SIZES or not tr.valid[future].any():
            continue
        xy = to_local(tr.xy[future], av.xy[step], float(av.heading[step]))
        heading = wrap_angle(tr.heading[future] - av.heading[step])
        mask = tr.valid[future]
        reach = float(np.linalg.norm(xy[mask], axis=1).min())
        rows.append((reach, np.concatenate([xy, heading[:, None]], axis=1), AGENT_SIZES[tr.kind], mask))
    rows.sort(key=lambda r: r[0])
    rows = rows[:max_agents]
    xyh = np.zeros((max_agents, HORIZON, 3))
    size = np.ones((max_agents, 2))
    mask = np.zeros((max_agents, HORIZON), dtype=bool)
    for i, (_, pose, dims, valid) in enumerate(rows):
        xyh[i], size[i], mask[i] = np.where(valid[:, None], pose, 0.0), dims, valid
    return xyh, size, mask


def smooth_noise(seed: int, scale: float = 1.0) -> F:
    """(T, 4) smooth perturbation: three low-frequency sines per channel, zero at t = 0."""
    rng = np.random.default_rng(seed)
    t = np.arange(1, HORIZON + 1) / HORIZON
    sigma = scale * np.array([1.0, 1.0, 0.05, 0.5])  # x, y (m), heading (rad), speed (m/s)
    out = np.zeros((HORIZON, 4))
    for freq in (1, 2, 3):
        amp = rng.normal(0.0, 1.0, 4) * sigma / math.sqrt(3.0)
        phase = rng.uniform(0.0, 2.0 * math.pi, 4)
        out += amp * (np.sin(math.pi * freq * t[:, None] + phase) - np.sin(phase))
    return out


def build_scenes(data_root: Path, current_steps: tuple[int, ...] = (10, 15, 20, 25, 29),
                 seeds: tuple[int, ...] = (0,), noise: float = 1.0, max_agents: int = 16,
                 dtype: torch.dtype = torch.float64) -> RealScenes:
    """One scene per (seed, current step), seed-major. Current steps must leave 80 future steps."""
    log = load_log(data_root)
    av = log.tracks["AV"]
    per_step = []
    for step in current_steps:
        if step + HORIZON >= len(av.valid):
            raise ValueError(f"current step {step} leaves fewer than {HORIZON} future steps")
        ref = _reference(log, av, step)
        expert = _ego_states(av, step, np.arange(step + 1, step + 1 + HORIZON))
        current = _ego_states(av, step, np.array([step]))[0]
        per_step.append((ref, expert, current, *_agents(log, step, max_agents)))
    p_max = max(len(r[0]) for r in per_step)
    keys = ("init", "current", "xy", "heading", "mask", "axyh", "asize", "amask", "expert")
    fields: dict[str, list[NDArray[np.float64] | NDArray[np.bool_]]] = {k: [] for k in keys}
    for seed in seeds:
        for i, (ref, expert, current, axyh, asize, amask) in enumerate(per_step):
            pad = p_max - len(ref)
            fields["xy"].append(np.concatenate([ref, np.zeros((pad, 2))]))
            fields["heading"].append(np.concatenate([polyline_headings(ref), np.zeros(pad)]))
            fields["mask"].append(np.arange(p_max) < len(ref))
            fields["init"].append(expert + smooth_noise(1000 * seed + i, noise))
            fields["current"].append(current)
            fields["expert"].append(expert)
            fields["axyh"].append(axyh)
            fields["asize"].append(asize)
            fields["amask"].append(amask)

    def stack(key: str, kind: torch.dtype = dtype) -> torch.Tensor:
        return torch.as_tensor(np.stack(fields[key]), dtype=kind)

    mask = stack("mask", torch.bool)
    problem = RefinementProblem(
        init=stack("init"), current=stack("current"), ref_xy=stack("xy"), ref_heading=stack("heading"),
        ref_speed_limit=torch.where(mask, SPEED_LIMIT, 0.0).to(dtype), ref_mask=mask, agent_xyh=stack("axyh"),
        agent_size=stack("asize"), agent_mask=stack("amask", torch.bool),
    )
    return RealScenes(problem=problem, expert=stack("expert"))
