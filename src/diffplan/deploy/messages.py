"""The messages the deployment nodes exchange, and their conversion to and from our dataclasses.

Types are Cyclone DDS ``IdlStruct`` classes named and laid out as ROS 2's rmw_cyclonedds expects
(``<package>::msg::dds_::<Name>_``, @final XCDR1 structs, ``float64[]`` as ``sequence<double>``):
``std_msgs::msg::dds_::Header_`` with ``builtin_interfaces::msg::dds_::Time_``, and our own
``diffplan_msgs`` types. A ROS 2 node can talk to them with a ``diffplan_msgs`` package that
declares the same fields. Every message carries ``header.stamp`` (wall-clock time, ns since the
Unix epoch) and a :class:`StreamInfo` (schema version, the writer's random session id, a sequence
number that starts at 1 in each session).

Decoding validates: schema version, array sizes against :class:`Limits` (oversized messages are
rejected before they are turned into arrays), consistent lengths, finite values, known enum codes.
A bad message raises :class:`MessageRejected` (a DataError naming the topic, field and value);
:class:`Admission` then drops duplicates, out-of-order and late messages by session, sequence
number and stamp.
"""


import enum
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, NoReturn

import numpy as np
import shapely
from cyclonedds.idl import IdlStruct
from cyclonedds.idl.types import array, float32, float64, int8, int32, sequence, uint8, uint16, uint32, uint64
from numpy.typing import NDArray

from diffplan.deploy.config import Limits, ScenarioRef
from diffplan.errors import DataError
from diffplan.planning.interface import MIN_TRAJECTORY_STEPS, PlannerInitialization, PlannerInput, Trajectory
from diffplan.scenario.datatypes import (
    DT,
    AgentTracks,
    DataValidationError,
    Lane,
    LaneKind,
    LaneMap,
    LightState,
)
from diffplan.sim.datatypes import EgoStates, VehicleParameters

SCHEMA_VERSION = 1
FRAME_ID = "map"  #: the scenario's world frame
FEATURE_DIM = 128  #: D_p of the semantic feature (SPEC §5)

# mypy sees IDL sequences and arrays as the Python sequences they hold (cyclonedds' own mypy plugin
# would do the same, but the project's mypy configuration does not load it)
if TYPE_CHECKING:
    F64s = Sequence[float]
    Strs = Sequence[str]
    I8s = Sequence[int]
    Bools = Sequence[bool]
    Vec3 = Sequence[float]
    Feature = Sequence[float]
else:
    F64s = sequence[float64]
    Strs = sequence[str]
    I8s = sequence[int8]
    Bools = sequence[bool]
    Vec3 = array[float64, 3]
    Feature = array[float32, 128]

# ---------------------------------------------------------------------------------------- IDL types


@dataclass
class Time(IdlStruct, typename="builtin_interfaces::msg::dds_::Time_"):
    sec: int32
    nanosec: uint32


@dataclass
class Header(IdlStruct, typename="std_msgs::msg::dds_::Header_"):
    stamp: Time
    frame_id: str


@dataclass
class StreamInfo(IdlStruct, typename="diffplan_msgs::msg::dds_::StreamInfo_"):
    schema_version: uint16
    session: uint32
    seq: uint64


@dataclass
class EgoHistoryMsg(IdlStruct, typename="diffplan_msgs::msg::dds_::EgoHistory_"):
    """H rear-axle states, oldest first (the fields of EgoStates)."""

    x: F64s
    y: F64s
    heading: F64s
    vx: F64s
    vy: F64s
    ax: F64s
    ay: F64s
    yaw_rate: F64s
    steering_angle: F64s


@dataclass
class AgentsMsg(IdlStruct, typename="diffplan_msgs::msg::dds_::Agents_"):
    """N tracks over ``num_steps`` steps; per-step fields flattened row-major (N * num_steps)."""

    num_steps: uint32
    ids: Strs
    types: I8s
    x: F64s
    y: F64s
    heading: F64s
    vx: F64s
    vy: F64s
    length: F64s
    width: F64s
    valid: Bools


@dataclass
class LightsMsg(IdlStruct, typename="diffplan_msgs::msg::dds_::LightStates_"):
    lane_ids: Strs
    states: I8s


@dataclass
class VehicleMsg(IdlStruct, typename="diffplan_msgs::msg::dds_::Vehicle_"):
    width: float64
    front_length: float64
    rear_length: float64
    wheelbase: float64
    max_steering_angle: float64


