"""The native scenario archive: exact round trip, no pickle, clear errors on corruption."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from diffplan.errors import DataError
from diffplan.scenario.io import load_scenario, save_scenario
from diffplan.scenario.loaders import get_loader


def assert_same(a, b) -> None:  # type: ignore[no-untyped-def]
    assert a.id == b.id and a.ego_id == b.ego_id and a.route == b.route and a.current_step == b.current_step
    assert a.metadata == b.metadata
    np.testing.assert_array_equal(a.timestamps, b.timestamps)
    for f in ("ids", "types", "x", "y", "heading", "vx", "vy", "length", "width", "valid"):
        np.testing.assert_array_equal(getattr(a.tracks, f), getattr(b.tracks, f))
    assert list(a.map.lanes) == list(b.map.lanes)
    for lid, la in a.map.lanes.items():
        lb = b.map.lanes[lid]
        for f in ("centerline", "left_boundary", "right_boundary"):
            np.testing.assert_array_equal(getattr(la, f), getattr(lb, f))
        for f in ("successors", "predecessors", "left_neighbors", "right_neighbors", "kind", "is_intersection"):
            assert getattr(la, f) == getattr(lb, f)
        assert (np.isnan(la.speed_limit) and np.isnan(lb.speed_limit)) or la.speed_limit == lb.speed_limit
    assert len(a.map.crosswalks) == len(b.map.crosswalks)
    assert [p.equals(q) for p, q in zip(a.map.drivable_areas, b.map.drivable_areas)] == [True] * len(
        a.map.drivable_areas)
    assert a.traffic_lights.lane_ids == b.traffic_lights.lane_ids
    np.testing.assert_array_equal(a.traffic_lights.states, b.traffic_lights.states)


@pytest.mark.parametrize("source,rel", [("tafbw", "tafbw/recorded_trackfiles/k733_2020-09-15"),
                                        ("nuscenes", "nuscenes-mini/sd_nuscenes_v1.0-mini_scene-0061.pkl")])
def test_round_trip_is_exact(data_root: Path, tmp_path: Path, source: str, rel: str) -> None:
    loader = get_loader(source)
    log = loader.load_recording(loader.find_recordings(data_root / rel)[0])
    back = load_scenario(save_scenario(log, tmp_path / "s.npz"))
    assert_same(log, back)


def test_truncated_archive_is_a_data_error(data_root: Path, tmp_path: Path) -> None:
    loader = get_loader("nuscenes")
    log = loader.load_recording(data_root / "nuscenes-mini" / "sd_nuscenes_v1.0-mini_scene-0757.pkl")
    p = save_scenario(log, tmp_path / "s.npz")
    p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])
    with pytest.raises(DataError, match=r"s\.npz"):
        load_scenario(p)
