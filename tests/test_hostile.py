"""Hostile input across loaders, the native archive, geometry, validation and the CLI: every bad file
gets a clear one-line DataError (or a correct load), never a traceback, a hang or a huge allocation.

The property-based fuzz tests feed truncated, byte-flipped and value-corrupted copies of real AV2
files (forecasting and sensor) and of a hand-made SUMO archive to their loaders.
"""

from __future__ import annotations

import io
import shutil
import tracemalloc
import warnings
import zipfile
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.feather as pf
import pyarrow.parquet as pq
import pytest
import shapely
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from diffplan.cli import main
from diffplan.errors import DataError
from diffplan.geometry import MAX_RESAMPLE_POINTS, PolylineSizeError, resample_by_spacing, resample_polyline
from diffplan.scenario.datatypes import DataValidationError, Lane, Scenario
from diffplan.scenario.loaders import av2, av2_sensor, get_loader
from tests.features.hand_scenes import log_of, straight, tracks, write_sumo_recording

#: what one fuzzed load may allocate (numpy and Python objects, as tracemalloc sees them)
MAX_PEAK_BYTES = 300 << 20
FUZZ = settings(max_examples=30, deadline=10_000, database=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])


# ----------------------------------------------------------------------------- CLI
@pytest.mark.parametrize("args", [["/dev/zero", "--format", "tafbw"], ["MISSING.pkl", "--format", "nuscenes"],
                                  ["MISSING.pkl"]])
def test_explicit_format_that_finds_nothing_is_an_error(args: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["data", "inspect", *args]) == 2
    captured = capsys.readouterr()
    assert captured.err.count("\n") == 1 and args[0] in captured.err and "Traceback" not in captured.err
    assert captured.out == ""


def _scene(recording: str = "rec") -> Scenario:
    log = log_of(tracks([straight(0.0, 0.0, 5.0, steps=40), straight(10.0, 3.5, 4.0, steps=40)]), ego_id="a0",
                 recording=recording)
    area = shapely.Polygon([(-5, -5), (300, -5), (300, 10), (-5, 10)], [[(50, 0), (60, 0), (60, 2)]])
    return replace(log, map=replace(log.map, drivable_areas=(area,), crosswalks=(np.array(
        [[20.0, -2.0], [24.0, -2.0], [24.0, 6.0], [20.0, 6.0]]),)))


def test_control_characters_in_recording_ids_are_escaped(tmp_path: Path,
                                                         capsys: pytest.CaptureFixture[str]) -> None:
    name = "evil\x1b]0;pwned\x07\x1b[2J\x9b31m[bold]x"
    write_sumo_recording(_scene(), tmp_path, name)
    assert main(["data", "inspect", str(tmp_path), "--format", "sumo"]) == 0
    out = capsys.readouterr().out
    assert not any(c in out for c in "\x1b\x07\x9b")
    assert "evil\\x1b]0;pwned\\x07\\x1b" in out.replace("\n", "").replace(" ", "").replace("│", "")


# ----------------------------------------------------------------------------- geometry and validation
def test_resampling_is_bounded() -> None:
    """A 2-point lane 1e9 m long resampled every metre needed > 4 GB."""
    far = np.array([[0.0, 0.0], [1e9, 0.0]])
    with pytest.raises(PolylineSizeError, match="more than") as info:
        resample_by_spacing(far, 1.0)
    assert isinstance(info.value, ValueError) and isinstance(info.value, DataError)
    with pytest.raises(ValueError):
        resample_by_spacing(np.array([[0.0, 0.0], [np.inf, 0.0]]), 1.0)
    with pytest.raises(ValueError):
        resample_by_spacing(np.array([[0.0, 0.0], [10.0, 0.0]]), 0.0)
    with pytest.raises(ValueError):
        resample_polyline(far, MAX_RESAMPLE_POINTS + 1)
    assert len(resample_by_spacing(np.array([[0.0, 0.0], [10.5, 0.0]]), 1.0)) == 12


