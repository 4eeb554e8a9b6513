"""CommonRoad 2020a scenario windows (format ``commonroad``): SinD, highD and exiD as converted by CommonRoad.

Files: ``<name>.cr.xml(.gz)`` windows, each with an optional ``<name>.solution.xml(.gz)``. Read with
commonroad-io's XML reader (its protobuf half is never imported: commonroad-io pins protobuf 3.20,
we have 7). Every file is first parsed by a hardened lxml parser (no entities resolved, no network,
no huge trees) and refused if it declares a DOCTYPE; a ``.gz`` may expand to ``MAX_XML_BYTES``.

Names: ``<prefix>_<config>_T-<last>``: prefix ``CHN_SIND-831`` (SinD recording 8_3_1),
``DEU_LocationALower26-1`` (highD recording 26), ``DEU_AachenBrand-1`` (exiD); ``config`` is the
window's first step, after the recording number where the map name does not carry it:
``DEU_LocationALower26-1_261053_T-1128`` (location digits 26, first step 1053),
``DEU_AachenBrand-1_431052_T-1127`` (exiD recording 43: the split that gives the shortest window of
non-negative length). A window's steps are ``last - n + 1 .. last`` for its n states (SinD's first
windows are named ``1`` but start at 0). The recording key is the prefix (+ the exiD number).

Time: the ``timeStepSize`` of the SinD and highD files (0.1 s) is wrong: their positions move 5
(SinD) and 2 (highD) times the stated velocity per step (pedestrians would walk at 5.7 m/s, and a
SinD amber phase would last 0.6 s); exiD's 0.2 s agrees. The step used is the file's times the
whole factor ``round(median(|dp| / (v dt)))`` over the moving steps of the windows read
(``STEP_FACTOR_TOLERANCE``; SinD 0.5 s, highD and exiD 0.2 s), a DataError when not near a whole number.
Consecutive windows do not share their boundary step: the next one starts ``BOUNDARY_STEPS`` (one
source frame, a fifth of a step, measured on all three sets) after the previous one's last state,
which places each window on one time line; after a gap a window starts at its first step times the
step. Everything is resampled onto the 0.1 s grid by linear interpolation of positions and
velocities (vx, vy = velocity along the orientation; ``velocity_y`` where a state has it) and
shortest-arc interpolation of headings, valid where two samples of the agent at most
``MAX_SAMPLE_GAP`` steps apart bracket the grid time. Light states are held from the last sample.

Recordings: windows of one key are joined in step order; a gap of more than one missing window
(``MAX_GAP_STEPS``) starts a new segment (exiD's windows are mostly apart), and a segment is cut into
logs of at most ``LOG_WINDOWS`` windows so that a log's dense (agents x steps) arrays stay small
(a joined highD recording would be about 1,700 agents x 11,000 steps, 1.4 GB). ``find_recordings``
returns the first window of each log, ``Scenario.id`` names the log (key + its first and last name
steps), ``Metadata.recording`` the recording key (train/val splits keep a recording together), and
``timestamps`` are seconds from the recording's step 0. Obstacle ids carry over between windows.

Agents: dynamic obstacles with their ids, box from their rectangle (a circle's diameter; another
shape's bounds), ``AGENT_TYPES`` (motorcycles and bicycles are CYCLIST; SinD's tricycles arrive as
bicycle or motorcycle from the converter; unknown moving obstacles are VEHICLE); static obstacles
are STATIC. Each window's planning-problem vehicle is removed from the obstacles; its solution
(``ksState``) is kept as the VEHICLE track ``pp<first step>`` of its window, boxed by the solution's
vehicle type from commonroad-vehicle-models (KS1: Ford Escort, 4.298 x 1.674 m): its own size is lost.
No ego is set. Map, lights and speed limits: :mod:`~diffplan.scenario.loaders.commonroad_map`; the
default limit where no sign is given is ``DEFAULT_SPEED`` per source (SinD: 50 km/h, a Chinese urban
default; highD/exiD: 130 km/h, the German motorway advisory speed). Every bad input is a DataError.
"""

