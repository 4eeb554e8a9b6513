"""The route centreline that IDM and PDM-Closed follow, on hand-made maps."""

from __future__ import annotations

import numpy as np

from diffplan.planning.route_path import route_candidates, route_centerline
from diffplan.scenario.datatypes import Lane, LaneKind, LaneMap


def straight(lid: str, start: tuple[float, float], end: tuple[float, float], width: float,
             kind: LaneKind = LaneKind.VEHICLE, **topology: tuple[str, ...]) -> Lane:
    a, b = np.asarray(start, float), np.asarray(end, float)
    d = (b - a) / np.linalg.norm(b - a)
    left = np.array([-d[1], d[0]]) * width / 2
    centre = np.stack([a, b])
    return Lane(lid, centre, centre + left, centre - left, kind=kind, **topology)


def junction_with_bike_lanes() -> LaneMap:
    """An approach lane U, then a connector J and the lane B, as in a SUMO junction: beside J and B
    run a bicycle connector Jb and a bicycle lane Bb (1.5 m), right neighbours of J and B, a little
    shorter than them (so the shortest successor chain to the route's end is the bicycle one); B
    also has a car lane B2 on its left."""
    lanes = [
        straight("U", (0, 0), (30, 0), 3.2, successors=("Jb", "J")),
        straight("J", (30, 0), (40, 0), 3.2, predecessors=("U",), successors=("B",), right_neighbors=("Jb",)),
        straight("Jb", (30, 0), (39.5, -2.35), 1.5, LaneKind.BIKE, predecessors=("U",), successors=("Bb",),
                 left_neighbors=("J",)),
        straight("B", (40, 0), (90, 0), 3.2, predecessors=("J",), right_neighbors=("Bb",), left_neighbors=("B2",)),
        straight("Bb", (39.5, -2.35), (89, -2.35), 1.5, LaneKind.BIKE, predecessors=("Jb",), left_neighbors=("B",)),
        straight("B2", (40, 3.2), (90, 3.2), 3.2, right_neighbors=("B",)),
    ]
    return LaneMap({lane.id: lane for lane in lanes})


def test_a_bicycle_lane_beside_the_route_is_not_part_of_its_roadblock() -> None:
    lane_map = junction_with_bike_lanes()
    candidates = route_candidates(lane_map, ("U", "J", "B"))
    # route lanes and the car lane beside B, each with its route index; no bicycle lane
    assert candidates == {"U": 0, "J": 1, "B": 2, "B2": 2}


def test_the_centreline_stays_on_the_car_lanes_through_the_junction() -> None:
    lane_map = junction_with_bike_lanes()
    line = route_centerline(lane_map, ("U", "J", "B"), np.array([5.0, 0.0]), 0.0)
    assert line is not None
    assert line.lanes == ("U", "J", "B")
    np.testing.assert_allclose(line.xy[:, 1], 0.0, atol=1e-9)  # never bends onto the bicycle lane
    assert abs(line.length - 90.0) < 1e-9


def test_a_route_on_a_bus_lane_keeps_its_bus_neighbours() -> None:
    lanes = [
        straight("A", (0, 0), (50, 0), 3.2, LaneKind.BUS, left_neighbors=("A2", "Ab")),
        straight("A2", (0, 3.2), (50, 3.2), 3.2, LaneKind.BUS, right_neighbors=("A",)),
        straight("Ab", (0, 6.4), (50, 6.4), 3.2, LaneKind.VEHICLE, right_neighbors=("A2",)),
    ]
    lane_map = LaneMap({lane.id: lane for lane in lanes})
    assert route_candidates(lane_map, ("A",)) == {"A": 0, "A2": 0}
