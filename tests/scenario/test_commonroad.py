"""CommonRoad loader (SinD, highD, exiD windows), checked against the XML read here with xml.etree.

Expected values come from the window and solution files parsed in this file (obstacle ids, states,
lanelets, light cycles, signs), from the file names and from the data README; never from the
loader. The one modelling rule taken as given is the time line of the module docstring (real
step = file step x whole factor; the next window starts a fifth of a step after the last state).
"""

from __future__ import annotations

import gzip
import shutil
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

from diffplan.errors import DataError
from diffplan.scenario.datatypes import DT, AgentType, LightState, Scenario
from diffplan.scenario.loaders import commonroad, detect_formats, find_recordings

COLOURS = {"red": LightState.RED, "redYellow": LightState.RED, "yellow": LightState.YELLOW,
           "green": LightState.GREEN, "inactive": LightState.UNKNOWN}


@pytest.fixture(scope="module")
def root(data_root: Path) -> Path:
    path = data_root / "commonroad"
    if not path.is_dir():
        pytest.skip(f"no CommonRoad data at {path}")
    return path


def xml(path: Path) -> ET.Element:
    return ET.fromstring(gzip.decompress(path.read_bytes()) if path.name.endswith(".gz") else path.read_bytes())


def states(win: ET.Element) -> dict[str, dict[int, tuple[float, float, float, float]]]:
    """obstacle id -> {local step: (x, y, orientation, velocity)} from the raw XML."""
    out: dict[str, dict[int, tuple[float, float, float, float]]] = {}
    for ob in win.findall("dynamicObstacle"):
        traj = ob.find("trajectory")
        rows = [ob.find("initialState")] + (list(traj) if traj is not None else [])
        rows = [r for r in rows if r is not None]
        out[ob.get("id", "")] = {
            int(s.findtext("time/exact", "")): (float(s.findtext("position/point/x", "")),
                                                float(s.findtext("position/point/y", "")),
                                                float(s.findtext("orientation/exact", "")),
                                                float(s.findtext("velocity/exact", ""))) for s in rows}
    return out


def window_files(folder: Path, prefix: str) -> list[Path]:
    files = sorted(folder.glob(f"{prefix}_*.cr.xml.gz"), key=lambda p: int(p.name.split("_T-")[1].split(".")[0]))
    return files


def assert_state(scn: Scenario, aid: str, g: int, expect: tuple[float, float, float, float]) -> None:
    tr, i = scn.tracks, scn.tracks.index[aid]
    assert tr.valid[i, g], (aid, g)
    assert tr.x[i, g] == pytest.approx(expect[0], abs=1e-6) and tr.y[i, g] == pytest.approx(expect[1], abs=1e-6)
    assert np.cos(tr.heading[i, g] - expect[2]) == pytest.approx(1.0, abs=1e-9)
    assert tr.speed[i, g] == pytest.approx(abs(expect[3]), abs=1e-6)


@pytest.fixture(scope="module")
def sind(root: Path) -> tuple[Scenario, list[Path]]:
    files = window_files(root / "sind", "CHN_SIND-831")[:commonroad.LOG_WINDOWS]
    return commonroad.load_recording(files[0]), files


@pytest.fixture(scope="module")
def highd(root: Path) -> tuple[Scenario, list[Path]]:
    files = window_files(root / "highd", "DEU_LocationALower26-1")[:commonroad.LOG_WINDOWS]
    return commonroad.load_recording(files[0]), files


# ---------------------------------------------------------------- names and discovery

@pytest.mark.parametrize(("name", "key", "first", "last"), [
    ("CHN_SIND-831_75_T-150.cr.xml.gz", "CHN_SIND-831", 75, 150),
    ("CHN_SIND-831_1_T-75.cr.xml.gz", "CHN_SIND-831", 1, 75),
    ("DEU_LocationALower26-1_261053_T-1128.cr.xml.gz", "DEU_LocationALower26-1", 1053, 1128),
    ("DEU_LocationALower26-1_260_T-75.cr.xml", "DEU_LocationALower26-1", 0, 75),
    ("DEU_AachenBrand-1_431052_T-1127.cr.xml.gz", "DEU_AachenBrand-1_43", 1052, 1127),
    ("DEU_AachenBrand-1_436166_T-6174.cr.xml.gz", "DEU_AachenBrand-1_43", 6166, 6174),
    ("DEU_CologneButzweiler-1_11428_T-1503.cr.xml.gz", "DEU_CologneButzweiler-1_1", 1428, 1503),
])
def test_names(name: str, key: str, first: int, last: int) -> None:
    w = commonroad.parse_name(Path(name))
    assert (w.key, w.first, w.last) == (key, first, last)