from __future__ import annotations

import gzip
import hashlib
import itertools
import logging
import re
import zlib
from collections import defaultdict
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from diffplan.errors import DataError
from diffplan.scenario.datatypes import (
    DT,
    AgentTracks,
    AgentType,
    DataValidationError,
    LightState,
    Metadata,
    Scenario,
    TrafficLights,
)
from diffplan.scenario.loaders import commonroad_map

SOURCE = "commonroad"
SOURCES = {"sind": "commonroad-sind", "highd": "commonroad-highd", "exid": "commonroad-exid"}
LICENCE = ("recorded data: the terms of SinD / highD / exiD (levelXdata), research use only; CommonRoad "
           "conversion from commonroad-drivability-checker (BSD-3)")
DEFAULT_SPEED = {"commonroad-sind": 50 / 3.6, "commonroad-highd": 130 / 3.6, "commonroad-exid": 130 / 3.6,
                 SOURCE: float("nan")}
AGENT_TYPES: Mapping[str, AgentType] = {
    "car": AgentType.VEHICLE, "truck": AgentType.VEHICLE, "bus": AgentType.VEHICLE, "taxi": AgentType.VEHICLE,
    "priorityVehicle": AgentType.VEHICLE, "parkedVehicle": AgentType.VEHICLE, "train": AgentType.VEHICLE,
    "unknown": AgentType.VEHICLE, "motorcycle": AgentType.CYCLIST, "bicycle": AgentType.CYCLIST,
    "pedestrian": AgentType.PEDESTRIAN,
}
WINDOW_GLOBS = ("*.cr.xml.gz", "*.cr.xml")
MAX_XML_BYTES = 200 * 2**20
NAME = re.compile(r"^(?P<prefix>[A-Z]{3}_(?P<map>[A-Za-z]+?)(?P<digits>\d*)-(?P<mapid>\d+))_(?P<config>\d+)_T-"
                  r"(?P<last>\d+)\.cr\.xml(?:\.gz)?$")
BOUNDARY_STEPS = 0.2
MAX_SAMPLE_GAP = 1.0 + BOUNDARY_STEPS + 1e-6
MAX_GAP_STEPS = 77  #: name steps between one window's last and the next one's first still joined
LOG_WINDOWS = 10
MOVING_SPEED = 2.0  #: m/s; steps this fast estimate the step factor
STEP_FACTOR_TOLERANCE = 0.1
MIN_FACTOR_SAMPLES = 20

log = logging.getLogger(__name__)
FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class Window:
    path: Path
    key: str  # recording key
    prefix: str
    first: int  # first step per the name
    last: int


# ---------------------------------------------------------------- names and discovery

def parse_name(path: Path) -> Window:
    """The recording key and name steps of one window file (module docstring)."""
    m = NAME.match(path.name)
    if m is None:
        raise DataError(path, "file name", path.name, "not a CommonRoad <prefix>_<config>_T-<last>.cr.xml(.gz) name")
    config, last, digits = m["config"], int(m["last"]), m["digits"]
    if digits and config.startswith(digits) and len(config) > len(digits):
        return Window(path, m["prefix"], m["prefix"], int(config[len(digits):]), last)
    splits = [(last - int(config[k:]), k) for k in range(len(config)) if int(config[k:]) <= last]
    if not splits:
        raise DataError(path, "file name", path.name, f"no first step in {config!r} is at most the last step {last}")
    _, k = min(splits)
    key = m["prefix"] + (f"_{config[:k]}" if k else "")
    return Window(path, key, m["prefix"], int(config[k:]), last)


def _windows_in(folder: Path) -> list[Window]:
    files = {p for g in WINDOW_GLOBS for p in folder.glob(g)}
    return [parse_name(p) for p in sorted(files) if NAME.match(p.name)]