@dataclass
class PosesMsg(IdlStruct, typename="diffplan_msgs::msg::dds_::Poses_"):
    """K rear-axle poses at t = dt ... K dt after the input's time; ``speeds`` empty or K long;
    ``start_pose`` empty or the plan's x, y, heading at t = 0 (``Trajectory.start_pose``)."""

    dt: float64
    x: F64s
    y: F64s
    heading: F64s
    speeds: F64s
    start_pose: F64s


@dataclass
class EgoStateMsg(IdlStruct, typename="diffplan_msgs::msg::dds_::EgoState_"):
    """The world's ego history buffer at ``iteration`` of scenario ``episode``."""

    header: Header
    info: StreamInfo
    episode: uint32
    scenario_id: str
    iteration: int32
    sim_time: float64
    ego: EgoHistoryMsg


@dataclass
class ObjectsMsg(IdlStruct, typename="diffplan_msgs::msg::dds_::TrackedObjects_"):
    header: Header
    info: StreamInfo
    episode: uint32
    scenario_id: str
    iteration: int32
    agents: AgentsMsg


@dataclass
class TrafficLightsMsg(IdlStruct, typename="diffplan_msgs::msg::dds_::TrafficLights_"):
    header: Header
    info: StreamInfo
    episode: uint32
    scenario_id: str
    iteration: int32
    lights: LightsMsg


@dataclass
class RouteMsg(IdlStruct, typename="diffplan_msgs::msg::dds_::Route_"):
    """The current scenario: route, goal, vehicle and the map reference (data paths + format +
    scenario id) from which every node loads the map itself."""

    header: Header
    info: StreamInfo
    episode: uint32
    status: uint8
    scenario_id: str
    data_paths: Strs
    data_format: str
    route: Strs
    goal: Vec3
    vehicle: VehicleMsg


@dataclass
class TrajectoryMsg(IdlStruct, typename="diffplan_msgs::msg::dds_::Trajectory_"):
    """A plan; ``header.stamp`` is the stamp of the ego state it was planned from."""

    header: Header
    info: StreamInfo
    episode: uint32
    scenario_id: str
    input_iteration: int32
    compute_time: float64
    planner: str
    poses: PosesMsg


@dataclass
class PlannerStatusMsg(IdlStruct, typename="diffplan_msgs::msg::dds_::PlannerStatus_"):
    header: Header
    info: StreamInfo
    episode: uint32
    scenario_id: str
    state: uint8
    detail: str


@dataclass
class SemanticFeatureMsg(IdlStruct, typename="diffplan_msgs::msg::dds_::SemanticFeature_"):
    """F_sem of one LLM update; ``reuse_frames`` is the scheduler's reuse length K."""

    header: Header
    info: StreamInfo
    episode: uint32
    scenario_id: str
    iteration: int32
    complexity: float32
    reuse_frames: uint16
    feature: Feature


@dataclass
class LaneMsg(IdlStruct, typename="diffplan_msgs::msg::dds_::Lane_"):
    """Polylines flattened (x0, y0, x1, y1, ...)."""

    id: str
    centerline: F64s
    left_boundary: F64s
    right_boundary: F64s
    successors: Strs
    predecessors: Strs
    left_neighbors: Strs
    right_neighbors: Strs
    speed_limit: float64
    kind: uint8
    is_intersection: bool


@dataclass
class RingMsg(IdlStruct, typename="diffplan_msgs::msg::dds_::Ring_"):
    points: F64s


if TYPE_CHECKING:
    Rings = Sequence[RingMsg]
else:
    Rings = sequence[RingMsg]


@dataclass
class PolygonMsg(IdlStruct, typename="diffplan_msgs::msg::dds_::Polygon_"):
    exterior: RingMsg
    holes: Rings


if TYPE_CHECKING:
    Lanes = Sequence[LaneMsg]
    Polygons = Sequence[PolygonMsg]
else:
    Lanes = sequence[LaneMsg]
    Polygons = sequence[PolygonMsg]


@dataclass
class LaneMapMsg(IdlStruct, typename="diffplan_msgs::msg::dds_::LaneMap_"):
    lanes: Lanes
    crosswalks: Rings
    drivable_areas: Polygons


@dataclass
class PlannerInitMsg(IdlStruct, typename="diffplan_msgs::msg::dds_::PlannerInit_"):
    """Remote planner: initialise ``client``'s planner (the map travels inline, once)."""

    header: Header
    info: StreamInfo
    client: str
    request_id: uint64
    scenario_id: str
    lane_map: LaneMapMsg
    route: Strs
    goal: Vec3
    vehicle: VehicleMsg