def test_detect_and_find(root: Path) -> None:
    assert "commonroad" in detect_formats(root / "sind")
    found = find_recordings(root, "commonroad")
    keys = {commonroad.parse_name(p).key for _, p in found}
    raw = {p.name.split("_")[0] + "_" + p.name.split("_")[1] for p in root.glob("*/*.cr.xml.gz")}
    assert {k.split("_")[0] + "_" + k.split("_")[1] for k in keys} == raw
    # every window lands in exactly one log, logs hold at most LOG_WINDOWS windows
    windows = sorted(root.glob("*/*.cr.xml.gz"))
    logs = [commonroad._log_of(p) for _, p in found]
    assert sorted(w.path for ws in logs for w in ws) == windows
    assert max(len(ws) for ws in logs) <= commonroad.LOG_WINDOWS


# ---------------------------------------------------------------- SinD

def test_sind_against_xml(sind: tuple[Scenario, list[Path]]) -> None:
    scn, files = sind
    wins = [xml(f) for f in files]
    scn.validate()
    assert scn.metadata.source == "commonroad-sind" and scn.metadata.recording == "CHN_SIND-831"
    assert len(scn.map.lanes) == len(wins[0].findall("lanelet")) == 46
    obs = [states(w) for w in wins]
    pp = {f"pp{int(f.name.split('_T-')[1].split('.')[0]) - (max(t for o in ob.values() for t in o))}"
          for f, ob in zip(files, obs)}
    assert set(scn.tracks.ids.tolist()) == set().union(*obs) | pp
    lengths = [max(t for o in ob.values() for t in o) + 1 for ob in obs]
    assert lengths[:-1] == [76] * (len(files) - 1)
    # real step 0.5 s (five grid steps); window k starts (75 + 0.2) k real steps after window 0
    assert np.allclose(np.diff(scn.timestamps), DT)
    assert scn.num_steps == round((sum(n - 1 for n in lengths) + 0.2 * (len(files) - 1)) * 5) + 1
    for k in (0, 1, 5):
        for aid, rows in obs[k].items():
            for t in (min(rows), max(rows)):
                assert_state(scn, aid, round((75.2 * k + t) * 5), rows[t])
    kinds = {ob.get("id", ""): ob.findtext("type") for w in wins for ob in w.findall("dynamicObstacle")}
    for aid, kind in kinds.items():
        want = {"pedestrian": AgentType.PEDESTRIAN, "bicycle": AgentType.CYCLIST,
                "motorcycle": AgentType.CYCLIST}.get(str(kind), AgentType.VEHICLE)
        assert scn.tracks.types[scn.tracks.index[aid]] == want


def test_sind_join_consistency(sind: tuple[Scenario, list[Path]]) -> None:
    """An id at one window's last step and the next one's first is one track with no invalid step between,
    and the two states are a fifth of a step of motion apart (the next window starts one source frame later)."""
    scn, files = sind
    a, b = states(xml(files[2])), states(xml(files[3]))
    crossing = [i for i in set(a) & set(b) if 75 in a[i] and 0 in b[i]]
    assert crossing
    for aid in crossing:
        row = scn.tracks.index[aid]
        lo, hi = round(75.2 * 2 * 5 + 74 * 5), round(75.2 * 3 * 5 + 5)
        assert scn.tracks.valid[row, lo:hi + 1].all()
        step = np.subtract(a[aid][75][:2], a[aid][74][:2])
        gap = np.subtract(b[aid][0][:2], a[aid][75][:2])
        assert np.linalg.norm(gap) <= 0.3 * np.linalg.norm(step) + 1e-3