def _with_tracks(scn: Scenario, **arrays: Any) -> Scenario:
    return replace(scn, tracks=replace(scn.tracks, **arrays))


def _lane_limit(scn: Scenario, limit: float) -> Scenario:
    lanes = {k: replace(v, speed_limit=limit) for k, v in scn.map.lanes.items()}
    return replace(scn, map=replace(scn.map, lanes=lanes))


def test_validate_requires_real_dtypes_and_plausible_values() -> None:
    scn = _scene().validate()
    x = scn.tracks.x
    bad = {
        "complex x": _with_tracks(scn, x=x.astype(np.complex128)),
        "object x": _with_tracks(scn, x=x.astype(object)),
        "x 1e30": _with_tracks(scn, x=x + 1e30),
        "y 1e308": _with_tracks(scn, y=np.full_like(x, 1e308)),
        "length 1e300": _with_tracks(scn, length=np.full_like(x, 1e300)),
        "width 60": _with_tracks(scn, width=np.full_like(x, 60.0)),
        "vx 1e20": _with_tracks(scn, vx=np.full_like(x, 1e20)),
        "float types": _with_tracks(scn, types=scn.tracks.types.astype(np.float64)),
        "limit inf": _lane_limit(scn, float("inf")),
        "limit -30": _lane_limit(scn, -30.0),
        "limit 1e308 km/h": _lane_limit(scn, 1e308 / 3.6),
        "limit 1e-6 km/h": _lane_limit(scn, 1e-6 / 3.6),
        "far lane": replace(scn, map=replace(scn.map, lanes={"L": Lane(
            "L", np.array([[0.0, 0.0], [1e9, 0.0]]), np.array([[0.0, 1.0], [1e9, 1.0]]),
            np.array([[0.0, -1.0], [1e9, -1.0]]))})),
        "far crosswalk": replace(scn, map=replace(scn.map, crosswalks=(np.full((4, 2), 1e12),))),
        "nan crosswalk": replace(scn, map=replace(scn.map, crosswalks=(np.full((4, 2), np.nan),))),
        "far area": replace(scn, map=replace(scn.map, drivable_areas=(shapely.box(0, 0, 1e9, 1),))),
        "complex timestamps": replace(scn, timestamps=scn.timestamps.astype(np.complex128)),
    }
    for what, s in bad.items():
        with pytest.raises(DataValidationError):
            s.validate()
            pytest.fail(f"{what} was accepted")
    # what real data holds stays valid: motorway speeds, unwrapped headings, Waymo-size coordinates
    ok = _with_tracks(_lane_limit(scn, 50.0), x=x + 1e5, heading=scn.tracks.heading + 17.0,
                      vx=np.full_like(x, 45.0), length=np.full_like(x, 25.0))
    shift = np.array([1e5, 0.0])
    lanes = {k: replace(v, centerline=v.centerline + shift, left_boundary=v.left_boundary + shift,
                        right_boundary=v.right_boundary + shift) for k, v in ok.map.lanes.items()}
    replace(ok, map=replace(ok.map, lanes=lanes)).validate()
    _lane_limit(scn, float("nan")).validate()


# ----------------------------------------------------------------------------- fuzzing
def _load_or_data_error(load: Any, target: Path) -> None:
    """The one acceptable outcome of a fuzzed file: a valid Scenario, or a one-line DataError."""
    tracemalloc.start()
    try:
        result = load(target)
        assert isinstance(result, Scenario)
    except DataError as e:
        assert "\n" not in str(e), str(e)
    finally:
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
    assert peak < MAX_PEAK_BYTES, f"{peak / 2**20:.0f} MB allocated"


# no subnormals: some library of the suite sets flush-to-zero, and Hypothesis then refuses to draw them
_FRACTION = st.floats(0.0, 1.0, exclude_max=True, allow_subnormal=False)
_BYTE_MUTATION = st.one_of(
    st.tuples(st.just("truncate"), st.floats(0.0, 1.0, allow_subnormal=False)),
    st.tuples(st.just("flip"), st.lists(st.tuples(_FRACTION, st.integers(1, 255)),
                                        min_size=1, max_size=8)),
)
_ODD_NUMBERS = st.sampled_from([np.nan, np.inf, -np.inf, 1e308, -1e308, 1e30, -1.0, 0.0, 2.0**62, 1e-300, 7.5])