@dataclass
class PlannerStepMsg(IdlStruct, typename="diffplan_msgs::msg::dds_::PlannerStep_"):
    header: Header
    info: StreamInfo
    client: str
    request_id: uint64
    iteration: int32
    time_s: float64
    ego: EgoHistoryMsg
    agents: AgentsMsg
    lights: LightsMsg


@dataclass
class PlannerControlMsg(IdlStruct, typename="diffplan_msgs::msg::dds_::PlannerControl_"):
    header: Header
    info: StreamInfo
    client: str
    request_id: uint64
    command: uint8


@dataclass
class PlannerReplyMsg(IdlStruct, typename="diffplan_msgs::msg::dds_::PlannerReply_"):
    header: Header
    info: StreamInfo
    client: str
    request_id: uint64
    status: uint8
    detail: str
    poses: PosesMsg


class RouteStatus(enum.IntEnum):
    RUNNING = 0
    SHUTDOWN = 1  #: the world has finished every scenario; other nodes exit


class PlannerState(enum.IntEnum):
    INITIALIZING = 0
    READY = 1
    FAILED = 2  #: initialisation or planning raised; ``detail`` says why


class Command(enum.IntEnum):
    CLOSE = 1  #: drop this client's planner
    SHUTDOWN = 2  #: stop the server


class ReplyStatus(enum.IntEnum):
    OK = 0
    UNUSABLE = 1  #: the planner returned an unusable trajectory (PlannerError)
    ERROR = 2  #: the planner raised


# ---------------------------------------------------------------------------------------- decoded


@dataclass(frozen=True)
class MsgMeta:
    """Header and StreamInfo of one message."""

    stamp_ns: int
    session: int
    seq: int

    def age_s(self, now_ns: int | None = None) -> float:
        return ((time.time_ns() if now_ns is None else now_ns) - self.stamp_ns) / 1e9


@dataclass(frozen=True, eq=False)
class EgoFrame:
    meta: MsgMeta
    episode: int
    scenario_id: str
    iteration: int
    time_s: float
    ego: EgoStates


@dataclass(frozen=True, eq=False)
class ObjectsFrame:
    meta: MsgMeta
    episode: int
    scenario_id: str
    iteration: int
    agents: AgentTracks


@dataclass(frozen=True, eq=False)
class LightsFrame:
    meta: MsgMeta
    episode: int
    scenario_id: str
    iteration: int
    lights: dict[str, LightState]


@dataclass(frozen=True, eq=False)
class RouteInfo:
    meta: MsgMeta
    episode: int
    status: RouteStatus
    ref: ScenarioRef
    route: tuple[str, ...]
    goal: NDArray[np.float64]
    vehicle: VehicleParameters


@dataclass(frozen=True, eq=False)
class PlannedTrajectory:
    meta: MsgMeta
    episode: int
    scenario_id: str
    input_iteration: int
    compute_s: float
    planner: str
    trajectory: Trajectory


@dataclass(frozen=True)
class PlannerStatus:
    meta: MsgMeta
    episode: int
    scenario_id: str
    state: PlannerState
    detail: str


@dataclass(frozen=True, eq=False)
class SemanticFeature:
    meta: MsgMeta
    episode: int
    scenario_id: str
    iteration: int
    complexity: float
    reuse_frames: int
    feature: NDArray[np.float32]  # (FEATURE_DIM,)


@dataclass(frozen=True, eq=False)
class InitRequest:
    meta: MsgMeta
    client: str
    request_id: int
    init: PlannerInitialization


@dataclass(frozen=True, eq=False)
class StepRequest:
    meta: MsgMeta
    client: str
    request_id: int
    inp: PlannerInput


@dataclass(frozen=True)
class ControlRequest:
    meta: MsgMeta
    client: str
    request_id: int
    command: Command


@dataclass(frozen=True, eq=False)
class Reply:
    meta: MsgMeta
    client: str
    request_id: int
    status: ReplyStatus
    detail: str
    trajectory: Trajectory | None


# ---------------------------------------------------------------------------------------- rejection


class Reason(enum.StrEnum):
    UNDECODABLE = "undecodable"
    VERSION = "version"
    OVERSIZED = "oversized"
    INVALID = "invalid"
    DUPLICATE = "duplicate"
    OUT_OF_ORDER = "out_of_order"
    LATE = "late"
    OTHER_EPISODE = "other_episode"