def group_logs(windows: list[Window]) -> list[list[Window]]:
    """Windows -> logs: per key in step order, split at gaps and every LOG_WINDOWS windows."""
    by_key: dict[str, list[Window]] = defaultdict(list)
    for w in windows:
        by_key[w.key].append(w)
    logs: list[list[Window]] = []
    for key in sorted(by_key):
        ws = sorted(by_key[key], key=lambda w: (w.first, w.last))
        for a, b in itertools.pairwise(ws):
            if b.first <= a.last - 2:
                raise DataError(b.path, "file name", b.path.name, f"overlaps {a.path.name}")
        segment: list[Window] = []
        for w in ws:
            if segment and (w.first - segment[-1].last > MAX_GAP_STEPS or len(segment) == LOG_WINDOWS):
                logs.append(segment)
                segment = []
            segment.append(w)
        logs.append(segment)
    return logs


def find_recordings(path: Path) -> list[Path]:
    """The first window of every log (module docstring) in a folder, or of the log a window is in."""
    path = Path(path)
    if not path.exists():
        raise DataError(path, "path", str(path), "does not exist")
    if path.is_file():
        return [_log_of(path)[0].path]
    return [ws[0].path for ws in group_logs(_windows_in(path))]


def _log_of(path: Path) -> list[Window]:
    if path.is_dir():
        logs = group_logs(_windows_in(path))
        if len(logs) != 1:
            raise DataError(path, "recording", len(logs), "expected a folder with one log; pass a window file")
        return logs[0]
    target = parse_name(path)
    for ws in group_logs(_windows_in(path.parent)):
        if any(w.path == target.path for w in ws):
            return ws
    raise DataError(path, "path", str(path), "does not exist")


# ---------------------------------------------------------------- safe reading

def read_bytes(path: Path) -> bytes:
    """The file's XML bytes (gunzipped in memory, at most MAX_XML_BYTES)."""
    try:
        if path.name.endswith(".gz"):
            with gzip.open(path, "rb") as f:
                data = f.read(MAX_XML_BYTES + 1)
        else:
            data = path.read_bytes()
    except (OSError, EOFError, zlib.error) as e:
        raise DataError(path, "gzip" if path.name.endswith(".gz") else "file", path.name,
                        f"cannot read: {e}") from None
    if len(data) > MAX_XML_BYTES:
        raise DataError(path, "size", f"> {MAX_XML_BYTES} bytes", "expands beyond the limit")
    return data


def safe_tree(path: Path, data: bytes, root_tag: str) -> Any:
    """The document parsed without entities, network or huge trees; refused with a DOCTYPE."""
    from lxml import etree

    parser = etree.XMLParser(resolve_entities=False, no_network=True, huge_tree=False, load_dtd=False)
    try:
        root = etree.fromstring(data, parser)
    except etree.XMLSyntaxError as e:
        raise DataError(path, "xml", getattr(e, "lineno", None), f"not well-formed XML: {e.msg}") from None
    doctype = root.getroottree().docinfo.doctype
    if doctype:
        raise DataError(path, "DOCTYPE", doctype, "CommonRoad files declare none; refused (entity expansion)")
    if root.tag != root_tag:
        raise DataError(path, "root element", root.tag, f"expected <{root_tag}>")
    return root


@contextmanager
def _quiet() -> Iterator[None]:
    """commonroad-io logs a warning per deprecated 2020a intersection field; keep it below the CLI."""
    lg = logging.getLogger("commonroad")
    level = lg.level
    lg.setLevel(logging.ERROR)
    try:
        yield
    finally:
        lg.setLevel(level)


_MAP_TAGS = ("lanelet", "trafficSign", "intersection")