def _clip_int(value: float, info: np.iinfo) -> int:
    """``value`` as the nearest integer the dtype holds (inf -> its max)."""
    return int(info.max) if not np.isfinite(value) else max(int(info.min), min(int(info.max), int(value)))


def _mutate_bytes(data: bytes, mutation: tuple[str, Any]) -> bytes:
    kind, arg = mutation
    if kind == "truncate":
        return data[: int(arg * len(data))]
    out = bytearray(data)
    for where, xor in arg:
        out[int(where * len(out))] ^= xor
    return bytes(out)


def _corrupt_table(table: pa.Table, column: str, row_frac: float, value: float) -> pa.Table:
    i = table.schema.get_field_index(column)
    col = table.column(i)
    row = int(row_frac * table.num_rows)
    if pa.types.is_string(col.type) or pa.types.is_large_string(col.type):
        values = col.to_pylist()
        values[row] = str(value)
        return table.set_column(i, column, pa.array(values, col.type))
    if pa.types.is_boolean(col.type):
        values = col.to_pylist()
        values[row] = not values[row]
        return table.set_column(i, column, pa.array(values))
    arr = col.to_numpy().copy()
    if arr.dtype.kind in "iu":
        info = np.iinfo(arr.dtype)
        arr[row] = _clip_int(value, info)
    else:
        arr[row] = value
    return table.set_column(i, column, pa.array(arr))


@pytest.fixture(scope="module")
def av2_root(tmp_path_factory: pytest.TempPathFactory, data_root: Path) -> Path:
    return data_root / "av2"


@FUZZ
@given(mutation=_BYTE_MUTATION)
def test_fuzz_av2_forecasting_bytes(av2_root: Path, tmp_path: Path, mutation: tuple[str, Any]) -> None:
    folder = tmp_path / "mf"
    shutil.copytree(av2_root / "forecasting_0a1e6f0a", folder, dirs_exist_ok=True)
    (parquet,) = folder.glob("scenario_*.parquet")
    (archive,) = folder.glob("log_map_archive_*.json")
    target = parquet if mutation[0] == "truncate" or len(mutation[1]) % 2 else archive
    target.write_bytes(_mutate_bytes(target.read_bytes(), mutation))
    _load_or_data_error(av2.load_recording, parquet)


@FUZZ
@given(column=st.sampled_from(av2.COLUMNS), row=_FRACTION, value=_ODD_NUMBERS)
def test_fuzz_av2_forecasting_values(av2_root: Path, tmp_path: Path, column: str, row: float, value: float) -> None:
    folder = tmp_path / "mf"
    shutil.copytree(av2_root / "forecasting_0a1e6f0a", folder, dirs_exist_ok=True)
    (parquet,) = folder.glob("scenario_*.parquet")
    pq.write_table(_corrupt_table(pq.read_table(parquet), column, row, value), parquet)
    _load_or_data_error(av2.load_recording, parquet)


@FUZZ
@given(which=st.sampled_from(["annotations.feather", "city_SE3_egovehicle.feather"]), mutation=_BYTE_MUTATION)
# found in CI: a flipped byte in the schema makes a column name invalid UTF-8 (pyarrow decodes it lazily)
@example(which="annotations.feather", mutation=("flip", [(0.999746165826945, 128)]))
def test_fuzz_av2_sensor_bytes(av2_root: Path, tmp_path: Path, which: str, mutation: tuple[str, Any]) -> None:
    folder = tmp_path / "log"
    shutil.copytree(av2_root / "sensor_7fab2350", folder, dirs_exist_ok=True)
    (folder / which).write_bytes(_mutate_bytes((folder / which).read_bytes(), mutation))
    _load_or_data_error(av2_sensor.load_recording, folder)


