"""Cut logs into nuPlan-shaped closed-loop scenarios and tag each with a scenario type.

A closed-loop scenario is HISTORY_STEPS (2 s) of history, the current step, and SIM_STEPS (15 s)
of future: 171 steps with ``current_step = 20``. Logs with a recorded ego (nuScenes, AV2) give
windows of that ego; ego-less logs (TAF-BW, SUMO) give windows of every qualifying vehicle track.
"""

from __future__ import annotations

import itertools
import re
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from diffplan.geometry import to_local, wrap_angle
from diffplan.scenario.datatypes import HISTORY_STEPS, SIM_STEPS, AgentType, LightState, Scenario
from diffplan.scenario.mapmatch import match_path, route_from_path

#: Scenario types, in the priority order used when several rules match.
SCENARIO_TYPES = (
    "stationary_at_red_light",
    "starting_from_standstill",
    "merging",
    "changing_lane",
    "left_turn",
    "right_turn",
    "straight_through_intersection",
    "following_lane_with_lead",
    "high_speed",
    "nominal",
)


@dataclass(frozen=True)
class ExtractionConfig:
    history_steps: int = HISTORY_STEPS
    sim_steps: int = SIM_STEPS
    stride_steps: int = 50  # a new window every 5 s along a track
    min_travel_m: float = 5.0  # an ego that moves less over the whole window is a parked car
    max_speed_mps: float = 40.0  # plausibility: faster is a tracking error
    max_step_jump_m: float = 5.0  # plausibility: a jump per 0.1 s step larger than this is a teleport
    max_accel_mps2: float = 8.0  # plausibility: speed change over 0.5 s, beyond any car's brakes
    max_heading_step_rad: float = 1.0  # plausibility: heading turn in one step (a flipped box)
    # map coverage: the logged ego's box may leave the mapped drivable area by at most this much
    # over the simulated horizon (nuPlan's drivable-area threshold; None = no check)
    max_off_map_m: float | None = 0.3

    @property
    def window_steps(self) -> int:
        return self.history_steps + 1 + self.sim_steps


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", text)


def _valid_runs(valid: NDArray[np.bool_]) -> list[tuple[int, int]]:
    """[start, stop) of every run of consecutive True values."""
    padded = np.concatenate([[False], valid, [False]]).astype(np.int8)
    edges = np.flatnonzero(np.diff(padded))
    return [(int(a), int(b)) for a, b in zip(edges[0::2], edges[1::2])]


def _plausible(log: Scenario, row: int, start: int, stop: int, cfg: ExtractionConfig) -> bool:
    tr = log.tracks
    x, y = tr.x[row, start:stop], tr.y[row, start:stop]
    steps = np.hypot(np.diff(x), np.diff(y))
    travel = float(steps.sum())
    speed = np.hypot(tr.vx[row, start:stop], tr.vy[row, start:stop])
    accel = np.abs(speed[5:] - speed[:-5]) / 0.5
    turn = np.abs(wrap_angle(np.diff(tr.heading[row, start:stop])))
    return (travel >= cfg.min_travel_m and float(steps.max(initial=0.0)) <= cfg.max_step_jump_m
            and float(speed.max()) <= cfg.max_speed_mps and float(accel.max(initial=0.0)) <= cfg.max_accel_mps2
            and float(turn.max(initial=0.0)) <= cfg.max_heading_step_rad)


def ego_windows(log: Scenario, cfg: ExtractionConfig = ExtractionConfig()) -> list[tuple[str, int]]:
    """(ego track id, window start step) for every candidate closed-loop scenario of a log."""
    tr = log.tracks
    if log.ego_id is not None:
        rows = [log.ego_index]
    else:
        rows = [i for i in range(tr.num_agents) if tr.types[i] == AgentType.VEHICLE]
    out = []
    for row in rows:
        for a, b in _valid_runs(tr.valid[row]):
            for start in range(a, b - cfg.window_steps + 1, cfg.stride_steps):
                if _plausible(log, row, start, start + cfg.window_steps, cfg):
                    out.append((str(tr.ids[row]), start))
    return out


