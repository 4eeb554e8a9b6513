"""The lane the ego centre is in at each step, and nuPlan's ``driving_direction_compliance``.

Direction: per step, the progress of the ego centre along the centreline of its current lane
(0 on the step it enters a lane and the step after, as in nuPlan, and 0 off every lane), summed
over the last ``time_horizon`` seconds (nuPlan's window spans horizon/dt + 1 samples). With
P = |min windowed progress|: P < 2 m -> 1, P < 6 m -> 0.5, else 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely
from numpy.typing import NDArray

from diffplan.geometry import project_to_polyline, wrap_angle
from diffplan.metrics.base import MetricResult, per_log, register, time_step
from diffplan.scenario.datatypes import LaneMap
from diffplan.sim.datatypes import SimulationLog


def _contains(lanes: LaneMap, lane_id: str, point: shapely.Point) -> bool:
    return bool(lanes.lanes[lane_id].polygon.intersects(point))


def _heading_mismatch(lanes: LaneMap, lane_id: str, x: float, y: float, heading: float) -> float:
    _, _, h = project_to_polyline(np.array([[x, y]]), lanes.lanes[lane_id].centerline)
    return float(abs(wrap_angle(heading - h[0])))


def along_lane(lanes: LaneMap, lane_id: str, x: float, y: float) -> float:
    """Arc length of the point's projection onto the lane centreline, clamped to the lane."""
    lane = lanes.lanes[lane_id]
    s, _, _ = project_to_polyline(np.array([[x, y]]), lane.centerline)
    return float(np.clip(s[0], 0.0, lane.length))


@per_log
def ego_center_lanes(log: SimulationLog) -> tuple[tuple[str, ...], ...]:
    """Per step, the lane(s) of the ego box centre (nuPlan's ``get_route``), best first.

    The ego keeps the lanes of the previous step while it is inside them, then moves on to a
    successor of a single previous lane; otherwise the map is searched: one ordinary lane if any
    contains the centre (the best heading match), else every intersection lane containing it,
    ordered by heading match.
    """
    lanes = log.scenario.map
    centres = log.ego.center(log.vehicle)
    out: list[tuple[str, ...]] = []
    prev: tuple[str, ...] = ()
    for (x, y), h in zip(centres.tolist(), log.ego.heading.tolist()):
        if not lanes.lanes:
            out.append(())
            continue
        p = shapely.Point(x, y)
        cur = tuple(i for i in prev if _contains(lanes, i, p))
        if not cur and len(prev) == 1:
            cur = tuple(s for s in lanes.lanes[prev[0]].successors if _contains(lanes, s, p))
        if not cur:
            hits = lanes.lanes_containing(x, y)
            plain = [i for i in hits if not lanes.lanes[i].is_intersection]
            ranked = sorted(plain or hits, key=lambda i: _heading_mismatch(lanes, i, x, y, h))
            cur = tuple(ranked[:1]) if plain else tuple(ranked)
        out.append(cur)
        prev = cur
    return tuple(out)


def progress_along_lanes(log: SimulationLog) -> NDArray[np.float64]:
    """(T,) per-step progress along the centreline of the ego's lane, by nuPlan's rule."""
    lanes = log.scenario.map
    route = ego_center_lanes(log)
    centres = log.ego.center(log.vehicle)
    progress = np.zeros(log.num_steps)
    prev_id = route[0][0] if route[0] else None
    prev_s: float | None = None
    for t, ((x, y), ids) in enumerate(zip(centres.tolist(), route)):
        if not ids:
            continue
        if prev_id is not None and ids[0] == prev_id:
            s = along_lane(lanes, ids[0], x, y)
            # nuPlan also books 0 when the distance to the lane start is exactly 0
            progress[t] = s - prev_s if prev_s is not None and s else 0.0
            prev_s = s
        else:
            prev_s = None
            prev_id = ids[0]
    return progress


@dataclass(frozen=True)
class DrivingDirectionCompliance:
    driving_direction_compliance_threshold: float = 2.0
    driving_direction_violation_threshold: float = 6.0
    time_horizon: float = 1.0

    @property
    def name(self) -> str:
        return "driving_direction_compliance"

    def __call__(self, log: SimulationLog) -> MetricResult:
        progress = progress_along_lanes(log)
        n = int(np.floor(self.time_horizon / time_step(log) + 1e-9))
        csum = np.concatenate([[0.0], np.cumsum(progress)])
        idx = np.arange(log.num_steps)
        windowed = csum[idx + 1] - csum[np.maximum(0, idx - n)]
        backwards = abs(float(windowed.min()))
        if backwards < self.driving_direction_compliance_threshold:
            score = 1.0
        elif backwards < self.driving_direction_violation_threshold:
            score = 0.5
        else:
            score = 0.0
        failure = ""
        if score < 1.0:
            k = int(np.argmin(windowed))
            failure = (f"drove {backwards:.1f} m against the lane direction within {self.time_horizon:g} s "
                       f"(up to t={log.timestamps[k]:.1f} s)")
        stats = {f"{self.name}_score": score,
                 f"min_progress_along_driving_direction_in_{self.time_horizon:g}_second_interval": -backwards}
        return MetricResult(self.name, score, stats, failure, windowed)


register(DrivingDirectionCompliance())