class MessageRejected(DataError):
    """A received message that is dropped: ``topic: field=value: reason`` plus a ``category``."""

    def __init__(self, topic: str, field: str, value: object, reason: str, category: Reason) -> None:
        super().__init__(topic, field, value, reason)
        self.category = category


class _Check:
    """Validation helpers that name the topic in every rejection."""

    def __init__(self, topic: str, limits: Limits) -> None:
        self.topic = topic
        self.limits = limits

    def fail(self, field: str, value: object, reason: str, category: Reason = Reason.INVALID) -> NoReturn:
        raise MessageRejected(self.topic, field, value, reason, category)

    def size(self, field: str, n: int, limit: int) -> int:
        if n > limit:
            self.fail(field, n, f"{n} elements exceed the limit of {limit}", Reason.OVERSIZED)
        return n

    def floats(self, field: str, values: Sequence[float], n: int | None = None, finite: bool = True,
               limit: int | None = None) -> NDArray[np.float64]:
        if limit is not None:
            self.size(field, len(values), limit)
        if n is not None and len(values) != n:
            self.fail(field, len(values), f"expected {n} values")
        arr = np.asarray(values, dtype=np.float64)
        if finite and not np.isfinite(arr).all():
            self.fail(field, float(arr[~np.isfinite(arr)][0]), "non-finite value")
        return arr

    def text(self, field: str, value: str) -> str:
        self.size(field, len(value), self.limits.max_string_chars)
        return value

    def texts(self, field: str, values: Sequence[str], limit: int) -> tuple[str, ...]:
        self.size(field, len(values), limit)
        return tuple(self.text(field, v) for v in values)

    def number(self, field: str, value: float, positive: bool = False) -> float:
        v = float(value)
        if not math.isfinite(v) or (positive and v <= 0) or v < 0:
            self.fail(field, v, "must be finite and " + ("positive" if positive else "non-negative"))
        return v

    def meta(self, header: Header, info: StreamInfo) -> MsgMeta:
        if info.schema_version != SCHEMA_VERSION:
            self.fail("info.schema_version", info.schema_version, f"this node speaks version {SCHEMA_VERSION}",
                      Reason.VERSION)
        if header.stamp.nanosec >= 10**9 or header.stamp.sec < 0:
            self.fail("header.stamp", (header.stamp.sec, header.stamp.nanosec), "not a valid time")
        return MsgMeta(header.stamp.sec * 10**9 + header.stamp.nanosec, int(info.session), int(info.seq))

    def world_frame(self, header: Header) -> None:
        if header.frame_id != FRAME_ID:
            self.fail("header.frame_id", header.frame_id, f"expected {FRAME_ID!r}")