def read_window(path: Path, with_map: bool, map_digest: str | None) -> tuple[Any, str]:
    """The commonroad-io Scenario of one window and the digest of its map elements.

    Without ``with_map`` the lanelets, signs and intersections are checked against ``map_digest``
    and left out of what commonroad-io reads (they are the same in every window of a recording).
    """
    from commonroad.common.reader.file_reader_xml import XMLFileReader
    from lxml import etree

    data = read_bytes(path)
    root = safe_tree(path, data, "commonRoad")
    map_nodes = [n for n in root if n.tag in _MAP_TAGS]
    digest = hashlib.sha256(b"".join(etree.tostring(n) for n in map_nodes)).hexdigest()
    if not with_map:
        if digest != map_digest:
            raise DataError(path, "lanelet network", digest[:12], "differs from the first window's of the recording")
        for n in map_nodes:
            root.remove(n)
        data = etree.tostring(root)
    try:
        with _quiet():
            scenario, _ = XMLFileReader(data).open()
    except DataError:
        raise
    except Exception as e:  # commonroad-io raises bare Exception/AssertionError/ValueError on bad content
        raise DataError(path, "commonroad", type(e).__name__, f"commonroad-io cannot read it: {e}") from None
    return scenario, digest


def read_solution(window: Path) -> tuple[int, list[Any], tuple[float, float]] | None:
    """(planning problem id, ksStates, (length, width)) of the window's solution, None without one."""
    from commonroad.common.solution import CommonRoadSolutionReader

    base = window.name.removesuffix(".gz").removesuffix(".cr.xml")
    found = [p for p in (window.with_name(f"{base}.solution.xml.gz"), window.with_name(f"{base}.solution.xml"))
             if p.is_file()]
    if not found:
        log.debug("%s: no solution file, no planning-problem track", window)
        return None
    path = found[0]
    data = read_bytes(path)
    safe_tree(path, data, "CommonRoadSolution")
    try:
        solution = CommonRoadSolutionReader.fromstring(data.decode())
        pps = solution.planning_problem_solutions
        params = pps[0].vehicle_type
        size = _vehicle_size(params.value)
        return int(pps[0].planning_problem_id), list(pps[0].trajectory.state_list), size
    except Exception as e:  # its reader raises many kinds on bad content
        raise DataError(path, "solution", type(e).__name__, f"commonroad-io cannot read it: {e}") from None


def _vehicle_size(vehicle_type: int) -> tuple[float, float]:
    import importlib

    module = importlib.import_module(f"vehiclemodels.parameters_vehicle{vehicle_type}")
    p = getattr(module, f"parameters_vehicle{vehicle_type}")()
    return float(p.l), float(p.w)


# ---------------------------------------------------------------- samples

@dataclass
class _Agent:
    type: int
    length: float
    width: float
    t: list[float]  # sample times, seconds
    rows: list[tuple[float, float, float, float, float]]  # x, y, heading, vx, vy
    steps: list[int]  # window-local step of each sample (for the step factor)
    window: list[int]


def _state_row(path: Path, what: str, state: Any) -> tuple[float, float, float, float, float]:
    pos = getattr(state, "position", None)
    if not isinstance(pos, np.ndarray) or pos.shape != (2,):
        raise DataError(path, f"{what} position", type(pos).__name__, "expected an exact point")
    values = {"x": float(pos[0]), "y": float(pos[1])}
    for name in ("orientation", "velocity"):
        v = getattr(state, name, None)
        if not isinstance(v, (int, float, np.floating)):
            raise DataError(path, f"{what} {name}", type(v).__name__, "expected an exact number")
        values[name] = float(v)
    # a real velocity_y attribute (PMState: global components); ExtendedPMState only derives one
    vy = getattr(state, "velocity_y", None) if "velocity_y" in state.attributes else None
    for name, v in (*values.items(), ("velocity_y", vy)):
        if v is not None and not np.isfinite(v):
            raise DataError(path, f"{what} {name}", v, "not finite")
    if vy is not None:
        vx, vyf = values["velocity"], float(vy)
    else:
        vx = values["velocity"] * np.cos(values["orientation"])
        vyf = values["velocity"] * np.sin(values["orientation"])
    return values["x"], values["y"], values["orientation"], vx, vyf


