"""Runs as MCAP files with Foxglove's well-known schemas, for the Foxglove app's 3D and Plot panels.

:class:`McapRecorder` takes plain numbers and arrays, so any caller can record: the SIL
(``diffplan sil --record``) and the closed-loop evaluation. Conventions:

- times ``t`` are seconds of the run (float, >= 0): a message's MCAP log time (and the stamp in the
  message) is ``round(t * 1e9)`` ns, so step k of a 10 Hz run lies at k * 0.1 s;
- positions are world metres in the frame ``map`` (z = 0 is the road), headings radians from +x,
  counter-clockwise; the ego frame ``ego`` (on ``/tf``) sits at the ego box centre;
- the file is written to ``<path>.tmp`` and renamed to ``path`` on a clean close, so a crashed run
  never leaves a half-written file under the final name.

Topics (schema):

============================  ============================  =====================================
topic                         schema                        what
============================  ============================  =====================================
``/map``                      foxglove.SceneUpdate          lanes, boundaries, drivable area,
                                                            crosswalks, route (line primitives)
``/ego/pose``                 foxglove.PoseInFrame          ego box centre and heading
``/tf``                       foxglove.FrameTransforms      map -> ego (a 3D panel can follow it)
``/ego/box``                  foxglove.SceneUpdate          the ego box (a cube)
``/ego/state``                diffplan.ego.state (JSON)     speed, acceleration, yaw rate, ...
``/planner/plan``             foxglove.SceneUpdate          the plan and its candidates (lines)
``/planner/predictions``      foxglove.SceneUpdate          the agents' futures the planner
                                                            predicted (lines, by agent type)
``/agents``                   foxglove.SceneUpdate          one cube per agent, entity id = its id
``/traffic_lights``           foxglove.SceneUpdate          lit lanes, coloured by state
any other (``series``)        diffplan.<topic> (JSON)       numbers for the Plot panel
============================  ============================  =====================================

:func:`record_log` writes a whole closed-loop :class:`~diffplan.sim.datatypes.SimulationLog`.
"""

from __future__ import annotations

import math
import os
from collections import Counter
from collections.abc import Callable, Iterable, Mapping, Sequence
from functools import partial
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING, Any

import foxglove
import numpy as np
import shapely
from foxglove.channels import FrameTransformsChannel, PoseInFrameChannel, SceneUpdateChannel
from foxglove.messages import (
    Color,
    CubePrimitive,
    FrameTransform,
    FrameTransforms,
    KeyValuePair,
    LinePrimitive,
    LinePrimitiveLineType,
    Point3,
    Pose,
    PoseInFrame,
    Quaternion,
    SceneEntity,
    SceneEntityDeletion,
    SceneEntityDeletionType,
    SceneUpdate,
    TextPrimitive,
    Timestamp,
    Vector3,
)
from numpy.typing import ArrayLike, NDArray

from diffplan.scenario.datatypes import DT, AgentType, LightState
from diffplan.viz.bev import AGENT_COLORS, EGO_COLOR, LIGHT_COLORS

if TYPE_CHECKING:
    from diffplan.sim.datatypes import SimulationLog

FRAME = "map"
EGO_FRAME = "ego"
TOPIC_MAP = "/map"
TOPIC_EGO_POSE = "/ego/pose"
TOPIC_TF = "/tf"
TOPIC_EGO_BOX = "/ego/box"
TOPIC_EGO_STATE = "/ego/state"
TOPIC_PLAN = "/planner/plan"
TOPIC_PREDICTIONS = "/planner/predictions"
TOPIC_AGENTS = "/agents"
TOPIC_LIGHTS = "/traffic_lights"
#: the LLM-feature and scheduler series (SIL: ``diffplan.deploy.record``; evaluation: ``mcap_rollout``)
TOPIC_LLM_FEATURE = "/llm/feature"
TOPIC_COMPLEXITY = "/scheduler/complexity"

#: box heights (m) by agent type, for the 3D view only (the data are 2-D)
HEIGHTS = {AgentType.VEHICLE: 1.6, AgentType.PEDESTRIAN: 1.8, AgentType.CYCLIST: 1.7, AgentType.STATIC: 1.0}
EGO_HEIGHT = 1.7


RGBA = tuple[float, float, float, float]


def _rgba(hex_colour: str, alpha: float = 1.0) -> RGBA:
    h = hex_colour.lstrip("#")
    return int(h[0:2], 16) / 255, int(h[2:4], 16) / 255, int(h[4:6], 16) / 255, alpha


