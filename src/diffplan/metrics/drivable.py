"""nuPlan's ``drivable_area_compliance``: 0 once any ego corner is >= 0.3 m outside the
drivable area.

nuPlan checks a corner that lies in no lane / connector / drivable-area polygon against its
distance to the ego's lane and then to the nearest drivable-area polygon. ``LaneMap.drivable_area``
already is the union of the drivable polygons and every lane surface, so the distance of the
corner to that union is the same test. A map without any drivable surface fails every corner
(nuPlan finds no nearest drivable area there either).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely
from numpy.typing import NDArray

from diffplan.metrics.base import MetricResult, per_log, readonly, register
from diffplan.metrics.collisions import ego_box
from diffplan.sim.datatypes import SimulationLog


@per_log
def corner_distances(log: SimulationLog) -> NDArray[np.float64]:
    """(T, 4) distance of each ego corner to the drivable area (0 inside, inf without any area)."""
    area = log.scenario.map.drivable_area
    corners = ego_box(log)
    if area.is_empty:
        return readonly(np.full(corners.shape[:2], np.inf))
    d = shapely.distance(area, shapely.points(corners.reshape(-1, 2)))
    return readonly(np.asarray(d, dtype=np.float64).reshape(corners.shape[:2]))


@dataclass(frozen=True)
class DrivableAreaCompliance:
    max_violation_threshold: float = 0.3

    @property
    def name(self) -> str:
        return "drivable_area_compliance"

    def __call__(self, log: SimulationLog) -> MetricResult:
        d = corner_distances(log)
        worst = d.max(axis=1)
        far = worst >= self.max_violation_threshold
        ok = not bool(far.any())
        failure = ""
        if not ok:
            k = int(np.argmax(far))
            failure = (f"ego corner {worst[k]:.2f} m outside the drivable area at t={log.timestamps[k]:.1f} s"
                       if np.isfinite(worst[k]) else "the map has no drivable area")
        stats = {self.name: float(ok), "corners_in_drivable_area": float(bool((d == 0.0).all())),
                 "max_corner_distance_to_drivable_area": float(worst.max())}
        return MetricResult(self.name, float(ok), stats, failure, np.array(worst))


register(DrivableAreaCompliance())