def _box(path: Path, oid: int, shape: Any) -> tuple[float, float]:
    if hasattr(shape, "length") and hasattr(shape, "width"):
        size = (float(shape.length), float(shape.width))
    elif hasattr(shape, "radius"):
        size = (2.0 * float(shape.radius),) * 2
    else:
        x0, y0, x1, y1 = shape.shapely_object.bounds
        size = (x1 - x0, y1 - y0)
    if not (np.isfinite(size).all() and min(size) > 0.0):
        raise DataError(path, f"obstacle {oid} shape", size, "box sizes must be positive and finite")
    return size


def _time_step(path: Path, what: str, state: Any) -> int:
    t = getattr(state, "time_step", None)
    if not isinstance(t, (int, np.integer)):
        raise DataError(path, f"{what} time", t, "expected an exact integer time step")
    return int(t)


def _add_obstacles(agents: dict[str, _Agent], path: Path, k: int, scenario: Any) -> int:
    """The window's obstacles as samples at window-local steps (times are filled in later)."""
    n = 0
    for ob in scenario.dynamic_obstacles:
        states = [ob.initial_state] + (list(ob.prediction.trajectory.state_list) if ob.prediction else [])
        _add(agents, path, k, str(ob.obstacle_id), _agent_type(path, ob), _box(path, ob.obstacle_id, ob.obstacle_shape),
             states)
        n = max([n] + [_time_step(path, f"obstacle {ob.obstacle_id}", s) for s in states])
    for ob in scenario.static_obstacles:
        _add(agents, path, k, str(ob.obstacle_id), int(AgentType.STATIC), _box(path, ob.obstacle_id, ob.obstacle_shape),
             [ob.initial_state])
    return n


def _agent_type(path: Path, ob: Any) -> int:
    name = str(ob.obstacle_type.value)
    if name not in AGENT_TYPES:
        return int(AgentType.STATIC)  # buildings, pillars, road boundaries ... that move
    return int(AGENT_TYPES[name])


def _add(agents: dict[str, _Agent], path: Path, k: int, aid: str, atype: int, box: tuple[float, float],
         states: list[Any]) -> None:
    agent = agents.get(aid)
    if agent is None:
        agent = agents[aid] = _Agent(atype, box[0], box[1], [], [], [], [])
    elif agent.type != atype:
        raise DataError(path, f"obstacle {aid} type", AgentType(atype).name, "changes its type between windows")
    for s in states:
        what = f"obstacle {aid} time {getattr(s, 'time_step', '?')}"
        agent.steps.append(_time_step(path, what, s))
        agent.rows.append(_state_row(path, what, s))
        agent.window.append(k)


def step_factor(agents: Mapping[str, _Agent], dt_file: float, path: Path) -> int:
    """The whole factor by which the file's step understates the real one (module docstring)."""
    ratios = []
    for a in agents.values():
        rows, steps, win = np.array(a.rows), np.array(a.steps), np.array(a.window)
        if len(rows) < 2:
            continue
        order = np.lexsort((steps, win))
        rows, steps, win = rows[order], steps[order], win[order]
        nxt = (np.diff(steps) == 1) & (np.diff(win) == 0)
        disp = np.hypot(np.diff(rows[:, 0]), np.diff(rows[:, 1]))
        speed = np.hypot(rows[:, 3], rows[:, 4])
        v = 0.5 * (speed[1:] + speed[:-1])
        ok = nxt & (v > MOVING_SPEED)
        ratios.append(disp[ok] / (v[ok] * dt_file))
    pooled = np.concatenate(ratios) if ratios else np.zeros(0)
    if len(pooled) < MIN_FACTOR_SAMPLES:
        log.info("%s: %d moving steps, too few to check the time step; keeping the file's", path, len(pooled))
        return 1
    ratio = float(np.median(pooled))
    k = max(1, round(ratio))
    if abs(ratio - k) > STEP_FACTOR_TOLERANCE * k:
        raise DataError(path, "timeStepSize", dt_file,
                        f"positions move {ratio:.2f} times the stated velocity per step, not a whole multiple")
    return k