def _color(c: RGBA) -> Color:
    return Color(r=c[0], g=c[1], b=c[2], a=c[3])


# the colours of the BEV pictures, so that both views read alike (they draw no unknown light)
AGENT_COLOURS = {kind: _rgba(hex_colour, 0.9) for kind, hex_colour in AGENT_COLORS.items()}
LIGHT_COLOURS = {**{state: _rgba(hex_colour) for state, hex_colour in LIGHT_COLORS.items()},
                 LightState.UNKNOWN: _rgba("#8c8c8c", 0.6)}
EGO_COLOUR = _rgba(EGO_COLOR, 0.95)
PLAN_COLOUR = _rgba("#2ca02c")
CANDIDATE_COLOUR = _rgba("#17becf", 0.5)
#: (colour, line thickness in m, z in m) of each map layer; higher layers drawn above lower ones
MAP_STYLE = {"drivable": (_rgba("#5a5a5a", 0.8), 0.15, 0.00), "boundaries": (_rgba("#b0b0b0", 0.9), 0.08, 0.01),
             "lanes": (_rgba("#e0e0e0", 0.5), 0.05, 0.02), "crosswalks": (_rgba("#f0f0f0", 0.9), 0.2, 0.02),
             "route": (_rgba("#55a868", 0.45), 1.0, 0.03)}
PLAN_THICKNESS, CANDIDATE_THICKNESS, PREDICTION_THICKNESS = 0.35, 0.1, 0.12  #: m
LIGHT_THICKNESS = 0.4  #: m


def _ns(t: float) -> int:
    if not math.isfinite(t) or t < 0:
        raise ValueError(f"a time must be finite seconds >= 0, got {t!r}")
    return round(t * 1e9)