def off_map_m(scn: Scenario, row: int, start: int) -> float:
    """The largest distance (m) of a corner of track ``row``'s box to the drivable area, from
    ``start`` on (inf without any drivable surface)."""
    import shapely

    tr = scn.tracks
    v = tr.valid[row, start:]
    if not v.any():
        return 0.0
    x, y, h = tr.x[row, start:][v], tr.y[row, start:][v], tr.heading[row, start:][v]
    half_l, half_w = tr.length[row, start:][v] / 2, tr.width[row, start:][v] / 2
    c, s = np.cos(h), np.sin(h)
    corners = np.stack([np.stack([x + c * dl - s * dw, y + s * dl + c * dw], -1)
                        for dl in (half_l, -half_l) for dw in (half_w, -half_w)], 1)
    area = scn.map.drivable_area
    if area.is_empty:
        return float("inf")
    return float(shapely.distance(area, shapely.points(corners.reshape(-1, 2))).max())


def cut_window(log: Scenario, ego_id: str, start: int, cfg: ExtractionConfig = ExtractionConfig()) -> Scenario | None:
    """One closed-loop scenario, or None when the ego's path cannot be matched to the map or the
    map does not cover it.

    Map coverage: a window in which the logged ego leaves the mapped drivable area by more than
    ``max_off_map_m`` is no closed-loop scenario, since the map lacks the road the expert drives
    on and every planner, the expert included, would fail drivable-area compliance for it (on
    TAF-BW K733 a turning lane is missing from the Lanelet2 map; nuPlan's logs are all mapped)."""
    stop = start + cfg.window_steps
    window = log.slice_time(start, stop, current_step=cfg.history_steps)
    tr = window.tracks
    keep = np.flatnonzero(tr.valid.any(axis=1))
    window = replace(window, tracks=tr.select(keep))
    row = window.tracks.index[ego_id]
    if cfg.max_off_map_m is not None and off_map_m(window, row, cfg.history_steps) > cfg.max_off_map_m:
        return None
    xy = np.stack([window.tracks.x[row], window.tracks.y[row]], axis=-1)
    route = route_from_path(window.map, xy, window.tracks.heading[row])
    if not route:
        return None
    sid = f"{_slug(log.metadata.recording)}-{_slug(ego_id)}-{start:05d}"
    scn = replace(window, id=sid, ego_id=ego_id, route=route)
    scn = replace(scn, metadata=replace(scn.metadata, scenario_type=tag_scenario(scn)))
    return scn.validate()


def extract_scenarios(log: Scenario, cfg: ExtractionConfig = ExtractionConfig()) -> list[Scenario]:
    out = []
    for ego_id, start in ego_windows(log, cfg):
        scn = cut_window(log, ego_id, start, cfg)
        if scn is not None:
            out.append(scn)
    return out


def count_types(scenarios: Iterable[Scenario]) -> dict[str, int]:
    counts = Counter(s.metadata.scenario_type for s in scenarios)
    return {t: counts.get(t, 0) for t in SCENARIO_TYPES}


# ---------------------------------------------------------------- scenario type rules

def tag_scenario(scn: Scenario, horizon_steps: int = 80) -> str:
    """The first matching type in SCENARIO_TYPES, judged on the ego over the first 8 s."""
    tags = scenario_tags(scn, horizon_steps)
    return next(t for t in SCENARIO_TYPES if t in tags)


def scenario_tags(scn: Scenario, horizon_steps: int = 80) -> set[str]:
    """Every type rule that holds for a closed-loop scenario (see each rule's docstring)."""
    c = scn.current_step
    row = scn.ego_index
    tr = scn.tracks
    end = min(scn.num_steps, c + horizon_steps + 1)
    xy = np.stack([tr.x[row, c:end], tr.y[row, c:end]], axis=-1)
    heading = tr.heading[row, c:end]
    speed = np.hypot(tr.vx[row, c:end], tr.vy[row, c:end])
    lanes = match_path(scn.map, xy, heading)
    tags = {"nominal"}
    if _at_red_light(scn, lanes, speed):
        tags.add("stationary_at_red_light")
    if speed[0] < 0.5 and float(speed[:51].max()) > 3.0:
        tags.add("starting_from_standstill")
    if _merges(scn, lanes):
        tags.add("merging")
    if _changes_lane(scn, lanes):
        tags.add("changing_lane")
    turn = _intersection_turn(scn, lanes, heading)
    if turn is not None:
        tags.add(turn)
    if _has_lead(scn, row, c, min(end, c + 51)) and float(speed.mean()) > 1.0:
        tags.add("following_lane_with_lead")
    if float(speed.max()) >= 12.0:
        tags.add("high_speed")
    return tags


def _at_red_light(scn: Scenario, lanes: list[str | None], speed: NDArray[np.float64]) -> bool:
    """Ego nearly stopped now, and its lane or a lane it enters next shows RED now."""
    if speed[0] >= 0.5 or lanes[0] is None or not scn.traffic_lights.lane_ids:
        return False
    lane = scn.map.lanes[lanes[0]]
    nearby = (lane.id, *lane.successors)
    return any(scn.traffic_lights.state_at(lid, scn.current_step) == LightState.RED for lid in nearby)