# ---------------------------------------------------------------- the grid

def window_starts(windows: list[Window], steps: list[int], dt: float) -> list[float]:
    """Start time (s from the recording's step 0) of each window (module docstring)."""
    starts: list[float] = []
    for i, (w, n) in enumerate(zip(windows, steps)):
        own = (w.last - n + 1) * dt
        if i and w.first - windows[i - 1].last <= 1:
            starts.append(starts[-1] + (steps[i - 1] - 1 + BOUNDARY_STEPS) * dt)
        else:
            starts.append(max(own, starts[-1] + steps[i - 1] * dt) if i else own)
    return starts


def resample(agents: Mapping[str, _Agent], grid: FloatArray, dt: float) -> AgentTracks:
    """Every agent's samples on the grid (linear, heading by the shortest arc; module docstring)."""
    n, t = len(agents), len(grid)
    out = {k: np.zeros((n, t)) for k in ("x", "y", "heading", "vx", "vy")}
    valid = np.zeros((n, t), bool)
    eps = 1e-6
    for i, a in enumerate(agents.values()):
        ts = np.array(a.t)
        order = np.argsort(ts, kind="stable")
        ts, rows = ts[order], np.array(a.rows)[order]
        lo, hi = np.searchsorted(grid, ts[0] - eps), np.searchsorted(grid, ts[-1] + eps)
        g = grid[lo:hi]
        j = np.clip(np.searchsorted(ts, g + eps, side="right") - 1, 0, len(ts) - 1)
        j1 = np.minimum(j + 1, len(ts) - 1)
        span = ts[j1] - ts[j]
        exact = np.abs(g - ts[j]) <= eps
        ok = exact | ((span > 0) & (span <= MAX_SAMPLE_GAP * dt))
        w = np.where(span > 0, (g - ts[j]) / np.where(span > 0, span, 1.0), 0.0)
        w = np.where(exact, 0.0, w)
        a0, a1 = rows[j], rows[j1]
        for c, name in enumerate(("x", "y", "vx", "vy")):
            col = (0, 1, 3, 4)[c]
            out[name][i, lo:hi] = a0[:, col] + w * (a1[:, col] - a0[:, col])
        dh = (a1[:, 2] - a0[:, 2] + np.pi) % (2 * np.pi) - np.pi
        out["heading"][i, lo:hi] = (a0[:, 2] + w * dh + np.pi) % (2 * np.pi) - np.pi
        valid[i, lo:hi] = ok
    arrays = {k: np.where(valid, v, 0.0) for k, v in out.items()}
    length = np.array([a.length for a in agents.values()])[:, None] * valid
    width = np.array([a.width for a in agents.values()])[:, None] * valid
    types = np.array([a.type for a in agents.values()], np.int8)
    return AgentTracks(ids=np.array(list(agents), dtype=str), types=types,
                       length=np.where(valid, length, 0.0), width=np.where(valid, width, 0.0), valid=valid, **arrays)


def _lights(windows: list[Window], scenarios: list[Any], starts: list[float], steps: list[int], grid: FloatArray,
            dt: float, lane_lights: Mapping[str, tuple[int, ...]]) -> TrafficLights:
    light_ids = sorted({i for ids in lane_lights.values() for i in ids})
    if not light_ids:
        return TrafficLights()
    codes = np.full((len(light_ids), len(grid)), int(LightState.UNKNOWN), np.int8)
    for w, sc, t0, n in zip(windows, scenarios, starts, steps):
        lights = {int(tl.traffic_light_id): tl for tl in sc.lanelet_network.traffic_lights}
        inside = (grid >= t0 - 1e-6) & (grid < t0 + (n - 1 + BOUNDARY_STEPS) * dt - 1e-6)
        local = np.clip(np.floor((grid[inside] - t0) / dt + 1e-6).astype(int), 0, n - 1)
        for r, lid in enumerate(light_ids):
            if lid not in lights:
                raise DataError(w.path, "trafficLight", lid, "referenced by a lanelet but not in this window")
            codes[r, inside] = commonroad_map.light_codes(lights[lid], n)[local]
    row = {lid: r for r, lid in enumerate(light_ids)}
    lanes = sorted(lane_lights, key=lambda s: (len(s), s))
    states = np.stack([commonroad_map.combine_lights(codes[[row[i] for i in lane_lights[lane]]]) for lane in lanes])
    return TrafficLights(tuple(lanes), states)


