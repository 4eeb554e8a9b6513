"""A closed-loop run as a self-contained record: what the board draws and MCAP replays.

``diffplan evaluate`` writes one record per scenario, ``OUT/rollouts/<scenario id>.json.gz``,
beside ``summary.json``. A record holds what a person needs to watch the run without the data
set: the ego (box centre, heading, speed), the logged expert, the agents near the ego's path, the
plan the planner returned at every step and the alternatives it weighed (``Trajectory.candidates``),
the traffic-light states, the map around the path (lane centrelines and boundaries, drivable
area, crosswalks, the route), and for a planner with an LLM (M3) every LLM feature update with the
scheduler's complexity score. Everything is in world metres, box centres, headings in radians.

The file is gzip-compressed JSON (no pickle, nothing executed on reading); positions are rounded
to the centimetre (candidates and predictions to 10 cm), finer than any box or lane drawn.
Reading checks every field's type and shape and raises ``DataError`` naming the file, the field
and the value.
"""

from __future__ import annotations

import gzip
import json
import math
import os
import re
import zlib
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import shapely
from numpy.typing import NDArray

from diffplan.errors import DataError
from diffplan.geometry import shift_along_heading
from diffplan.scenario.datatypes import AgentType, LightState

FORMAT = "diffplan.rollout/1"
#: map pieces and agents are kept within this distance (m) of the ego's driven path or the expert's
MARGIN_M = 60.0
#: every PLAN_STRIDE-th point of a plan is kept (0.4 s apart at 0.1 s), every CANDIDATE_STRIDE-th
#: of a candidate (0.8 s; candidates are most of a record, and drawn thin)
PLAN_STRIDE = 4
CANDIDATE_STRIDE = 8
#: at most this many candidates per step are kept (best first)
MAX_CANDIDATES = 8
#: the predicted futures of at most this many agents per step (the model's nearest), every
#: PREDICTION_STRIDE-th point (1 s apart)
MAX_PREDICTED = 10
PREDICTION_STRIDE = 10
#: the largest record read back (bytes, decompressed): a 15 s run with 300 agents is about 1 MB
MAX_BYTES = 64 * 1024 * 1024
#: the columns of ``Rollout.semantic``
SEMANTIC_COLUMNS = ("step", "complexity", "reuse_frames", "llm_ms", "norm")

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class MapLayer:
    """The map around a run: each entry a polyline or ring (N, 2) in world metres."""

    centerlines: tuple[FloatArray, ...] = ()
    boundaries: tuple[FloatArray, ...] = ()
    drivable: tuple[FloatArray, ...] = ()  # exterior rings of the drivable area's pieces
    crosswalks: tuple[FloatArray, ...] = ()
    route: tuple[FloatArray, ...] = ()  # centrelines of the route's lanes
    stop_lines: tuple[FloatArray, ...] = ()  # (2, 2) across the entry of each signalled lane (``Rollout.lights``)


@dataclass(frozen=True, eq=False)
class Rollout:
    """One scenario run by one planner in one mode.

    times (T,) s since the start; ego (T, 4) box-centre x, y, heading, speed; ego_size (length,
    width); expert (T, 2) the logged ego's box centre (NaN where not logged); agents (N, T, 3)
    box-centre x, y, heading (NaN where the agent is not observed), agent_ids (N,), agent_types
    (N,) ``AgentType`` values, agent_size (N, 2) length, width; plans (S, P, 2) the box-centre path
    the planner returned at step k (S = T - 1 executed steps; NaN-padded), candidates (S, C, P', 2)
    its alternatives, best first (NaN-padded; C = 0 for a planner that shows none); predictions
    (S, A, Q, 2) the agents' futures the planner predicted at step k (box centres, NaN-padded; A = 0
    for a planner that predicts none) and prediction_types (S, A) their ``AgentType`` (-1: padding);
    lights (T, L) ``LightState`` at ``map.stop_lines`` per step; semantic (U, 5) one row per LLM
    feature update (``planning.interface.SemanticUpdate``): the step k it was made for, the
    complexity C_t, the reuse interval K (frames), the LLM's time (ms), the feature's norm (U = 0
    for a planner without an LLM, and in records written before the field existed).
    """

    scenario_id: str
    scenario_type: str
    source: str
    planner: str
    mode: str
    score: float
    failure: str
    times: FloatArray
    ego: FloatArray
    ego_size: tuple[float, float]
    expert: FloatArray
    agent_ids: tuple[str, ...]
    agent_types: NDArray[np.int64]
    agent_size: FloatArray
    agents: FloatArray
    plans: FloatArray
    candidates: FloatArray
    predictions: FloatArray
    prediction_types: NDArray[np.int64]
    lights: NDArray[np.int64]
    map: MapLayer
    semantic: FloatArray = field(default_factory=lambda: np.zeros((0, len(SEMANTIC_COLUMNS))))

    @property
    def num_steps(self) -> int:
        return int(self.times.shape[0])