def _changes_lane(scn: Scenario, lanes: list[str | None]) -> bool:
    """Consecutive matched lanes are left/right neighbours: a lane change in the horizon."""
    seq = [lid for i, lid in enumerate(lanes) if lid is not None and (i == 0 or lid != lanes[i - 1])]
    for a, b in itertools.pairwise(seq):
        lane = scn.map.lanes[a]
        if b in lane.left_neighbors or b in lane.right_neighbors:
            return True
    return False


def _merges(scn: Scenario, lanes: list[str | None]) -> bool:
    """The ego drives through a merge of two carriageway lanes in the horizon: it enters a lane
    with two or more predecessors none of which is an intersection lane (a ramp joining the main
    road, a lane drop), or changes out of a lane that ends while the lane it moves to goes on (an
    acceleration lane; ``_ends_before``). Junction exits
    also have several predecessors, but those are intersection lanes, so turns do not count."""
    seq = [lid for i, lid in enumerate(lanes) if lid is not None and (i == 0 or lid != lanes[i - 1])]
    lane_map = scn.map
    preds: dict[str, list[str]] = {}
    for lane in lane_map.lanes.values():
        for succ in lane.successors:
            preds.setdefault(succ, []).append(lane.id)
    for a, b in itertools.pairwise(seq):
        into = preds.get(b, [])
        if a in into and len(into) >= 2 and not any(lane_map.lanes[p].is_intersection for p in into):
            return True
        la = lane_map.lanes[a]
        if not la.successors and (b in la.left_neighbors or b in la.right_neighbors) and _ends_before(scn, a, b):
            return True
    return False


def _ends_before(scn: Scenario, a: str, b: str, margin_m: float = 5.0) -> bool:
    """Lane ``a`` ends while its neighbour ``b`` goes on: ``b`` has a successor, or ``a``'s end
    projects more than ``margin_m`` before ``b``'s end. Where every lane stops at the map's edge
    (highD's road section) a lane change is no merge."""
    from diffplan.geometry import project_to_polyline

    lb = scn.map.lanes[b]
    if lb.successors:
        return True
    s_end, _, _ = project_to_polyline(scn.map.lanes[a].centerline[-1:], lb.centerline)
    return float(s_end[0]) < lb.length - margin_m


def _intersection_turn(scn: Scenario, lanes: list[str | None], heading: NDArray[np.float64]) -> str | None:
    """Crossing an intersection lane in the horizon; the heading change across it names the turn
    (> +30 deg left, < -30 deg right, else straight). Maps without intersection flags fall back to
    the net heading change of a path over 45 deg."""
    inside = [i for i, lid in enumerate(lanes) if lid is not None and scn.map.lanes[lid].is_intersection]
    if inside:
        a, b = max(0, inside[0] - 5), min(len(heading) - 1, inside[-1] + 5)
        if b - a < 10:
            return None
        turn = float(wrap_angle(heading[b] - heading[a]))
        threshold = np.radians(30.0)
    elif not any(lane.is_intersection for lane in scn.map.lanes.values()):
        turn = float(wrap_angle(heading[-1] - heading[0]))
        threshold = np.radians(45.0)
        if abs(turn) <= threshold:
            return None
    else:
        return None
    if turn > threshold:
        return "left_turn"
    if turn < -threshold:
        return "right_turn"
    return "straight_through_intersection"


def _has_lead(scn: Scenario, row: int, start: int, stop: int) -> bool:
    """A vehicle 0-30 m ahead within 1.8 m laterally (ego frame) for at least half the steps."""
    tr = scn.tracks
    veh = np.flatnonzero((tr.types == AgentType.VEHICLE) & (np.arange(tr.num_agents) != row))
    if len(veh) == 0:
        return False
    hits = 0
    for k in range(start, stop):
        origin = np.array([tr.x[row, k], tr.y[row, k]])
        ok = tr.valid[veh, k]
        if not ok.any():
            continue
        pts = np.stack([tr.x[veh[ok], k], tr.y[veh[ok], k]], axis=-1)
        loc = to_local(pts, origin, float(tr.heading[row, k]))
        if ((loc[:, 0] > 0) & (loc[:, 0] < 30) & (np.abs(loc[:, 1]) < 1.8)).any():
            hits += 1
    return hits >= (stop - start) / 2