def test_sind_solution_and_lights(sind: tuple[Scenario, list[Path]]) -> None:
    scn, files = sind
    sol = xml(files[1].with_name(files[1].name.replace(".cr.xml", ".solution.xml")))
    first = int(files[1].name.split("_")[2])
    for s in sol.iter("ksState"):
        t = int(s.findtext("time", ""))
        expect = (float(s.findtext("x", "")), float(s.findtext("y", "")), float(s.findtext("orientation", "")),
                  float(s.findtext("velocity", "")))
        assert_state(scn, f"pp{first}", round((75.2 + t) * 5), expect)
    i = scn.tracks.index[f"pp{first}"]
    assert scn.tracks.length[i, scn.tracks.valid[i]] == pytest.approx(4.298)
    win = xml(files[0])
    lit = {ll.get("id") for ll in win.findall("lanelet") if ll.find(".//trafficLightRef") is not None}
    assert set(scn.traffic_lights.lane_ids) == lit and len(lit) == 10
    for ll in win.findall("lanelet"):
        ref = ll.find(".//trafficLightRef")
        if ref is None:
            continue
        light = next(tl for tl in win.findall("trafficLight") if tl.get("id") == ref.get("ref"))
        cycle = [(int(e.findtext("duration", "")), COLOURS[e.findtext("color", "")])
                 for e in light.iter("cycleElement")]
        colour = [c for d, c in cycle for _ in range(d)]
        for t in range(0, 76, 7):
            assert scn.traffic_lights.state_at(ll.get("id", ""), t * 5) == colour[t]


def test_sind_map(sind: tuple[Scenario, list[Path]]) -> None:
    scn, files = sind
    win = xml(files[0])
    for ll in win.findall("lanelet"):
        lane = scn.map.lanes[ll.get("id", "")]
        assert set(lane.successors) == {e.get("ref") for e in ll.findall("successor")}
        assert set(lane.predecessors) == {e.get("ref") for e in ll.findall("predecessor")}
        for side, ours in (("adjacentLeft", lane.left_neighbors), ("adjacentRight", lane.right_neighbors)):
            adj = ll.find(side)
            same = adj is not None and adj.get("drivingDir") == "same"
            assert ours == ((adj.get("ref"),) if same and adj is not None else ())
        left = np.array([[float(p.findtext("x", "")), float(p.findtext("y", ""))]
                         for p in ll.findall("leftBound/point")])
        assert np.allclose(lane.left_boundary, left)
        assert lane.speed_limit == pytest.approx(50 / 3.6)
        types = {t.text for t in ll.findall("laneletType")}
        assert lane.is_intersection == ("intersection" in types) or lane.is_intersection


# ---------------------------------------------------------------- highD and exiD

def test_highd_against_xml(highd: tuple[Scenario, list[Path]]) -> None:
    scn, files = highd
    assert scn.metadata.source == "commonroad-highd"
    win = xml(files[0])
    assert len(scn.map.lanes) == len(win.findall("lanelet")) == 3
    signs = {s.get("id"): float(s.findtext("trafficSignElement/additionalValue", "nan"))
             for s in win.findall("trafficSign") if s.findtext("trafficSignElement/trafficSignID") == "274"}
    for ll in win.findall("lanelet"):
        refs = [signs[r.get("ref", "")] for r in ll.findall("trafficSignRef") if r.get("ref") in signs]
        assert scn.map.lanes[ll.get("id", "")].speed_limit == pytest.approx(min(refs) if refs else 130 / 3.6)
    for k in (0, 5):  # window k starts 150.4 k grid steps in: on the grid for k = 0, 5, ...
        for aid, rows in states(xml(files[k])).items():
            for t in (min(rows), max(rows)):
                assert_state(scn, aid, round((75.2 * k + t) * 2), rows[t])
    # positions and velocities agree on the 0.1 s grid (the real step is 0.2 s, not the file's 0.1 s)
    tr = scn.tracks
    both = tr.valid[:, 1:] & tr.valid[:, :-1]
    fd = np.hypot(np.diff(tr.x), np.diff(tr.y)) / DT
    v = 0.5 * (tr.speed[:, 1:] + tr.speed[:, :-1])
    moving = both & (v > 5)
    assert np.median(fd[moving] / v[moving]) == pytest.approx(1.0, abs=0.02)