# ----------------------------------------------------------------------------- from a run
def _pad(paths: Sequence[FloatArray], length: int) -> FloatArray:
    out = np.full((len(paths), length, 2), np.nan)
    for i, p in enumerate(paths):
        out[i, : min(length, len(p))] = p[:length]
    return out


def _near(points: FloatArray, anchor: FloatArray, margin: float) -> bool:
    """Whether any point (N, 2) lies within ``margin`` of the anchor path (M, 2) (finite points only)."""
    pts = points[np.isfinite(points).all(axis=-1)]
    if not len(pts) or not len(anchor):
        return False
    lo, hi = anchor.min(axis=0) - margin, anchor.max(axis=0) + margin
    box = (pts >= lo).all(axis=-1) & (pts <= hi).all(axis=-1)
    if not box.any():
        return False
    d2 = ((pts[box, None, :] - anchor[None, ::5, :]) ** 2).sum(-1)
    return bool(d2.min() <= (margin + 5.0) ** 2)  # the anchor thinned to every 5th point (< 5 m apart)


def from_run(run: Any, result: Any) -> Rollout:
    """The record of ``run`` (``sim.simulator.RunResult``) scored as ``result`` (``ScenarioResult``)."""
    log = run.log
    scn = log.scenario
    vehicle = log.vehicle
    d = vehicle.rear_axle_to_center
    ego = log.ego
    centre = ego.center(vehicle)
    ego_rows = np.column_stack([centre, ego.heading, ego.speed])
    expert_states = log.expert()
    expert = expert_states.center(vehicle)
    s0, t = scn.current_step, log.num_steps
    ok = scn.tracks.valid[scn.ego_index, s0: s0 + t] if scn.ego_id is not None else np.zeros(t, bool)
    expert = np.where(ok[: len(expert), None], expert, np.nan)
    anchor = np.concatenate([centre, expert[np.isfinite(expert).all(axis=-1)]])

    a = log.agents
    keep: list[int] = []
    for r in range(a.num_agents):
        v = a.valid[r]
        if v.any() and _near(np.column_stack([a.x[r, v], a.y[r, v]]), anchor, MARGIN_M):
            keep.append(r)
    rows = np.asarray(keep, dtype=np.intp)
    agents = np.stack([a.x[rows], a.y[rows], a.heading[rows]], axis=-1) if len(rows) else np.zeros((0, t, 3))
    agents = np.where(a.valid[rows][..., None], agents, np.nan) if len(rows) else agents
    size = np.column_stack([np.nanmedian(np.where(a.valid[rows], a.length[rows], np.nan), axis=1),
                            np.nanmedian(np.where(a.valid[rows], a.width[rows], np.nan), axis=1)]) \
        if len(rows) else np.zeros((0, 2))

    plans_xy = [shift_along_heading(p.poses, d)[PLAN_STRIDE - 1:: PLAN_STRIDE] for p in run.plans]
    plans = _pad(plans_xy, max((len(p) for p in plans_xy), default=0))
    cands: list[list[FloatArray]] = []
    for p in run.plans:
        step = np.zeros((0, 0, 3)) if p.candidates is None else np.asarray(p.candidates, np.float64)[:MAX_CANDIDATES]
        cands.append([shift_along_heading(ci, d)[CANDIDATE_STRIDE - 1:: CANDIDATE_STRIDE] for ci in step])
    width = max((len(c) for c in cands), default=0)
    length = max((len(ci) for c in cands for ci in c), default=0)
    candidates = np.full((len(cands), width, length, 2), np.nan)
    for k, kept in enumerate(cands):
        if kept:
            candidates[k, : len(kept)] = _pad(kept, length)

    predictions, prediction_types = _predictions(run.plans)
    semantic = np.array([(k, u.complexity, u.reuse_frames, u.llm_ms, u.norm) for k, p in enumerate(run.plans)
                         if (u := p.semantic) is not None], dtype=np.float64).reshape(-1, len(SEMANTIC_COLUMNS))
    layer, light_ids = _map_layer(scn, anchor)
    tl = scn.traffic_lights
    lights = np.array([[int(tl.state_at(lid, s0 + k)) for lid in light_ids] for k in range(t)],
                      dtype=np.int64).reshape(t, len(light_ids))
    types = np.asarray(a.types[rows], dtype=np.int64) if len(rows) else np.zeros(0, np.int64)
    meta = scn.metadata
    return Rollout(scenario_id=scn.id, scenario_type=meta.scenario_type, source=meta.source, planner=log.planner,
                   mode=log.mode, score=float(result.score), failure=str(result.failure),
                   times=np.asarray(log.timestamps, np.float64), ego=ego_rows,
                   ego_size=(float(vehicle.length), float(vehicle.width)), expert=expert,
                   agent_ids=tuple(str(i) for i in a.ids[rows]), agent_types=types, agent_size=size,
                   agents=agents, plans=plans, candidates=candidates, predictions=predictions,
                   prediction_types=prediction_types, lights=lights, map=layer, semantic=semantic)


