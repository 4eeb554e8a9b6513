"""CommonRoad lanelet networks as a :class:`~diffplan.scenario.datatypes.LaneMap` (part of ``commonroad``).

Every lanelet is a lane with its id as a string: centreline = the midline of the two bounds
(commonroad-io's ``center_vertices``), boundaries = the left/right bounds, successors and
predecessors as given, left/right neighbours only where the adjacent lanelet runs in the same
direction (the opposite-direction ones are dropped, counted in a debug note). A reference to a
lanelet that is not in the file (a successor, predecessor or neighbour) is a DataError naming the
lanelet, the field and the missing id: the map is broken, and dropping it silently would cut lanes.

Kind (``LANE_KINDS``) from the lanelet types (bus lane/stop -> BUS, bicycle lane -> BIKE, sidewalk,
crosswalk, shoulder, border, parking, restricted -> OTHER), else from the users: a lanelet that no
motor vehicle may use is BIKE where bicycles may, else OTHER. ``is_intersection`` where a lanelet
has the type ``intersection`` or is a turning successor of an intersection's incoming. Crosswalk
lanelets are also listed as crosswalk polygons.

Speed limits: the lowest max-speed sign (``MAX_SPEED``, value in m/s as CommonRoad stores it) the
lanelet references, else the caller's default for the location type (see ``commonroad``).
Traffic lights: a lane is governed by the lights its lanelet references directly or through its
stop line; where several lights govern one lane its state is the most restrictive known one.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import shapely
from numpy.typing import NDArray

from diffplan.errors import DataError
from diffplan.scenario.datatypes import Lane, LaneKind, LaneMap, LightState

log = logging.getLogger(__name__)

LANE_KINDS: Mapping[str, LaneKind] = {
    "busLane": LaneKind.BUS, "busStop": LaneKind.BUS, "bicycleLane": LaneKind.BIKE,
    "sidewalk": LaneKind.OTHER, "crosswalk": LaneKind.OTHER, "shoulder": LaneKind.OTHER,
    "border": LaneKind.OTHER, "parking": LaneKind.OTHER, "restricted": LaneKind.OTHER,
    "restricted_area": LaneKind.OTHER,
}
MOTOR_USERS = frozenset({"vehicle", "car", "truck", "bus", "motorcycle", "taxi", "priorityVehicle"})
#: CommonRoad light colours -> our four states (red-yellow still means stop)
LIGHT_STATES: Mapping[str, LightState] = {
    "red": LightState.RED, "redYellow": LightState.RED, "yellow": LightState.YELLOW,
    "green": LightState.GREEN, "inactive": LightState.UNKNOWN,
}
_RESTRICTIVENESS = {LightState.RED: 3, LightState.YELLOW: 2, LightState.GREEN: 1, LightState.UNKNOWN: 0}


def _values(items: Iterable[Any]) -> set[str]:
    return {str(getattr(i, "value", i)) for i in items}


def _ref(path: Path, lid: int, field: str, ref: int, known: set[int] | Mapping[int, Any]) -> str:
    if ref not in known:
        raise DataError(path, f"lanelet {lid} {field}", ref, "refers to no lanelet in the file")
    return str(ref)


def _kind(types: set[str], users: set[str]) -> LaneKind:
    for t in sorted(types):
        if t in LANE_KINDS:
            return LANE_KINDS[t]
    if users and not users & MOTOR_USERS:
        return LaneKind.BIKE if "bicycle" in users else LaneKind.OTHER
    return LaneKind.VEHICLE


def _speed_limit(lanelet: Any, signs: Mapping[int, Any], default: float, path: Path) -> float:
    limits = []
    for sid in lanelet.traffic_signs:
        if sid not in signs:
            raise DataError(path, f"lanelet {lanelet.lanelet_id} trafficSignRef", sid, "refers to no traffic sign")
        for element in signs[sid].traffic_sign_elements:
            if getattr(element.traffic_sign_element_id, "name", "") == "MAX_SPEED" and element.additional_values:
                try:
                    value = float(element.additional_values[0])
                except ValueError:
                    raise DataError(path, f"trafficSign {sid} additionalValue", element.additional_values[0],
                                    "not a speed") from None
                if not np.isfinite(value) or value <= 0.0:
                    raise DataError(path, f"trafficSign {sid} additionalValue", value, "not a positive speed")
                limits.append(value)
    return min(limits) if limits else default


def _intersection_lanelets(network: Any) -> set[int]:
    out: set[int] = set()
    for inter in network.intersections:
        for inc in inter.incomings:
            for name in ("outgoing_right", "outgoing_straight", "outgoing_left", "successors_right",
                         "successors_straight", "successors_left"):
                out |= set(getattr(inc, name, None) or ())
    return out


def lane_map(network: Any, path: Path, default_speed: float) -> LaneMap:
    """The commonroad-io ``LaneletNetwork`` as a LaneMap (module docstring)."""
    lanelets = {int(ll.lanelet_id): ll for ll in network.lanelets}
    signs = {int(s.traffic_sign_id): s for s in network.traffic_signs}
    in_intersection = _intersection_lanelets(network)
    lanes: dict[str, Lane] = {}
    crosswalks: list[NDArray[np.float64]] = []
    opposite = 0
    for lid, ll in lanelets.items():
        left, right = np.asarray(ll.left_vertices, float), np.asarray(ll.right_vertices, float)
        centre = np.asarray(ll.center_vertices, float)
        for name, arr in (("leftBound", left), ("rightBound", right)):
            if arr.ndim != 2 or arr.shape[0] < 2 or not np.isfinite(arr).all():
                raise DataError(path, f"lanelet {lid} {name}", arr.shape, "needs two or more finite points")
        neighbours: dict[str, tuple[str, ...]] = {}
        for side in ("left", "right"):
            adj = getattr(ll, f"adj_{side}")
            if adj is None:
                neighbours[side] = ()
            elif getattr(ll, f"adj_{side}_same_direction"):
                neighbours[side] = (_ref(path, lid, f"adjacent{side.title()}", adj, lanelets),)
            else:
                _ref(path, lid, f"adjacent{side.title()}", adj, lanelets)
                neighbours[side] = ()
                opposite += 1
        types = _values(ll.lanelet_type)
        users = _values(ll.user_one_way) | _values(ll.user_bidirectional)
        lanes[str(lid)] = Lane(
            id=str(lid), centerline=centre, left_boundary=left, right_boundary=right,
            successors=tuple(_ref(path, lid, "successor", s, lanelets) for s in ll.successor),
            predecessors=tuple(_ref(path, lid, "predecessor", p, lanelets) for p in ll.predecessor),
            left_neighbors=neighbours["left"], right_neighbors=neighbours["right"],
            speed_limit=_speed_limit(ll, signs, default_speed, path), kind=_kind(types, users),
            is_intersection="intersection" in types or lid in in_intersection)
        if "crosswalk" in types:
            crosswalks.append(np.asarray(shapely.Polygon(np.concatenate([left, right[::-1]])).exterior.coords))
    log.debug("%s: %d opposite-direction neighbour references dropped", path, opposite)
    return LaneMap(lanes=lanes, crosswalks=tuple(crosswalks))


def lights_of_lanes(network: Any, path: Path) -> dict[str, tuple[int, ...]]:
    """Lane id -> the ids of the lights governing it (directly or via its stop line)."""
    known = {int(tl.traffic_light_id) for tl in network.traffic_lights}
    out: dict[str, tuple[int, ...]] = {}
    for ll in network.lanelets:
        refs = set(ll.traffic_lights)
        if ll.stop_line is not None and ll.stop_line.traffic_light_ref:
            refs |= set(ll.stop_line.traffic_light_ref)
        for ref in refs:
            if ref not in known:
                raise DataError(path, f"lanelet {ll.lanelet_id} trafficLightRef", ref, "refers to no traffic light")
        if refs:
            out[str(ll.lanelet_id)] = tuple(sorted(int(r) for r in refs))
    return out


def light_codes(light: Any, steps: int) -> NDArray[np.int8]:
    """(steps,) LightState of one commonroad-io traffic light at window-local steps 0..steps-1."""
    if light.active is False or light.traffic_light_cycle is None:
        return np.full(steps, int(LightState.UNKNOWN), np.int8)
    return np.array([int(LIGHT_STATES[light.get_state_at_time_step(t).value]) for t in range(steps)], np.int8)


def combine_lights(states: NDArray[np.int8]) -> NDArray[np.int8]:
    """(K, T) states of the lights governing one lane -> (T,) its most restrictive known state."""
    rank = np.vectorize(lambda s: _RESTRICTIVENESS[LightState(int(s))])(states)
    return np.take_along_axis(states, rank.argmax(axis=0)[None], axis=0)[0].astype(np.int8)


__all__ = ["LANE_KINDS", "LIGHT_STATES", "combine_lights", "lane_map", "light_codes", "lights_of_lanes"]
