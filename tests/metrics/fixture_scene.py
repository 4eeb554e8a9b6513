"""Read one of nuPlan's metric test scenes (JSON) into a SimulationLog.

Conventions are nuPlan's (``metrics/utils/testing_utils.py::setup_history`` and
``utils/serialization/from_scene.py``): the ego ``pose`` is the rear axle (x, y, heading) and its
``velocity`` / ``acceleration`` are rear-axle body-frame vectors, with zero angular velocity and
acceleration; an agent ``box.pose`` is the box centre, ``box.size`` is [width, length] (default
[0.5, 0.5]) and ``speed`` is the magnitude of its velocity, taken along its heading here (nuPlan
stores (speed, 0); its metrics only read the magnitude). ``vehicles`` / ``bicycles`` /
``pedestrians`` become VEHICLE / CYCLIST / PEDESTRIAN; ``genericobjects`` are ignored, as nuPlan's
loader ignores them. Track ids are the JSON ids as strings. The Las Vegas map is not available:
the log gets the lane map it is given (empty by default).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from diffplan.errors import DataError
from diffplan.scenario.datatypes import AgentTracks, AgentType, Lane, LaneMap, Metadata, Scenario
from diffplan.sim.datatypes import EgoStates, SimulationLog, VehicleParameters

CATEGORIES = {"vehicles": AgentType.VEHICLE, "bicycles": AgentType.CYCLIST, "pedestrians": AgentType.PEDESTRIAN}

Expected = tuple[tuple[str, float], ...]


@dataclass(frozen=True, eq=False)
class FixtureScene:
    """A parsed fixture: the log, nuPlan's expected (type, value) statistics per result in
    nuPlan's order, the expected time-series values of the first result (if any) and the
    fixture's metric parameters."""

    path: Path
    log: SimulationLog
    expected: tuple[Expected, ...]
    expected_series: tuple[float, ...] | None
    metric_parameters: Mapping[str, float]


def _get(d: Mapping[str, Any], key: str, path: Path, where: str) -> Any:
    if not isinstance(d, Mapping) or key not in d:
        raise DataError(path, f"{where}.{key}", None, "missing field")
    return d[key]


def _vector(v: Any, n: int, path: Path, field: str) -> list[float]:
    if not isinstance(v, list) or len(v) != n or not all(isinstance(x, int | float) for x in v):
        raise DataError(path, field, v, f"expected {n} numbers")
    return [float(x) for x in v]


def _ego(states: list[Mapping[str, Any]], path: Path) -> tuple[EgoStates, NDArray[np.float64]]:
    rows = []
    for k, s in enumerate(states):
        where = f"ego[{k}]"
        pose = _vector(_get(s, "pose", path, where), 3, path, f"{where}.pose")
        vel = _vector(_get(s, "velocity", path, where), 2, path, f"{where}.velocity")
        acc = _vector(_get(s, "acceleration", path, where), 2, path, f"{where}.acceleration")
        rows.append((*pose, *vel, *acc, float(_get(s, "time_us", path, where))))
    a = np.array(rows, dtype=np.float64)
    zeros = np.zeros(len(a))
    ego = EgoStates(x=a[:, 0], y=a[:, 1], heading=a[:, 2], vx=a[:, 3], vy=a[:, 4], ax=a[:, 5], ay=a[:, 6],
                    yaw_rate=zeros, steering_angle=zeros.copy())
    t = (a[:, 7] - a[0, 7]) * 1e-6
    if len(t) > 1 and not bool((np.diff(t) > 0).all()):
        raise DataError(path, "ego.time_us", a[:, 7].tolist(), "time stamps must increase")
    return ego, t