def _predictions(plans: Sequence[Any]) -> tuple[FloatArray, NDArray[np.int64]]:
    """Every step's predicted agent futures (S, A, Q, 2) and their types (S, A), padded."""
    kept = [(p.predictions.xy[:MAX_PREDICTED, PREDICTION_STRIDE - 1:: PREDICTION_STRIDE],
             p.predictions.types[:MAX_PREDICTED]) if p.predictions is not None else (np.zeros((0, 0, 2)), np.zeros(0))
            for p in plans]
    a = max((len(t) for _, t in kept), default=0)
    q = max((xy.shape[1] for xy, _ in kept), default=0)
    xy_out = np.full((len(plans), a, q, 2), np.nan)
    types_out = np.full((len(plans), a), -1, dtype=np.int64)
    for k, (xy, types) in enumerate(kept):
        xy_out[k, : xy.shape[0], : xy.shape[1]] = xy
        types_out[k, : len(types)] = types
    return xy_out, types_out


def _map_layer(scn: Any, anchor: FloatArray) -> tuple[MapLayer, list[str]]:
    """The map pieces near the anchor path and the ids of the signalled lanes among them."""
    lane_map = scn.map
    lo, hi = anchor.min(axis=0) - MARGIN_M, anchor.max(axis=0) + MARGIN_M
    window = shapely.box(lo[0], lo[1], hi[0], hi[1])
    ids = [lid for lid in lane_map.lane_ids if _near(lane_map.lanes[lid].centerline, anchor, MARGIN_M)]
    route = set(scn.route)
    lit = set(scn.traffic_lights.lane_ids)
    light_ids = [lid for lid in ids if lid in lit]
    area = lane_map.drivable_area.intersection(window)
    pieces = list(area.geoms) if hasattr(area, "geoms") else [area]
    rings = tuple(np.asarray(p.exterior.coords, np.float64) for p in pieces
                  if isinstance(p, shapely.Polygon) and not p.is_empty)
    crosswalks = tuple(np.asarray(c, np.float64) for c in lane_map.crosswalks if _near(np.asarray(c), anchor, MARGIN_M))
    lanes = [lane_map.lanes[lid] for lid in ids]
    stops = tuple(np.stack([lane_map.lanes[lid].left_boundary[0, :2], lane_map.lanes[lid].right_boundary[0, :2]])
                  for lid in light_ids)  # a signal controls the lane from its entry: the stop line
    layer = MapLayer(centerlines=tuple(ln.centerline[:, :2] for ln in lanes),
                     boundaries=tuple(b[:, :2] for ln in lanes for b in (ln.left_boundary, ln.right_boundary)),
                     drivable=rings, crosswalks=crosswalks,
                     route=tuple(lane_map.lanes[lid].centerline[:, :2] for lid in ids if lid in route),
                     stop_lines=stops)
    return layer, light_ids


# ----------------------------------------------------------------------------- JSON
def _encode(a: NDArray[Any], digits: int) -> Any:
    """An array as nested lists, NaN as null, rounded to ``digits`` decimals."""
    r = np.round(np.asarray(a, np.float64), digits)
    obj = r.astype(object)
    obj[~np.isfinite(r)] = None
    return obj.tolist()