def test_exid_resampled(root: Path) -> None:
    path = root / "exid" / "DEU_AachenBrand-1_43225_T-300.cr.xml.gz"
    scn = commonroad.load_recording(path)
    assert scn.metadata.source == "commonroad-exid" and scn.metadata.recording == "DEU_AachenBrand-1_43"
    win = states(xml(path))
    assert scn.num_steps == 151 and scn.timestamps[0] == pytest.approx(225 * 0.2)
    assert set(scn.tracks.ids.tolist()) == set(win) | {"pp225"}
    for aid, rows in win.items():
        i = scn.tracks.index[aid]
        for t in rows:
            assert_state(scn, aid, 2 * t, rows[t])
            if t + 1 in rows:  # the odd steps are the midpoints
                assert scn.tracks.x[i, 2 * t + 1] == pytest.approx(0.5 * (rows[t][0] + rows[t + 1][0]))
        assert scn.tracks.valid[i].sum() == 2 * len(rows) - 1


# ---------------------------------------------------------------- bad input

def _one_window(root: Path, tmp_path: Path, solution: bool = True) -> Path:
    src = root / "sind" / "CHN_SIND-831_75_T-150.cr.xml.gz"
    shutil.copy(src, tmp_path / src.name)
    if solution:
        sol = src.with_name(src.name.replace(".cr.xml", ".solution.xml"))
        shutil.copy(sol, tmp_path / sol.name)
    return tmp_path / src.name


def _rewrite(path: Path, old: bytes, new: bytes, count: int = 1) -> None:
    data = gzip.decompress(path.read_bytes())
    assert old in data
    path.write_bytes(gzip.compress(data.replace(old, new, count)))


def _one_line_error(path: Path, *words: str) -> None:
    with pytest.raises(DataError) as err:
        commonroad.load_recording(path)
    text = str(err.value)
    assert "\n" not in text and path.name in text, text
    for w in words:
        assert w in text, text


def test_missing_solution_is_fine(root: Path, tmp_path: Path) -> None:
    scn = commonroad.load_recording(_one_window(root, tmp_path, solution=False))
    assert not [i for i in scn.tracks.ids if str(i).startswith("pp")]
    assert scn.tracks.num_agents == len(states(xml(root / "sind" / "CHN_SIND-831_75_T-150.cr.xml.gz")))


def test_truncated_gz(root: Path, tmp_path: Path) -> None:
    path = _one_window(root, tmp_path)
    path.write_bytes(path.read_bytes()[:5000])
    _one_line_error(path, "gzip")


def test_dangling_lanelet_reference(root: Path, tmp_path: Path) -> None:
    path = _one_window(root, tmp_path)
    _rewrite(path, b'<predecessor ref="44" />', b'<predecessor ref="9999" />')
    _one_line_error(path, "lanelet 1 predecessor", "9999")


def test_nan_state(root: Path, tmp_path: Path) -> None:
    path = _one_window(root, tmp_path)
    _rewrite(path, b"<x>3.9719</x>", b"<x>nan</x>")
    _one_line_error(path, "obstacle 10001", "nan")


def test_not_xml(root: Path, tmp_path: Path) -> None:
    path = tmp_path / "CHN_SIND-831_75_T-150.cr.xml"
    path.write_bytes(b"this is not xml\x00\x01")
    _one_line_error(path, "xml")


def test_entity_declaration_refused(root: Path, tmp_path: Path) -> None:
    path = _one_window(root, tmp_path)
    data = gzip.decompress(path.read_bytes())
    bomb = b'<!DOCTYPE commonRoad [<!ENTITY a "aaaaaaaaaa"><!ENTITY b "&a;&a;&a;&a;&a;&a;&a;&a;">]>\n'
    path.write_bytes(gzip.compress(bomb + data.replace(b"<urban />", b"<urban>&b;</urban>", 1)))
    _one_line_error(path, "DOCTYPE")


def test_size_bound(root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = _one_window(root, tmp_path)
    monkeypatch.setattr(commonroad, "MAX_XML_BYTES", 100_000)
    _one_line_error(path, "size")


@pytest.mark.slow
def test_every_recording_validates(root: Path) -> None:
    found = find_recordings(root, "commonroad")
    assert len(found) > 100
    for _, path in found:
        commonroad.load_recording(path).validate()