@FUZZ
@given(which=st.sampled_from(["annotations.feather", "city_SE3_egovehicle.feather"]),
       column=st.sampled_from(["timestamp_ns", "qw", "qz", "tx_m", "ty_m", "length_m", "width_m", "track_uuid",
                               "category"]),
       row=_FRACTION, value=_ODD_NUMBERS)
def test_fuzz_av2_sensor_values(av2_root: Path, tmp_path: Path, which: str, column: str, row: float,
                                value: float) -> None:
    folder = tmp_path / "log"
    shutil.copytree(av2_root / "sensor_7fab2350", folder, dirs_exist_ok=True)
    table = pf.read_table(folder / which)
    if column in table.column_names:
        pf.write_feather(_corrupt_table(table, column, row, value), folder / which)
    _load_or_data_error(av2_sensor.load_recording, folder)


@pytest.mark.parametrize("value", [1e308, -1e30])
def test_an_av2_sensor_coordinate_too_large_is_refused_without_overflow(av2_root: Path, tmp_path: Path,
                                                                      value: float) -> None:
    # found by the fuzz test: a huge finite tx_m loaded, with overflow warnings and infinite velocities
    folder = tmp_path / "log"
    shutil.copytree(av2_root / "sensor_7fab2350", folder, dirs_exist_ok=True)
    table = pf.read_table(folder / "annotations.feather")
    pf.write_feather(_corrupt_table(table, "tx_m", 0.5, value), folder / "annotations.feather")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(DataError, match=r"tx_m.*beyond ±1e\+09 at row"):
            av2_sensor.load_recording(folder)


@pytest.fixture(scope="module")
def sumo_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = write_sumo_recording(_scene(), tmp_path_factory.mktemp("sumo"), "fuzz")
    get_loader("sumo").load_recording(folder)  # the unmodified archive loads
    return folder / "sumo_log.npz"


@FUZZ
@given(mutation=_BYTE_MUTATION)
def test_fuzz_sumo_archive_bytes(sumo_log: Path, tmp_path: Path, mutation: tuple[str, Any]) -> None:
    target = tmp_path / "sumo_log.npz"
    target.write_bytes(_mutate_bytes(sumo_log.read_bytes(), mutation))
    _load_or_data_error(get_loader("sumo").load_recording, target)


@FUZZ
@given(member=st.integers(0, 100), index=_FRACTION, value=_ODD_NUMBERS,
       text=st.text(max_size=12))
def test_fuzz_sumo_archive_values(sumo_log: Path, tmp_path: Path, member: int, index: float, value: float,
                                  text: str) -> None:
    with zipfile.ZipFile(sumo_log) as z:
        members = {i.filename: z.read(i) for i in z.infolist()}
    name = sorted(members)[member % len(members)]
    arr = np.load(io.BytesIO(members[name]), allow_pickle=False)
    if arr.size:
        flat = arr.reshape(-1).copy()
        k = int(index * flat.size)
        if arr.dtype.kind == "U":
            s = str(flat[k])
            pos = int(index * (len(s) + 1))
            flat = flat.astype(f"<U{max(len(s) + len(text), 1)}")
            flat[k] = s[:pos] + text + s[pos + 1:]
        elif arr.dtype.kind == "b":
            flat[k] = not flat[k]
        elif arr.dtype.kind in "iu":
            info = np.iinfo(arr.dtype)
            flat[k] = _clip_int(value, info)
        else:
            flat[k] = value
        arr = flat.reshape(arr.shape)
    buf = io.BytesIO()
    np.save(buf, arr, allow_pickle=False)
    target = tmp_path / "sumo_log.npz"
    with zipfile.ZipFile(target, "w", zipfile.ZIP_DEFLATED) as z:
        for n, data in members.items():
            z.writestr(n, buf.getvalue() if n == name else data)
    _load_or_data_error(get_loader("sumo").load_recording, target)