def as_dict(r: Rollout) -> dict[str, Any]:
    m = r.map
    return {
        "format": FORMAT, "scenario_id": r.scenario_id, "scenario_type": r.scenario_type, "source": r.source,
        "planner": r.planner, "mode": r.mode, "score": r.score, "failure": r.failure,
        "times": _encode(r.times, 3), "ego": _encode(r.ego, 3), "ego_size": [round(v, 3) for v in r.ego_size],
        "expert": _encode(r.expert, 2), "agent_ids": list(r.agent_ids), "agent_types": r.agent_types.tolist(),
        "agent_size": _encode(r.agent_size, 2), "agents": _encode(r.agents, 3), "plans": _encode(r.plans, 2),
        "candidates": _encode(r.candidates, 1), "predictions": _encode(r.predictions, 1),
        "prediction_types": r.prediction_types.tolist(), "lights": r.lights.tolist(),
        "semantic": _encode(r.semantic, 3),
        "map": {k: [_encode(p, 2) for p in getattr(m, k)] for k in MapLayer.__dataclass_fields__},
    }


def safe_name(scenario_id: str) -> str:
    """A file name for a scenario id (ids are ASCII words and dashes; anything else becomes ``_``)."""
    name = re.sub(r"[^A-Za-z0-9._-]", "_", scenario_id).lstrip(".")
    return name[:200] or "_"


def write(r: Rollout, path: str | Path) -> Path:
    """Write atomically (a partial file never carries the final name)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    data = json.dumps(as_dict(r), separators=(",", ":"), allow_nan=False).encode()
    with gzip.open(tmp, "wb", compresslevel=6) as f:
        f.write(data)
    os.replace(tmp, path)
    return path


def read(path: str | Path) -> Rollout:
    """A record written by ``write``; a damaged or foreign file raises ``DataError``."""
    path = Path(path)
    try:
        with gzip.open(path, "rb") as f:
            raw = f.read(MAX_BYTES + 1)
    except (OSError, EOFError, zlib.error) as exc:
        raise DataError(path, "file", path.name, f"not a readable gzip file ({exc})") from None
    if len(raw) > MAX_BYTES:
        raise DataError(path, "file", path.name, f"more than {MAX_BYTES} bytes decompressed")
    try:
        data = json.loads(raw)
    except (ValueError, RecursionError) as exc:
        raise DataError(path, "file", path.name, f"not JSON ({exc})") from None
    if not isinstance(data, dict):
        raise DataError(path, "file", type(data).__name__, "not a JSON object")
    return _parse(path, data)


class _Fields:
    """Typed access to a record's fields, each error naming the file and the field."""

    def __init__(self, path: Path, data: dict[str, Any]) -> None:
        self.path, self.data = path, data

    def get(self, key: str) -> Any:
        if key not in self.data:
            raise DataError(self.path, key, None, "missing")
        return self.data[key]

    def text(self, key: str) -> str:
        v = self.get(key)
        if not isinstance(v, str):
            raise DataError(self.path, key, v, "not a string")
        return v

    def number(self, key: str) -> float:
        v = self.get(key)
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise DataError(self.path, key, v, "not a finite number")
        return float(v)

    def array(self, key: str, value: Any, shape: tuple[int | None, ...], dtype: type = np.float64) -> NDArray[Any]:
        """``value`` as an array of ``shape`` (None: any size); null entries become NaN."""
        try:
            a = np.array(value, dtype=np.float64 if dtype is np.float64 else object)
            if dtype is not np.float64:
                if a.size and not all(isinstance(x, int) and not isinstance(x, bool) for x in a.reshape(-1)):
                    raise ValueError("not integers")
                a = a.astype(np.int64)
        except (TypeError, ValueError, OverflowError, RecursionError) as exc:
            raise DataError(self.path, key, _short(value), f"not a numeric array ({exc})") from None
        target = tuple(0 if n is None else n for n in shape)
        if a.size == 0 and a.ndim < len(shape) and 0 in target and a.shape == target[: a.ndim]:
            a = a.reshape(target)  # JSON cannot say the shape of an empty array: [] or [[], []]
        if a.ndim != len(shape) or any(n is not None and n != m for n, m in zip(shape, a.shape, strict=True)):
            want = "(" + ", ".join("*" if n is None else str(n) for n in shape) + ")"
            raise DataError(self.path, key, a.shape, f"shape is not {want}")
        return a


