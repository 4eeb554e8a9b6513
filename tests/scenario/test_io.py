"""The native scenario archive: exact round trip, no pickle, clear errors on corruption."""

from __future__ import annotations

import io
import json
import tracemalloc
import zipfile
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import shapely

from diffplan.errors import DataError
from diffplan.scenario import io as scenario_io
from diffplan.scenario.io import load_scenario, save_scenario
from diffplan.scenario.loaders import get_loader
from tests.features.hand_scenes import log_of, straight, tracks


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


# ---------------------------------------------------------------- hostile archives

def _archive(tmp_path: Path) -> Path:
    lane_log = log_of(tracks([straight(0.0, 0.0, 5.0, steps=30), straight(0.0, 3.5, 4.0, steps=30)]), ego_id="a0")
    area = shapely.Polygon([(0, -5), (200, -5), (200, 10), (0, 10)], [[(50, 0), (60, 0), (60, 2)]])
    log = replace(lane_log, map=replace(lane_log.map, drivable_areas=(area, shapely.box(-10, -10, -5, -5))))
    return save_scenario(log, tmp_path / "s.npz")


def _members(path: Path) -> dict[str, bytes]:
    with zipfile.ZipFile(path) as z:
        return {i.filename: z.read(i) for i in z.infolist()}


def _rewrite(path: Path, members: dict[str, bytes]) -> None:
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as z:
        for name, data in members.items():
            z.writestr(name, data)


def _npy(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, arr, allow_pickle=False)
    return buf.getvalue()


def _error(path: Path) -> DataError:
    with pytest.raises(DataError) as info:
        load_scenario(path)
    assert info.value.path == str(path) and "\n" not in str(info.value)
    return info.value


def test_unknown_members_are_never_decompressed(tmp_path: Path) -> None:
    """A zip bomb as an unknown member (here 400 MB of zeros in ~0.4 MB) is ignored: the load stays small."""
    p = _archive(tmp_path)
    with zipfile.ZipFile(p, "a", zipfile.ZIP_DEFLATED) as z, z.open("bomb.npy", "w", force_zip64=True) as f:
        block = bytes(16 << 20)
        for _ in range(25):
            f.write(block)
    assert p.stat().st_size < 5 << 20
    tracemalloc.start()
    try:
        back = load_scenario(p)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert back.tracks.num_agents == 2 and len(back.map.drivable_areas) == 2
    assert peak < 50 << 20, peak


def test_member_sizes_are_checked_before_reading(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    p = _archive(tmp_path)
    members = _members(p)
    # an .npy header claiming 8 TB (uncaught MemoryError before) does not match the member's real size
    members["track_x.npy"] = _npy(np.zeros(2))[:128].replace(b"(2,)", b"(1000000000000,)") + bytes(16)
    _rewrite(p, members)
    err = _error(p)
    assert err.field == "track_x" and err.value == [10**12]
    # a known member declaring more than the bound is refused from its zip entry, before decompressing
    p = _archive(tmp_path)
    monkeypatch.setattr(scenario_io, "MAX_MEMBER_BYTES", 1000)
    err = _error(p)
    assert "declares" in err.reason and isinstance(err.value, int) and err.value > 1000
    monkeypatch.setattr(scenario_io, "MAX_MEMBER_BYTES", 1 << 30)
    monkeypatch.setattr(scenario_io, "MAX_TOTAL_BYTES", 5000)
    assert _error(p).field == "file"


def test_a_garbled_npy_header_is_one_data_error(tmp_path: Path) -> None:
    """numpy parses a version-1 header that is not a literal again through ``tokenize``, which
    raises its own TokenError on an unclosed bracket (found by the SUMO archive fuzz test)."""
    p = _archive(tmp_path)
    members = _members(p)
    good = _npy(np.zeros(2))
    size = int.from_bytes(good[8:10], "little")  # version 1.0: a 2-byte header length, then the header
    garbled = b"{'descr': '<f8', 'fortran_order': False, 'shape{yn), }"
    members["track_x.npy"] = good[:10] + garbled.ljust(size - 2) + b"\n{" + good[10 + size:]
    _rewrite(p, members)
    err = _error(p)
    assert err.field == "file" and "not a readable scenario archive" in err.reason


def test_object_arrays_are_refused(tmp_path: Path) -> None:
    p = _archive(tmp_path)
    members = _members(p)
    members["track_ids.npy"] = _npy(np.zeros(2)).replace(b"'<f8'", b"'|O' ")
    _rewrite(p, members)
    assert _error(p).field == "track_ids"


@pytest.mark.parametrize("header", ["[1, 2]", '"text"', "3", "[" * 50_000])
def test_header_that_is_not_a_json_object(tmp_path: Path, header: str) -> None:
    p = _archive(tmp_path)
    members = _members(p)
    members["header.npy"] = _npy(np.array(header))
    _rewrite(p, members)
    _error(p)


def test_complex_positions_and_absurd_values(tmp_path: Path) -> None:
    p = _archive(tmp_path)
    good = _members(p)
    with zipfile.ZipFile(p) as z:
        x = np.load(io.BytesIO(z.read("track_x.npy")))
        header = json.loads(str(np.load(io.BytesIO(z.read("header.npy")))))
    cases = {"track_x.npy": [_npy(x.astype(np.complex128) + 1j), _npy(x + 1e30)],
             "track_length.npy": [_npy(np.full_like(x, 1e300))]}
    for name, variants in cases.items():
        for data in variants:
            _rewrite(p, {**good, name: data})
            assert _error(p).field == "scenario"
    for limit in (float("inf"), -30.0, 1e308 / 3.6, 1e-6 / 3.6):
        lanes = [{**ln, "speed_limit": limit} for ln in header["lanes"]]
        text = json.dumps({**header, "lanes": lanes})
        _rewrite(p, {**good, "header.npy": _npy(np.array(text))})
        err = _error(p)
        assert "speed_limit" in err.reason, err


def test_corrupted_ring_index_and_offsets(tmp_path: Path) -> None:
    p = _archive(tmp_path)
    good = _members(p)
    with zipfile.ZipFile(p) as z:
        owner = np.load(io.BytesIO(z.read("area_ring_owner.npy")))
        offsets = np.load(io.BytesIO(z.read("area_ring_offsets.npy")))
    assert owner.tolist() == [0, 0, 1]
    for bad_owner in ([0, 5, 1], [0, 0], [1, 0, 0], [-1, 0, 1]):
        _rewrite(p, {**good, "area_ring_owner.npy": _npy(np.array(bad_owner))})
        assert _error(p).field == "content"
    short = offsets.copy()
    short[1] = 2  # a 2-point ring: GEOSException before
    _rewrite(p, {**good, "area_ring_offsets.npy": _npy(short)})
    assert _error(p).field in ("content", "scenario")
    for bad in (offsets[::-1].copy(), offsets + 1, offsets.astype(np.float64)):
        _rewrite(p, {**good, "area_ring_offsets.npy": _npy(bad)})
        assert _error(p).field == "content"