def envelope(meta: MsgMeta, frame_id: str = FRAME_ID) -> tuple[Header, StreamInfo]:
    return (Header(Time(meta.stamp_ns // 10**9, meta.stamp_ns % 10**9), frame_id),
            StreamInfo(SCHEMA_VERSION, meta.session, meta.seq))


# ---------------------------------------------------------------------------------------- parts


def _flat(a: NDArray[Any]) -> list[float]:
    out: list[float] = np.asarray(a, dtype=np.float64).ravel().tolist()
    return out


def encode_ego(ego: EgoStates) -> EgoHistoryMsg:
    return EgoHistoryMsg(*(_flat(getattr(ego, f)) for f in _EGO_FIELDS))


_EGO_FIELDS = ("x", "y", "heading", "vx", "vy", "ax", "ay", "yaw_rate", "steering_angle")
_AGENT_FLOATS = ("x", "y", "heading", "vx", "vy", "length", "width")


def decode_ego(m: EgoHistoryMsg, c: _Check) -> EgoStates:
    h = len(m.x)
    if h < 1:
        c.fail("ego.x", h, "empty history")
    c.size("ego.x", h, c.limits.max_history_steps)
    return EgoStates(**{f: c.floats(f"ego.{f}", getattr(m, f), n=h) for f in _EGO_FIELDS})


def encode_agents(a: AgentTracks) -> AgentsMsg:
    return AgentsMsg(num_steps=a.num_steps, ids=[str(i) for i in a.ids], types=[int(t) for t in a.types],
                     **{f: _flat(getattr(a, f)) for f in _AGENT_FLOATS}, valid=np.asarray(a.valid).ravel().tolist())


def decode_agents(m: AgentsMsg, c: _Check) -> AgentTracks:
    n = c.size("agents.ids", len(m.ids), c.limits.max_agents)
    h = c.size("agents.num_steps", int(m.num_steps), c.limits.max_history_steps)
    if len(m.types) != n:
        c.fail("agents.types", len(m.types), f"expected {n} values")
    cols = {f: c.floats(f"agents.{f}", getattr(m, f), n=n * h, finite=False).reshape(n, h) for f in _AGENT_FLOATS}
    if len(m.valid) != n * h:
        c.fail("agents.valid", len(m.valid), f"expected {n * h} values")
    tracks = AgentTracks(ids=np.array(c.texts("agents.ids", m.ids, n), dtype=str),
                         types=np.asarray(m.types, dtype=np.int8), valid=np.asarray(m.valid, dtype=bool).reshape(n, h),
                         **cols)
    try:
        tracks.validate()  # finite at valid steps, positive sizes, known types, unique ids
    except DataValidationError as exc:
        c.fail("agents", n, str(exc))
    return tracks


def encode_lights(lights: dict[str, LightState]) -> LightsMsg:
    return LightsMsg(lane_ids=list(lights), states=[int(s) for s in lights.values()])


def decode_lights(m: LightsMsg, c: _Check) -> dict[str, LightState]:
    ids = c.texts("lights.lane_ids", m.lane_ids, c.limits.max_light_lanes)
    if len(m.states) != len(ids):
        c.fail("lights.states", len(m.states), f"expected {len(ids)} values")
    codes = {int(s) for s in LightState}
    bad = [s for s in m.states if s not in codes]
    if bad:
        c.fail("lights.states", bad[0], "unknown light state code")
    return {lid: LightState(s) for lid, s in zip(ids, m.states)}


def encode_vehicle(v: VehicleParameters) -> VehicleMsg:
    return VehicleMsg(v.width, v.front_length, v.rear_length, v.wheelbase, v.max_steering_angle)


def decode_vehicle(m: VehicleMsg, c: _Check) -> VehicleParameters:
    return VehicleParameters(**{f: c.number(f"vehicle.{f}", getattr(m, f), positive=True)
                                for f in ("width", "front_length", "rear_length", "wheelbase",
                                          "max_steering_angle")})


def encode_poses(t: Trajectory) -> PosesMsg:
    p = np.asarray(t.poses, dtype=np.float64)
    speeds = [] if t.speeds is None else _flat(t.speeds)
    start = [] if t.start_pose is None else _flat(t.start_pose)
    return PosesMsg(float(t.dt), _flat(p[:, 0]), _flat(p[:, 1]), _flat(p[:, 2]), speeds, start)


def decode_poses(m: PosesMsg, c: _Check) -> Trajectory:
    k = c.size("poses.x", len(m.x), c.limits.max_trajectory_poses)
    if k < MIN_TRAJECTORY_STEPS:
        c.fail("poses.x", k, f"a trajectory needs at least {MIN_TRAJECTORY_STEPS} poses")
    if not math.isclose(m.dt, DT, abs_tol=1e-9):
        c.fail("poses.dt", m.dt, f"the simulator steps trajectories at {DT} s")
    poses = np.stack([c.floats(f"poses.{f}", getattr(m, f), n=k) for f in ("x", "y", "heading")], axis=-1)
    speeds = c.floats("poses.speeds", m.speeds, n=k) if len(m.speeds) else None
    start = c.floats("poses.start_pose", m.start_pose, n=3) if len(m.start_pose) else None
    return Trajectory(poses=poses, speeds=speeds, dt=float(m.dt), start_pose=start)


def _points(field: str, values: Sequence[float], c: _Check, min_points: int) -> NDArray[np.float64]:
    c.size(field, len(values) // 2, c.limits.max_polyline_points)
    if len(values) % 2 or len(values) < 2 * min_points:
        c.fail(field, len(values), f"expected pairs of coordinates, at least {min_points} points")
    return c.floats(field, values).reshape(-1, 2)


def encode_map(lane_map: LaneMap) -> LaneMapMsg:
    def ring(points: Any) -> RingMsg:
        return RingMsg(_flat(np.asarray(points)))

    lanes = [LaneMsg(ln.id, _flat(ln.centerline), _flat(ln.left_boundary), _flat(ln.right_boundary),
                     list(ln.successors), list(ln.predecessors), list(ln.left_neighbors), list(ln.right_neighbors),
                     float(ln.speed_limit), int(ln.kind), bool(ln.is_intersection))
             for ln in lane_map.lanes.values()]
    areas = [PolygonMsg(ring(p.exterior.coords), [ring(h.coords) for h in p.interiors])
             for p in lane_map.drivable_areas]
    return LaneMapMsg(lanes, [ring(cw) for cw in lane_map.crosswalks], areas)


def decode_map(m: LaneMapMsg, c: _Check) -> LaneMap:
    lim = c.limits
    c.size("lane_map.lanes", len(m.lanes), lim.max_lanes)
    c.size("lane_map.drivable_areas", len(m.drivable_areas) + len(m.crosswalks), lim.max_polygons)
    kinds = {int(k) for k in LaneKind}
    lanes = {}
    for ln in m.lanes:
        f = f"lane[{ln.id[:40]}]"
        if ln.kind not in kinds:
            c.fail(f"{f}.kind", ln.kind, "unknown lane kind")
        if math.isinf(ln.speed_limit) or ln.speed_limit < 0:  # NaN means unknown
            c.fail(f"{f}.speed_limit", ln.speed_limit, "must be non-negative, or NaN when unknown")
        lanes[c.text(f"{f}.id", ln.id)] = Lane(
            id=ln.id, centerline=_points(f"{f}.centerline", ln.centerline, c, 2),
            left_boundary=_points(f"{f}.left_boundary", ln.left_boundary, c, 2),
            right_boundary=_points(f"{f}.right_boundary", ln.right_boundary, c, 2),
            successors=c.texts(f"{f}.successors", ln.successors, lim.max_lanes),
            predecessors=c.texts(f"{f}.predecessors", ln.predecessors, lim.max_lanes),
            left_neighbors=c.texts(f"{f}.left_neighbors", ln.left_neighbors, lim.max_lanes),
            right_neighbors=c.texts(f"{f}.right_neighbors", ln.right_neighbors, lim.max_lanes),
            speed_limit=float(ln.speed_limit), kind=LaneKind(ln.kind), is_intersection=bool(ln.is_intersection))
    if len(lanes) != len(m.lanes):
        c.fail("lane_map.lanes", len(m.lanes), "lane ids are not unique")
    crosswalks = tuple(_points("lane_map.crosswalks", r.points, c, 3) for r in m.crosswalks)
    c.size("lane_map.holes", sum(len(p.holes) for p in m.drivable_areas), lim.max_polygons)
    areas = tuple(shapely.Polygon(_points("lane_map.drivable_areas", p.exterior.points, c, 3),
                                  [_points("lane_map.holes", h.points, c, 3) for h in p.holes])
                  for p in m.drivable_areas)
    out = LaneMap(lanes=lanes, crosswalks=crosswalks, drivable_areas=areas)
    try:
        out.validate()
    except DataValidationError as exc:
        c.fail("lane_map", len(lanes), str(exc))
    return out


# ---------------------------------------------------------------------------------------- messages


def encode_ego_state(meta: MsgMeta, episode: int, scenario_id: str, iteration: int, time_s: float,
                     ego: EgoStates) -> EgoStateMsg:
    return EgoStateMsg(*envelope(meta), episode, scenario_id, iteration, float(time_s), encode_ego(ego))


def decode_ego_state(m: EgoStateMsg, topic: str, limits: Limits) -> EgoFrame:
    c = _Check(topic, limits)
    meta = c.meta(m.header, m.info)
    c.world_frame(m.header)
    _iteration(c, m.iteration)
    return EgoFrame(meta, int(m.episode), c.text("scenario_id", m.scenario_id), int(m.iteration),
                    c.number("sim_time", m.sim_time), decode_ego(m.ego, c))


def _iteration(c: _Check, it: int) -> None:
    if it < 0:
        c.fail("iteration", it, "must be non-negative")


def encode_objects(meta: MsgMeta, episode: int, scenario_id: str, iteration: int, agents: AgentTracks) -> ObjectsMsg:
    return ObjectsMsg(*envelope(meta), episode, scenario_id, iteration, encode_agents(agents))


def decode_objects(m: ObjectsMsg, topic: str, limits: Limits) -> ObjectsFrame:
    c = _Check(topic, limits)
    meta = c.meta(m.header, m.info)
    c.world_frame(m.header)
    _iteration(c, m.iteration)
    return ObjectsFrame(meta, int(m.episode), c.text("scenario_id", m.scenario_id), int(m.iteration),
                        decode_agents(m.agents, c))


def encode_traffic_lights(meta: MsgMeta, episode: int, scenario_id: str, iteration: int,
                          lights: dict[str, LightState]) -> TrafficLightsMsg:
    return TrafficLightsMsg(*envelope(meta), episode, scenario_id, iteration, encode_lights(lights))


def decode_traffic_lights(m: TrafficLightsMsg, topic: str, limits: Limits) -> LightsFrame:
    c = _Check(topic, limits)
    meta = c.meta(m.header, m.info)
    _iteration(c, m.iteration)
    return LightsFrame(meta, int(m.episode), c.text("scenario_id", m.scenario_id), int(m.iteration),
                       decode_lights(m.lights, c))


def encode_route(meta: MsgMeta, episode: int, status: RouteStatus, ref: ScenarioRef, route: Sequence[str],
                 goal: NDArray[np.float64], vehicle: VehicleParameters) -> RouteMsg:
    return RouteMsg(*envelope(meta), episode, int(status), ref.scenario_id, list(ref.data), ref.fmt or "",
                    list(route), _flat(goal), encode_vehicle(vehicle))


def decode_route(m: RouteMsg, topic: str, limits: Limits) -> RouteInfo:
    c = _Check(topic, limits)
    meta = c.meta(m.header, m.info)
    if m.status not in {int(s) for s in RouteStatus}:
        c.fail("status", m.status, "unknown route status")
    ref = ScenarioRef(c.text("scenario_id", m.scenario_id), c.texts("data_paths", m.data_paths,
                                                                      limits.max_data_paths),
                      c.text("data_format", m.data_format) or None)
    return RouteInfo(meta, int(m.episode), RouteStatus(m.status), ref,
                     c.texts("route", m.route, limits.max_route_lanes), c.floats("goal", m.goal, n=3),
                     decode_vehicle(m.vehicle, c))


def encode_trajectory(meta: MsgMeta, episode: int, scenario_id: str, input_iteration: int, compute_s: float,
                      planner: str, trajectory: Trajectory) -> TrajectoryMsg:
    return TrajectoryMsg(*envelope(meta), episode, scenario_id, input_iteration, float(compute_s), planner,
                         encode_poses(trajectory))


def decode_trajectory(m: TrajectoryMsg, topic: str, limits: Limits) -> PlannedTrajectory:
    c = _Check(topic, limits)
    meta = c.meta(m.header, m.info)
    c.world_frame(m.header)
    _iteration(c, m.input_iteration)
    return PlannedTrajectory(meta, int(m.episode), c.text("scenario_id", m.scenario_id), int(m.input_iteration),
                             c.number("compute_time", m.compute_time), c.text("planner", m.planner),
                             decode_poses(m.poses, c))


def encode_planner_status(meta: MsgMeta, episode: int, scenario_id: str, state: PlannerState,
                          detail: str = "") -> PlannerStatusMsg:
    return PlannerStatusMsg(*envelope(meta), episode, scenario_id, int(state), detail[:1000])


def decode_planner_status(m: PlannerStatusMsg, topic: str, limits: Limits) -> PlannerStatus:
    c = _Check(topic, limits)
    meta = c.meta(m.header, m.info)
    if m.state not in {int(s) for s in PlannerState}:
        c.fail("state", m.state, "unknown planner state")
    return PlannerStatus(meta, int(m.episode), c.text("scenario_id", m.scenario_id), PlannerState(m.state),
                         c.text("detail", m.detail))


def encode_semantic_feature(meta: MsgMeta, episode: int, scenario_id: str, iteration: int,
                            feature: NDArray[np.floating], complexity: float, reuse_frames: int) -> SemanticFeatureMsg:
    vec = np.asarray(feature, dtype=np.float32).ravel()
    if vec.shape != (FEATURE_DIM,):
        raise ValueError(f"a semantic feature has {FEATURE_DIM} values, got {vec.shape}")
    return SemanticFeatureMsg(*envelope(meta), episode, scenario_id, iteration, float(complexity), int(reuse_frames),
                              vec.tolist())


def decode_semantic_feature(m: SemanticFeatureMsg, topic: str, limits: Limits) -> SemanticFeature:
    c = _Check(topic, limits)
    meta = c.meta(m.header, m.info)
    _iteration(c, m.iteration)
    feature = c.floats("feature", m.feature, n=FEATURE_DIM).astype(np.float32)
    return SemanticFeature(meta, int(m.episode), c.text("scenario_id", m.scenario_id), int(m.iteration),
                           c.number("complexity", m.complexity), int(m.reuse_frames), feature)


def encode_init(meta: MsgMeta, client: str, request_id: int, init: PlannerInitialization) -> PlannerInitMsg:
    return PlannerInitMsg(*envelope(meta), client, request_id, init.scenario_id, encode_map(init.map),
                          list(init.route), _flat(init.goal), encode_vehicle(init.vehicle))


def decode_init(m: PlannerInitMsg, topic: str, limits: Limits) -> InitRequest:
    c = _Check(topic, limits)
    meta = c.meta(m.header, m.info)
    init = PlannerInitialization(scenario_id=c.text("scenario_id", m.scenario_id), map=decode_map(m.lane_map, c),
                                 route=c.texts("route", m.route, limits.max_route_lanes),
                                 goal=c.floats("goal", m.goal, n=3), vehicle=decode_vehicle(m.vehicle, c))
    return InitRequest(meta, c.text("client", m.client), int(m.request_id), init)


def encode_step(meta: MsgMeta, client: str, request_id: int, inp: PlannerInput) -> PlannerStepMsg:
    return PlannerStepMsg(*envelope(meta), client, request_id, inp.iteration, float(inp.time_s),
                          encode_ego(inp.ego_history), encode_agents(inp.agents), encode_lights(inp.traffic_lights))


def decode_step(m: PlannerStepMsg, topic: str, limits: Limits) -> StepRequest:
    c = _Check(topic, limits)
    meta = c.meta(m.header, m.info)
    _iteration(c, m.iteration)
    inp = PlannerInput(iteration=int(m.iteration), time_s=c.number("time_s", m.time_s),
                       ego_history=decode_ego(m.ego, c), agents=decode_agents(m.agents, c),
                       traffic_lights=decode_lights(m.lights, c))
    return StepRequest(meta, c.text("client", m.client), int(m.request_id), inp)


def encode_control(meta: MsgMeta, client: str, request_id: int, command: Command) -> PlannerControlMsg:
    return PlannerControlMsg(*envelope(meta), client, request_id, int(command))


def decode_control(m: PlannerControlMsg, topic: str, limits: Limits) -> ControlRequest:
    c = _Check(topic, limits)
    meta = c.meta(m.header, m.info)
    if m.command not in {int(k) for k in Command}:
        c.fail("command", m.command, "unknown command")
    return ControlRequest(meta, c.text("client", m.client), int(m.request_id), Command(m.command))


_NO_POSES = PosesMsg(DT, [], [], [], [], [])


def encode_reply(meta: MsgMeta, client: str, request_id: int, status: ReplyStatus, detail: str = "",
                 trajectory: Trajectory | None = None) -> PlannerReplyMsg:
    poses = encode_poses(trajectory) if trajectory is not None else _NO_POSES
    return PlannerReplyMsg(*envelope(meta), client, request_id, int(status), detail[:1000], poses)


def decode_reply(m: PlannerReplyMsg, topic: str, limits: Limits) -> Reply:
    c = _Check(topic, limits)
    meta = c.meta(m.header, m.info)
    if m.status not in {int(s) for s in ReplyStatus}:
        c.fail("status", m.status, "unknown reply status")
    status = ReplyStatus(m.status)
    traj = decode_poses(m.poses, c) if status == ReplyStatus.OK and len(m.poses.x) else None
    return Reply(meta, c.text("client", m.client), int(m.request_id), status, c.text("detail", m.detail), traj)


# ---------------------------------------------------------------------------------------- admission


class Admission:
    """Drops duplicate, out-of-order and late messages of one stream.

    Per writer session, a message is new only if its sequence number is above the last accepted
    one (equal: duplicate; below: out of order). A session not seen before starts afresh (a
    restarted node). With ``max_age_s``, a message stamped longer ago than that is late.
    """

    def __init__(self, topic: str, max_age_s: float | None = None, max_sessions: int = 16) -> None:
        self.topic = topic
        self.max_age_s = max_age_s
        self.max_sessions = max_sessions
        self._last: dict[int, int] = {}

    def admit(self, meta: MsgMeta, now_ns: int | None = None) -> None:
        last = self._last.get(meta.session)
        if last is not None and meta.seq <= last:
            dup = meta.seq == last
            raise MessageRejected(self.topic, "info.seq", meta.seq,
                                  "already received" if dup else f"older than the last accepted {last}",
                                  Reason.DUPLICATE if dup else Reason.OUT_OF_ORDER)
        if self.max_age_s is not None:
            age = meta.age_s(now_ns)
            if age > self.max_age_s:
                raise MessageRejected(self.topic, "header.stamp", f"{age:.2f} s old",
                                      f"older than {self.max_age_s:g} s on arrival", Reason.LATE)
        if last is None and len(self._last) >= self.max_sessions:
            self._last.pop(next(iter(self._last)))  # forget the oldest session
        self._last.pop(meta.session, None)
        self._last[meta.session] = meta.seq