def _stamp(ns: int) -> Timestamp:
    return Timestamp(ns // 1_000_000_000, ns % 1_000_000_000)


def _yaw(heading: float) -> Quaternion:
    return Quaternion(x=0.0, y=0.0, z=math.sin(heading / 2), w=math.cos(heading / 2))


def _pose(x: float, y: float, z: float = 0.0, heading: float = 0.0) -> Pose:
    return Pose(position=Vector3(x=x, y=y, z=z), orientation=_yaw(heading))


def _polyline(name: str, arr: ArrayLike, min_points: int = 2) -> NDArray[np.float64]:
    """(N, 2) finite float points from (N, >= 2) input (a heading column is dropped)."""
    a = np.asarray(arr, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] < 2 or a.shape[0] < min_points:
        raise ValueError(f"{name}: expected (N >= {min_points}, 2) points, got shape {a.shape}")
    if not np.isfinite(a[:, :2]).all():
        raise ValueError(f"{name}: points must be finite")
    return a[:, :2]


def _line(points: NDArray[np.float64], colour: RGBA, thickness: float, z: float,
          kind: LinePrimitiveLineType = LinePrimitiveLineType.LineStrip) -> LinePrimitive:
    return LinePrimitive(type=kind, pose=_pose(0.0, 0.0, z), thickness=thickness, scale_invariant=False,
                         points=[Point3(x=float(px), y=float(py), z=0.0) for px, py in points], color=_color(colour))


class McapRecorder:
    """One MCAP file of one run (see the module docstring for topics, units and frames).

    Use as a context manager; the file appears under ``path`` when the block ends without an
    exception (on an exception the partial file is removed). ``metadata`` (string pairs, e.g. the
    scenario id and planner) is stored as the MCAP metadata record ``diffplan``. ``counts`` holds
    the messages written per topic. Messages are stored in the order of the calls: call in time
    order (the reader and the Foxglove app sort by log time anyway).
    """

    def __init__(self, path: str | Path, metadata: Mapping[str, str] | None = None) -> None:
        self.path = Path(path)
        self.tmp = self.path.with_name(self.path.name + ".tmp")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.counts: Counter[str] = Counter()
        self._context = foxglove.Context()  # private, so that two recorders never share a channel
        self._writer: foxglove.MCAPWriter | None = foxglove.open_mcap(self.tmp, allow_overwrite=True,
                                                                      context=self._context)
        self._scenes: dict[str, SceneUpdateChannel] = {}
        self._series: dict[str, tuple[foxglove.Channel, frozenset[str]]] = {}
        self._pose = PoseInFrameChannel(TOPIC_EGO_POSE, context=self._context)
        self._tf = FrameTransformsChannel(TOPIC_TF, context=self._context)
        self._agent_ids: set[str] = set()
        if metadata:
            self._writer.write_metadata("diffplan", {str(k): str(v) for k, v in metadata.items()})

    # ------------------------------------------------------------------ file
    def __enter__(self) -> McapRecorder:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

    def close(self) -> Path:
        """Finish the file and move it to ``path``; returns ``path``."""
        if self._writer is None:
            return self.path
        self._finish()
        os.replace(self.tmp, self.path)
        return self.path

    def abort(self) -> None:
        """Stop recording and remove the partial file."""
        if self._writer is not None:
            self._finish()
        self.tmp.unlink(missing_ok=True)

    def _finish(self) -> None:
        assert self._writer is not None
        self._writer.close()
        self._writer = None
        for scene in self._scenes.values():
            scene.close()
        for channel, _ in self._series.values():
            channel.close()
        self._pose.close()
        self._tf.close()

    def _log(self, topic: str, t: float, log: Callable[[int], None]) -> None:
        if self._writer is None:
            raise ValueError(f"{self.path}: the recorder is closed")
        log(_ns(t))
        self.counts[topic] += 1

    def _scene(self, topic: str, t: float, entities: Sequence[SceneEntity],
               deletions: Sequence[str] = ()) -> None:
        channel = self._scenes.get(topic)
        if channel is None:
            channel = self._scenes[topic] = SceneUpdateChannel(topic, context=self._context)
        gone = [SceneEntityDeletion(timestamp=_stamp(_ns(t)), type=SceneEntityDeletionType.MatchingId, id=i)
                for i in deletions]
        update = SceneUpdate(deletions=gone, entities=list(entities))
        self._log(topic, t, lambda ns: channel.log(update, log_time=ns))

    def _entity(self, t: float, id: str, **primitives: Any) -> SceneEntity:
        return SceneEntity(timestamp=_stamp(_ns(t)), frame_id=FRAME, id=id, **primitives)

    # ------------------------------------------------------------------ what a run shows
    def map(self, t: float, lanes: Sequence[ArrayLike], boundaries: Sequence[ArrayLike] = (),
            drivable: Sequence[ArrayLike] = (), crosswalks: Sequence[ArrayLike] = (),
            route: Sequence[ArrayLike] = ()) -> None:
        """The map, once per run, on ``/map``: lane centrelines, lane boundaries and the route as
        (N, 2) polylines, drivable-area and crosswalk outlines as (N, 2) rings (closed by the line
        loop; a repeated first point is harmless). One entity per layer (``lanes``, ``boundaries``,
        ``drivable``, ``crosswalks``, ``route``), kept for the whole run."""
        layers: dict[str, tuple[Sequence[ArrayLike], LinePrimitiveLineType, int]] = {
            "drivable": (drivable, LinePrimitiveLineType.LineLoop, 3),
            "boundaries": (boundaries, LinePrimitiveLineType.LineStrip, 2),
            "lanes": (lanes, LinePrimitiveLineType.LineStrip, 2),
            "crosswalks": (crosswalks, LinePrimitiveLineType.LineLoop, 3),
            "route": (route, LinePrimitiveLineType.LineStrip, 2)}
        entities = []
        for name, (lines, kind, min_points) in layers.items():
            colour, thickness, z = MAP_STYLE[name]
            prims = [_line(_polyline(f"map {name}[{i}]", p, min_points), colour, thickness, z, kind)
                     for i, p in enumerate(lines)]
            if prims:
                entities.append(self._entity(t, name, lines=prims))
        self._scene(TOPIC_MAP, t, entities)

    def ego(self, t: float, x: float, y: float, heading: float, speed: float, length: float, width: float, *,
            accel: float | None = None, yaw_rate: float | None = None, steering: float | None = None) -> None:
        """The ego at ``t``: box centre (x, y) m and heading rad on ``/ego/pose`` (and as the ``ego``
        frame on ``/tf``), its length x width m box on ``/ego/box``, and speed m/s (with, where
        given, acceleration m/s², yaw rate rad/s and steering angle rad) on ``/ego/state``."""
        vals = [x, y, heading, speed, length, width]
        if not all(math.isfinite(float(v)) for v in vals) or length <= 0 or width <= 0:
            raise ValueError(f"ego at t={t}: pose and speed must be finite and the box positive, got {vals}")
        x, y, heading = float(x), float(y), float(heading)
        msg = PoseInFrame(timestamp=_stamp(_ns(t)), frame_id=FRAME, pose=_pose(x, y, 0.0, heading))
        self._log(TOPIC_EGO_POSE, t, lambda ns: self._pose.log(msg, log_time=ns))
        tf = FrameTransforms(transforms=[FrameTransform(timestamp=_stamp(_ns(t)), parent_frame_id=FRAME,
                                                        child_frame_id=EGO_FRAME, translation=Vector3(x=x, y=y, z=0.0),
                                                        rotation=_yaw(heading))])
        self._log(TOPIC_TF, t, lambda ns: self._tf.log(tf, log_time=ns))
        cube = CubePrimitive(pose=_pose(x, y, EGO_HEIGHT / 2, heading),
                             size=Vector3(x=float(length), y=float(width), z=EGO_HEIGHT), color=_color(EGO_COLOUR))
        self._scene(TOPIC_EGO_BOX, t, [self._entity(t, "ego", cubes=[cube])])
        state = {"x": x, "y": y, "heading": heading, "speed": float(speed), "accel": accel, "yaw_rate": yaw_rate,
                 "steering": steering}
        self.series(t, TOPIC_EGO_STATE, {k: float(v) for k, v in state.items() if v is not None})

    def plan(self, t: float, xy: ArrayLike, candidates: ArrayLike | None = None) -> None:
        """A plan made at ``t`` on ``/planner/plan``: ``xy`` (K, 2) world points (a (K, 3) pose array
        is fine; headings are not drawn) as a thick line, ``candidates`` (C, K', 2 or 3) the
        alternatives the planner weighed as thin lines. Each plan replaces the previous one."""
        plan = _polyline(f"plan at t={t}", xy)
        entities = [self._entity(t, "plan", lines=[_line(plan, PLAN_COLOUR, PLAN_THICKNESS, 0.06)])]
        cands = np.zeros((0, 0, 2)) if candidates is None else np.asarray(candidates, dtype=np.float64)
        if cands.ndim != 3 or cands.shape[2] < 2:
            raise ValueError(f"candidates at t={t}: expected (C, K, 2 or 3), got shape {cands.shape}")
        lines = [_line(_polyline(f"candidate {i} at t={t}", c), CANDIDATE_COLOUR, CANDIDATE_THICKNESS, 0.05)
                 for i, c in enumerate(cands)]
        # always sent, also empty, so that a plan without candidates clears the previous ones
        entities.append(self._entity(t, "candidates", lines=lines))
        self._scene(TOPIC_PLAN, t, entities)

    def predictions(self, t: float, futures: Sequence[ArrayLike], types: ArrayLike) -> None:
        """The agents' futures the planner predicted at ``t`` on ``/planner/predictions``: one (Q, 2)
        world path per agent (box centres), ``types`` (A,) their AgentType codes, drawn in the agent
        colours. Each call replaces the previous predictions (an empty one clears them)."""
        kinds = np.asarray(types).reshape(-1)
        if len(kinds) != len(futures):
            raise ValueError(f"predictions at t={t}: {len(futures)} paths but {len(kinds)} types")
        lines = []
        for i, (path, code) in enumerate(zip(futures, kinds, strict=True)):
            kind = AgentType(int(code)) if int(code) in set(AgentType) else AgentType.STATIC
            lines.append(_line(_polyline(f"prediction {i} at t={t}", path), AGENT_COLOURS[kind],
                               PREDICTION_THICKNESS, 0.04))
        self._scene(TOPIC_PREDICTIONS, t, [self._entity(t, "predictions", lines=lines)])

    def agents(self, t: float, ids: Sequence[str] | ArrayLike, types: ArrayLike, x: ArrayLike, y: ArrayLike,
               heading: ArrayLike, length: ArrayLike, width: ArrayLike) -> None:
        """The agents present at ``t`` on ``/agents``: ids (N,) str, types (N,) AgentType codes, box
        centres x, y (N,) m, headings (N,) rad, lengths and widths (N,) m. One cube entity per agent
        with the agent id as entity id (and a label); an agent absent since the previous call is
        deleted."""
        names = [str(i) for i in np.asarray(ids).reshape(-1)]
        cols = {k: np.asarray(v, dtype=np.float64).reshape(-1)
                for k, v in (("types", types), ("x", x), ("y", y), ("heading", heading), ("length", length),
                             ("width", width))}
        bad = {k: v.shape for k, v in cols.items() if v.shape != (len(names),)}
        if bad:
            raise ValueError(f"agents at t={t}: {len(names)} ids but shapes {bad}")
        if len(set(names)) != len(names):
            raise ValueError(f"agents at t={t}: duplicate ids")
        if not all(np.isfinite(v).all() for v in cols.values()):
            raise ValueError(f"agents at t={t}: values must be finite")
        entities = []
        for k, name in enumerate(names):
            kind = AgentType(int(cols["types"][k])) if int(cols["types"][k]) in set(AgentType) else AgentType.STATIC
            h = HEIGHTS[kind]
            px, py, ph = float(cols["x"][k]), float(cols["y"][k]), float(cols["heading"][k])
            cube = CubePrimitive(pose=_pose(px, py, h / 2, ph),
                                 size=Vector3(x=float(cols["length"][k]), y=float(cols["width"][k]), z=h),
                                 color=_color(AGENT_COLOURS[kind]))
            label = TextPrimitive(pose=_pose(px, py, h + 0.5), billboard=True, font_size=12.0, scale_invariant=True,
                                  color=_color(_rgba("#ffffff")), text=name)
            entities.append(self._entity(t, name, cubes=[cube], texts=[label],
                                         metadata=[KeyValuePair(key="type", value=kind.name.lower())]))
        gone = sorted(self._agent_ids - set(names))
        self._agent_ids = set(names)
        self._scene(TOPIC_AGENTS, t, entities, gone)

    def lights(self, t: float, polylines: Sequence[ArrayLike], states: Sequence[int] | ArrayLike) -> None:
        """Traffic lights at ``t`` on ``/traffic_lights``: each lit lane's (N, 2) polyline (e.g. its
        centreline) coloured by its :class:`~diffplan.scenario.datatypes.LightState` code
        (0 green, 1 yellow, 2 red, 3 unknown). Replaces the previous lights."""
        codes = [int(s) for s in np.asarray(states).reshape(-1)]
        if len(codes) != len(polylines):
            raise ValueError(f"lights at t={t}: {len(polylines)} polylines but {len(codes)} states")
        known = {int(s) for s in LightState}
        if not set(codes) <= known:
            raise ValueError(f"lights at t={t}: unknown light states {sorted(set(codes) - known)}")
        lines = [_line(_polyline(f"light {i} at t={t}", p), LIGHT_COLOURS[LightState(c)], LIGHT_THICKNESS, 0.07)
                 for i, (p, c) in enumerate(zip(polylines, codes))]
        self._scene(TOPIC_LIGHTS, t, [self._entity(t, "lights", lines=lines)])

    def series(self, t: float, topic: str, values: Mapping[str, float]) -> None:
        """Numbers at ``t`` on ``topic`` for the Plot panel (``topic.field``), JSON with a JSON schema
        named ``diffplan.<topic with dots>``. The fields of a topic are fixed by its first message;
        a later one may leave some out, not add new ones. Non-finite values are written as null."""
        if not topic.startswith("/") or topic in (TOPIC_MAP, TOPIC_EGO_POSE, TOPIC_TF, TOPIC_EGO_BOX, TOPIC_PLAN,
                                                  TOPIC_AGENTS, TOPIC_LIGHTS):
            raise ValueError(f"series topic {topic!r}: must start with '/' and not be a scene topic")
        if not values:
            raise ValueError(f"series {topic} at t={t}: no values")
        fields = frozenset(values)
        if topic not in self._series:
            schema = {"title": "diffplan" + topic.replace("/", "."), "type": "object",
                      "properties": {k: {"type": ["number", "null"]} for k in sorted(fields)}}
            self._series[topic] = (foxglove.Channel(topic, schema=schema, context=self._context), fields)
        channel, known = self._series[topic]
        if not fields <= known:
            raise ValueError(f"series {topic} at t={t}: fields {sorted(fields - known)} are not in its schema "
                             f"({sorted(known)})")
        doc = {k: (float(v) if math.isfinite(float(v)) else None) for k, v in values.items()}
        self._log(topic, t, lambda ns: channel.log(doc, log_time=ns))


# ---------------------------------------------------------------------- a whole closed-loop run
#: a plan for :func:`record_log`: (time s, poses (K, 2 or 3), candidates (C, K', 2 or 3) or None)
PlanRecord = tuple[float, ArrayLike, ArrayLike | None]
def llm_update_series(call: int, iteration: int, norm: float, age_s: float, llm_ms: float, complexity: float,
                      reuse_frames: int) -> tuple[tuple[str, dict[str, float]], tuple[str, dict[str, float]]]:
    """The ``/llm/feature`` and ``/scheduler/complexity`` messages of one LLM feature update (the
    episode's ``call``-th, made for step ``iteration``), as the SIL and the evaluation record them."""
    return ((TOPIC_LLM_FEATURE, {"call": float(call), "iteration": float(iteration), "norm": float(norm),
                                 "age_s": float(age_s), "llm_ms": float(llm_ms)}),
            (TOPIC_COMPLEXITY, {"complexity": float(complexity), "reuse_frames": float(reuse_frames),
                                "reuse_s": float(reuse_frames) * DT}))


#: a series message for :func:`record_log`: (time s, topic, values)
SeriesRecord = tuple[float, str, Mapping[str, float]]


def _rings(geom: shapely.Geometry) -> list[NDArray[np.float64]]:
    polys = list(getattr(geom, "geoms", [geom]))
    out = []
    for p in polys:
        if isinstance(p, shapely.Polygon) and not p.is_empty:
            out += [np.asarray(r.coords)[:, :2] for r in (p.exterior, *p.interiors)]
    return out


def record_map(rec: McapRecorder, sim_log: SimulationLog, t: float = 0.0) -> None:
    """The scenario's map on ``/map``: centrelines, both boundaries of every lane, the drivable area
    the metrics use (the union of the drivable-area polygons and every lane surface), crosswalks and
    the route lanes' centrelines."""
    m = sim_log.scenario.map
    lanes = list(m.lanes.values())
    rec.map(t, lanes=[ln.centerline for ln in lanes],
            boundaries=[b for ln in lanes for b in (ln.left_boundary, ln.right_boundary)],
            drivable=_rings(m.drivable_area), crosswalks=list(m.crosswalks),
            route=[m.lanes[lid].centerline for lid in sim_log.scenario.route if lid in m.lanes])


def record_step(rec: McapRecorder, sim_log: SimulationLog, k: int) -> None:
    """Step ``k`` of the log at its time stamp: ego, the agents valid then and (when the scenario has
    lights) the lights, as the simulator saw them at ``scenario.current_step + k``."""
    t = float(sim_log.timestamps[k])
    e, v = sim_log.ego, sim_log.vehicle
    cx, cy = sim_log.ego.center(v)[k]
    rec.ego(t, float(cx), float(cy), float(e.heading[k]), float(e.speed[k]), v.length, v.width,
            accel=float(e.ax[k]), yaw_rate=float(e.yaw_rate[k]), steering=float(e.steering_angle[k]))
    a = sim_log.agents
    rows = np.flatnonzero(a.valid[:, k])
    rec.agents(t, a.ids[rows], a.types[rows], a.x[rows, k], a.y[rows, k], a.heading[rows, k], a.length[rows, k],
               a.width[rows, k])
    scn = sim_log.scenario
    tl, step = scn.traffic_lights, scn.current_step + k
    if tl.lane_ids and step < tl.states.shape[1]:
        lit = [(scn.map.lanes[lid].centerline, int(s)) for lid, s in zip(tl.lane_ids, tl.states[:, step])
               if lid in scn.map.lanes]
        rec.lights(t, [p for p, _ in lit], [s for _, s in lit])


def record_log(rec: McapRecorder, sim_log: SimulationLog, plans: Iterable[PlanRecord] = (),
               series: Iterable[SeriesRecord] = ()) -> None:
    """A closed-loop run in time order: the map at the first time stamp, then every step of the log
    (:func:`record_step`; one ``/ego/pose`` per step), the ``plans`` and the ``series`` messages
    interleaved at their times (a plan or series message at the same time as a step comes after it).

    For ``run_scenario``'s result: ``plans=[(k * DT, p.poses, p.candidates) for k, p in
    enumerate(result.plans)]`` (plan k was made from step k)."""
    events: list[tuple[float, int, int, Callable[[], None]]] = []
    for k in range(sim_log.num_steps):
        events.append((float(sim_log.timestamps[k]), 0, len(events), partial(record_step, rec, sim_log, k)))
    for t, xy, cands in plans:
        events.append((float(t), 1, len(events), partial(rec.plan, float(t), xy, cands)))
    for t, topic, values in series:
        events.append((float(t), 2, len(events), partial(rec.series, float(t), topic, values)))
    record_map(rec, sim_log, float(sim_log.timestamps[0]) if sim_log.num_steps else 0.0)
    for *_, write in sorted(events, key=lambda e: e[:3]):
        write()