def _short(value: Any) -> Any:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _parse(path: Path, data: dict[str, Any]) -> Rollout:
    f = _Fields(path, data)
    if f.get("format") != FORMAT:
        raise DataError(path, "format", data.get("format"), f"not {FORMAT}")
    times = f.array("times", f.get("times"), (None,))
    t = len(times)
    if t < 1 or not np.isfinite(times).all() or (np.diff(times) <= 0).any():
        raise DataError(path, "times", _short(f.get("times")), "not increasing finite times")
    ego = f.array("ego", f.get("ego"), (t, 4))
    if not np.isfinite(ego).all():
        raise DataError(path, "ego", "NaN", "the ego has a state at every step")
    size = f.array("ego_size", f.get("ego_size"), (2,))
    ids = f.get("agent_ids")
    if not isinstance(ids, list) or not all(isinstance(i, str) for i in ids):
        raise DataError(path, "agent_ids", _short(ids), "not a list of strings")
    n = len(ids)
    types = f.array("agent_types", f.get("agent_types"), (n,), np.int64)
    known = {int(v) for v in AgentType}
    bad = [int(v) for v in types if int(v) not in known]
    if bad:
        raise DataError(path, "agent_types", bad[0], f"not an AgentType ({sorted(known)})")
    agents = f.array("agents", f.get("agents"), (n, t, 3))
    plans = f.array("plans", f.get("plans"), (None, None, 2))
    s = plans.shape[0]
    if s > max(t - 1, 0):
        raise DataError(path, "plans", plans.shape, f"more plans than the {t - 1} executed steps")
    candidates = f.array("candidates", f.get("candidates"), (s, None, None, 2))
    predictions = f.array("predictions", f.get("predictions"), (s, None, None, 2))
    prediction_types = f.array("prediction_types", f.get("prediction_types"), (s, predictions.shape[1]), np.int64)
    bad = [int(v) for v in prediction_types.reshape(-1) if int(v) != -1 and int(v) not in known]
    if bad:
        raise DataError(path, "prediction_types", bad[0], f"not an AgentType ({sorted(known)}) or -1")
    lights = f.array("lights", f.get("lights"), (t, None), np.int64)
    layer = f.get("map")
    if not isinstance(layer, dict):
        raise DataError(path, "map", _short(layer), "not an object")
    pieces: dict[str, tuple[FloatArray, ...]] = {}
    for key in MapLayer.__dataclass_fields__:
        items = layer.get(key, [])
        if not isinstance(items, list):
            raise DataError(path, f"map.{key}", _short(items), "not a list of polylines")
        pieces[key] = tuple(f.array(f"map.{key}[{i}]", v, (None, 2)) for i, v in enumerate(items))
    states = {int(v) for v in LightState}
    odd = [int(v) for v in lights.reshape(-1) if int(v) not in states]
    if odd:
        raise DataError(path, "lights", odd[0], f"not a LightState ({sorted(states)})")
    if lights.shape[1] != len(pieces["stop_lines"]):
        raise DataError(path, "lights", lights.shape, f"not one column per stop line ({len(pieces['stop_lines'])})")
    semantic = _semantic(f, s)
    return Rollout(scenario_id=f.text("scenario_id"), scenario_type=f.text("scenario_type"), source=f.text("source"),
                   planner=f.text("planner"), mode=f.text("mode"), score=f.number("score"), failure=f.text("failure"),
                   times=times, ego=ego, ego_size=(float(size[0]), float(size[1])),
                   expert=f.array("expert", f.get("expert"), (t, 2)), agent_ids=tuple(ids), agent_types=types,
                   agent_size=f.array("agent_size", f.get("agent_size"), (n, 2)), agents=agents, plans=plans,
                   candidates=candidates, predictions=predictions, prediction_types=prediction_types, lights=lights,
                   map=MapLayer(**pieces), semantic=semantic)


def _semantic(f: _Fields, steps: int) -> FloatArray:
    """The LLM updates (absent in records of planners without an LLM written before the field)."""
    value = f.data.get("semantic", [])
    a = f.array("semantic", value, (None, len(SEMANTIC_COLUMNS)))
    if not np.isfinite(a).all():
        raise DataError(f.path, "semantic", _short(value), "not finite numbers")
    k = a[:, 0]
    if ((k != np.round(k)) | (k < 0) | (k >= steps)).any() or (np.diff(k) <= 0).any():
        raise DataError(f.path, "semantic", _short(value), f"steps are not increasing integers below {steps}")
    if (a[:, 2] < 1).any() or (a[:, 2] != np.round(a[:, 2])).any():
        raise DataError(f.path, "semantic", _short(value), "reuse_frames are not integers >= 1")
    return a