# ---------------------------------------------------------------- the recording

def _source(scenario: Any) -> str:
    text = f"{getattr(scenario.file_information, 'source', '')} {scenario.scenario_id}".lower()
    for key, source in SOURCES.items():
        if key in text:
            return source
    return SOURCE


def load_recording(path: Path) -> Scenario:
    """The log that a window file (or a folder holding one log) belongs to, as a validated Scenario."""
    path = Path(path)
    if not path.exists():
        raise DataError(path, "path", str(path), "does not exist")
    windows = _log_of(path)
    agents: dict[str, _Agent] = {}
    scenarios, steps = [], []
    digest = None
    solutions = []
    for k, w in enumerate(windows):
        sc, d = read_window(w.path, k == 0, digest)
        digest = digest or d
        last = _add_obstacles(agents, w.path, k, sc)
        sol = read_solution(w.path)
        solutions.append(sol)
        if sol is not None:
            last = max([last] + [_time_step(w.path, "ksState", s) for s in sol[1]])
        n = last + 1
        if not (w.first - 1 <= w.last - n + 1 <= w.first):
            raise DataError(w.path, "time steps", n, f"do not fit the name's steps {w.first}-{w.last}")
        scenarios.append(sc)
        steps.append(n)
    first = scenarios[0]
    dt_file = float(first.dt)
    for w, sc in zip(windows, scenarios):
        if float(sc.dt) != dt_file:
            raise DataError(w.path, "timeStepSize", float(sc.dt), f"differs from the first window's {dt_file}")
    for k, (w, sol) in enumerate(zip(windows, solutions)):
        if sol is not None:
            _, states, size = sol
            _add(agents, w.path.with_name(w.path.name.replace(".cr.xml", ".solution.xml")), k,
                 f"pp{w.last - steps[k] + 1}", int(AgentType.VEHICLE), size, states)
    dt = dt_file * step_factor(agents, dt_file, windows[0].path)
    starts = window_starts(windows, steps, dt)
    for a in agents.values():
        a.t = [starts[k] + s * dt for k, s in zip(a.window, a.steps)]
    t0, t_end = starts[0], starts[-1] + (steps[-1] - 1) * dt
    grid: FloatArray = t0 + np.arange(int(np.floor((t_end - t0) / DT + 1e-6)) + 1, dtype=np.float64) * DT
    source = _source(first)
    lane_map = commonroad_map.lane_map(first.lanelet_network, windows[0].path, DEFAULT_SPEED[source])
    lights = _lights(windows, scenarios, starts, steps, grid, dt,
                     commonroad_map.lights_of_lanes(first.lanelet_network, windows[0].path))
    log_id = f"{windows[0].key}_{windows[0].last - steps[0] + 1}-{windows[-1].last}"
    location = f"{windows[0].prefix.split('_', 1)[1].rsplit('-', 1)[0]}"
    scenario = Scenario(
        id=log_id, timestamps=grid, tracks=resample(agents, grid, dt), map=lane_map,
        metadata=Metadata(source=source, recording=windows[0].key, location=location, licence=LICENCE),
        traffic_lights=lights)
    try:
        return scenario.validate()
    except DataValidationError as e:
        raise DataError(windows[0].path, "scenario", log_id, str(e)) from None


__all__ = ["AGENT_TYPES", "DEFAULT_SPEED", "LICENCE", "SOURCE", "SOURCES", "Window", "find_recordings",
           "group_logs", "load_recording", "parse_name", "read_bytes", "safe_tree", "step_factor",
           "window_starts"]