def _agents(frames: list[Mapping[str, Any]], path: Path) -> AgentTracks:
    records: dict[str, tuple[AgentType, dict[int, tuple[float, ...]]]] = {}
    for k, world in enumerate(frames):
        for category, kind in CATEGORIES.items():
            for j, obj in enumerate(world.get(category, [])):
                where = f"world[{k}].{category}[{j}]"
                tid = str(_get(obj, "id", path, where))
                box = _get(obj, "box", path, where)
                pose = _vector(_get(box, "pose", path, f"{where}.box"), 3, path, f"{where}.box.pose")
                width, length = _vector(box.get("size", [0.5, 0.5]), 2, path, f"{where}.box.size")
                speed = float(_get(obj, "speed", path, where))
                prev = records.setdefault(tid, (kind, {}))
                if prev[0] != kind:
                    raise DataError(path, f"{where}.id", tid, f"id already used by a {prev[0].name}")
                prev[1][k] = (*pose, speed, length, width)
    ids = sorted(records, key=lambda i: (int(i) if i.isdigit() else 0, i))
    n, t = len(ids), len(frames)
    arr = np.zeros((n, t, 6))
    valid = np.zeros((n, t), dtype=bool)
    for r, tid in enumerate(ids):
        for k, values in records[tid][1].items():
            arr[r, k] = values
            valid[r, k] = True
    h, v = arr[..., 2], arr[..., 3]
    return AgentTracks(ids=np.array(ids, dtype=np.str_), types=np.array([records[i][0] for i in ids], dtype=np.int8),
                       x=arr[..., 0], y=arr[..., 1], heading=h, vx=v * np.cos(h), vy=v * np.sin(h),
                       length=arr[..., 4], width=arr[..., 5], valid=valid)


def _expected(raw: Any, path: Path) -> tuple[tuple[Expected, ...], tuple[float, ...] | None]:
    items = raw if isinstance(raw, list) else [raw]
    out = []
    for i, item in enumerate(items):
        stats = _get(item, "statistics", path, f"expected[{i}]")
        out.append(tuple((str(kind), float(value)) for kind, value in stats))
    series = items[0].get("time_series") or {}
    values = series.get("values")
    return tuple(out), (tuple(float(v) for v in values) if values else None)


def _ego_track(ego: EgoStates, vehicle: VehicleParameters) -> AgentTracks:
    c = ego.center(vehicle)
    t = len(ego)
    one = np.ones((1, t))
    return AgentTracks(ids=np.array(["ego"]), types=np.array([AgentType.VEHICLE], dtype=np.int8),
                       x=c[None, :, 0], y=c[None, :, 1], heading=ego.heading[None],
                       vx=(ego.vx * np.cos(ego.heading))[None], vy=(ego.vx * np.sin(ego.heading))[None],
                       length=one * vehicle.length, width=one * vehicle.width, valid=np.ones((1, t), dtype=bool))


def load_fixture(path: Path, lane_map: LaneMap | None = None) -> FixtureScene:
    """Parse a nuPlan metric fixture; ``lane_map`` stands in for the unavailable nuPlan map."""
    try:
        scene = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise DataError(path, "<file>", None, f"not readable JSON: {exc}") from exc
    ego_raw = [_get(scene, "ego", path, "scene"), *scene.get("ego_future_states", [])]
    world_raw = [_get(scene, "world", path, "scene"), *scene.get("world_future_states", [])]
    if len(ego_raw) != len(world_raw):
        raise DataError(path, "world_future_states", len(world_raw) - 1,
                        f"{len(ego_raw) - 1} ego future states but {len(world_raw) - 1} world future states")
    vehicle = VehicleParameters()
    ego, t = _ego(ego_raw, path)
    scenario = Scenario(id=path.stem, timestamps=t, tracks=_ego_track(ego, vehicle),
                        map=lane_map if lane_map is not None else LaneMap(lanes={}),
                        metadata=Metadata(source="nuplan-fixture", recording=path.parent.name),
                        ego_id="ego")
    log = SimulationLog(scenario=scenario, timestamps=t, ego=ego, agents=_agents(world_raw, path), vehicle=vehicle)
    expected, series = _expected(_get(scene, "expected", path, "scene"), path)
    params = {str(k): float(v) for k, v in scene.get("metric_parameters", {}).items()}
    return FixtureScene(path, log, expected, series, params)


def lane_around(log: SimulationLog, margin: float = 20.0) -> LaneMap:
    """One straight lane along the ego's first heading that contains every ego box with a margin:
    the stand-in for "the ego stays inside its lane" when nuPlan's verdict came from its map."""
    h = float(log.ego.heading[0])
    u, n = np.array([np.cos(h), np.sin(h)]), np.array([-np.sin(h), np.cos(h)])
    pts = log.ego.corners(log.vehicle).reshape(-1, 2)
    o = pts.mean(axis=0)
    s, d = (pts - o) @ u, (pts - o) @ n
    s0, s1 = s.min() - margin, s.max() + margin
    half = float(np.abs(d).max()) + margin

    def line(offset: float) -> NDArray[np.float64]:
        return np.stack([o + s0 * u + offset * n, o + s1 * u + offset * n])

    lane = Lane(id="fixture_lane", centerline=line(0.0), left_boundary=line(half), right_boundary=line(-half))
    return LaneMap(lanes={lane.id: lane})
