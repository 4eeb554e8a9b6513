"""Messages: ROS 2 names and CDR layout, lossless round trips, validation and admission."""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np
import pytest
import shapely

from diffplan.deploy import messages as m
from diffplan.deploy.config import DeployConfig, Limits, ScenarioRef
from diffplan.errors import DataError
from diffplan.planning.interface import PlannerInitialization, Trajectory
from diffplan.scenario.datatypes import LaneMap, LightState
from diffplan.sim.datatypes import VehicleParameters
from diffplan.sim.simulator import SimConfig, SimWorld, history_input
from tests.deploy.conftest import free_road

LIMITS = Limits()
TOPIC = "rt/test/topic"


def wire(msg: Any) -> Any:
    """Through CDR bytes and back, as a reader receives it."""
    return type(msg).deserialize(msg.serialize())


def planner_input() -> Any:
    world = SimWorld(free_road(), SimConfig(mode="reactive"))
    s0 = world.initial_state()
    return history_input(world, [s0], [world.observe(s0)])


def meta(seq: int = 1, session: int = 7, stamp_ns: int | None = None) -> m.MsgMeta:
    return m.MsgMeta(1_700_000_000_123_456_789 if stamp_ns is None else stamp_ns, session, seq)


def test_ros2_type_names_topics_and_header_layout() -> None:
    assert m.Header.__idl_typename__ == "std_msgs::msg::dds_::Header_"
    assert m.Time.__idl_typename__ == "builtin_interfaces::msg::dds_::Time_"
    assert m.EgoStateMsg.__idl_typename__ == "diffplan_msgs::msg::dds_::EgoState_"
    cfg = DeployConfig()
    assert cfg.topic("ego_state") == "rt/diffplan/world/ego_state"
    assert cfg.topic("trajectory") == "rt/diffplan/planner/trajectory"
    assert cfg.topic("semantic_feature") == "rt/diffplan/llm/semantic_feature"
    assert replace(cfg, namespace="car1").topic("route") == "rt/car1/diffplan/world/route"
    # XCDR1 little endian (encapsulation 0x0001) as rmw_cyclonedds writes std_msgs/Header:
    # int32 sec, uint32 nanosec, then the string as uint32 length (with the NUL) + bytes + NUL
    expected = b"\x00\x01\x00\x00" + b"\x01\x00\x00\x00" + b"\x02\x00\x00\x00" + b"\x04\x00\x00\x00map\x00"
    assert m.Header(m.Time(1, 2), "map").serialize() == expected


def test_every_message_carries_version_sequence_and_stamp() -> None:
    header, info = m.envelope(meta(seq=42, session=9, stamp_ns=3_000_000_007))
    assert (header.stamp.sec, header.stamp.nanosec, header.frame_id) == (3, 7, "map")
    assert (info.schema_version, info.session, info.seq) == (m.SCHEMA_VERSION, 9, 42)
    for cls in (m.EgoStateMsg, m.ObjectsMsg, m.TrafficLightsMsg, m.RouteMsg, m.TrajectoryMsg, m.PlannerStatusMsg,
                m.SemanticFeatureMsg, m.PlannerInitMsg, m.PlannerStepMsg, m.PlannerControlMsg, m.PlannerReplyMsg):
        names = list(cls.__dataclass_fields__)
        assert names[:2] == ["header", "info"], cls


def test_world_state_round_trips_without_loss() -> None:
    inp = planner_input()
    ego = m.decode_ego_state(wire(m.encode_ego_state(meta(), 3, "road", 0, 0.0, inp.ego_history)), TOPIC, LIMITS)
    assert (ego.episode, ego.scenario_id, ego.iteration, ego.meta) == (3, "road", 0, meta())
    for f in ("x", "y", "heading", "vx", "vy", "ax", "ay", "yaw_rate", "steering_angle"):
        assert np.array_equal(getattr(ego.ego, f), getattr(inp.ego_history, f)), f
    obj = m.decode_objects(wire(m.encode_objects(meta(), 3, "road", 0, inp.agents)), TOPIC, LIMITS)
    assert list(obj.agents.ids) == list(inp.agents.ids)
    for f in ("types", "x", "y", "heading", "vx", "vy", "length", "width", "valid"):
        assert np.array_equal(getattr(obj.agents, f), getattr(inp.agents, f)), f
    lights = {"L0_1": LightState.RED, "L1_1": LightState.GREEN}
    got = m.decode_traffic_lights(wire(m.encode_traffic_lights(meta(), 0, "road", 5, lights)), TOPIC, LIMITS)
    assert got.lights == lights and list(got.lights) == list(lights)


def test_route_trajectory_and_feature_round_trip() -> None:
    ref = ScenarioRef("road", ("/data/a", "/data/b"), "sumo")
    veh = VehicleParameters()
    r = m.decode_route(wire(m.encode_route(meta(), 2, m.RouteStatus.RUNNING, ref, ("L0_0", "L0_1"),
                                           np.array([1.5, -2.0, 0.25]), veh)), TOPIC, LIMITS)
    assert (r.ref, r.route, r.vehicle, r.status) == (ref, ("L0_0", "L0_1"), veh, m.RouteStatus.RUNNING)
    assert np.array_equal(r.goal, [1.5, -2.0, 0.25])
    poses = np.cumsum(np.full((80, 3), 0.1), axis=0)
    traj = Trajectory(poses=poses, speeds=np.linspace(10, 2, 80), start_pose=np.array([0.1, -0.2, 1 / 3]))
    t = m.decode_trajectory(wire(m.encode_trajectory(meta(), 2, "road", 17, 0.0123, "idm", traj)), TOPIC, LIMITS)
    assert (t.input_iteration, t.compute_s, t.planner) == (17, 0.0123, "idm")
    assert np.array_equal(t.trajectory.poses, poses) and t.trajectory.speeds is not None
    assert np.array_equal(t.trajectory.speeds, traj.speeds)
    assert t.trajectory.start_pose is not None and np.array_equal(t.trajectory.start_pose, [0.1, -0.2, 1 / 3])
    none = m.decode_trajectory(wire(m.encode_trajectory(meta(), 2, "road", 17, 0.0, "x", Trajectory(poses))),
                               TOPIC, LIMITS)
    assert none.trajectory.speeds is None and none.trajectory.start_pose is None
    vec = np.linspace(-1, 1, m.FEATURE_DIM).astype(np.float32)
    f = m.decode_semantic_feature(wire(m.encode_semantic_feature(meta(), 2, "road", 30, vec, 0.7, 3)), TOPIC, LIMITS)
    assert np.array_equal(f.feature, vec) and f.reuse_frames == 3 and f.iteration == 30
    with pytest.raises(ValueError, match="128"):
        m.encode_semantic_feature(meta(), 0, "road", 0, np.zeros(64), 0.0, 3)


def test_map_travels_exactly_for_the_remote_planner() -> None:
    base = free_road().map
    lanes = dict(base.lanes)
    lanes["L0_0"] = replace(lanes["L0_0"], speed_limit=float("nan"), is_intersection=True)
    hole = shapely.Polygon([(0, 0), (50, 0), (50, 20), (0, 20)], [[(10, 5), (20, 5), (20, 10), (10, 10)]])
    lane_map = LaneMap(lanes=lanes, crosswalks=(np.array([[1.0, 1.0], [2.0, 1.0], [2.0, 3.0]]),),
                       drivable_areas=(hole,))
    init = PlannerInitialization("road", lane_map, ("L0_0", "L0_1"), np.array([100.0, 0.0, 0.0]), VehicleParameters())
    got = m.decode_init(wire(m.encode_init(meta(), "client", 5, init)), TOPIC, LIMITS).init
    assert list(got.map.lanes) == list(lane_map.lanes)
    for lid, lane in lane_map.lanes.items():
        g = got.map.lanes[lid]
        for f in ("centerline", "left_boundary", "right_boundary"):
            assert np.array_equal(getattr(g, f), getattr(lane, f))
        assert (g.successors, g.left_neighbors, g.kind, g.is_intersection) == (
            lane.successors, lane.left_neighbors, lane.kind, lane.is_intersection)
        assert g.speed_limit == lane.speed_limit or (np.isnan(g.speed_limit) and np.isnan(lane.speed_limit))
    assert got.map.drivable_areas[0].equals_exact(hole, 0.0)
    assert len(got.map.drivable_areas[0].interiors) == 1
    assert np.array_equal(got.map.crosswalks[0], lane_map.crosswalks[0])
    assert got.map.drivable_area.equals(lane_map.drivable_area)


def rejected(fn: Any, *args: Any) -> m.MessageRejected:
    with pytest.raises(m.MessageRejected) as info:
        fn(*args)
    assert isinstance(info.value, DataError) and info.value.path == TOPIC
    return info.value


def test_bad_messages_are_rejected_naming_topic_field_and_value() -> None:
    inp = planner_input()
    good = m.encode_ego_state(meta(), 0, "road", 0, 0.0, inp.ego_history)
    bad_version = replace(good, info=replace(good.info, schema_version=2))
    e = rejected(m.decode_ego_state, bad_version, TOPIC, LIMITS)
    assert e.category == m.Reason.VERSION and e.field == "info.schema_version" and e.value == 2
    nan_x = replace(good, ego=replace(good.ego, x=[float("nan"), *good.ego.x[1:]]))
    e = rejected(m.decode_ego_state, nan_x, TOPIC, LIMITS)
    assert (e.category, e.field) == (m.Reason.INVALID, "ego.x")
    short = replace(good, ego=replace(good.ego, y=list(good.ego.y[:-1])))
    assert rejected(m.decode_ego_state, short, TOPIC, LIMITS).field == "ego.y"
    assert rejected(m.decode_ego_state, replace(good, iteration=-1), TOPIC, LIMITS).field == "iteration"
    assert rejected(m.decode_ego_state, replace(good, header=replace(good.header, frame_id="base_link")), TOPIC,
                    LIMITS).field == "header.frame_id"
    objs = m.encode_objects(meta(), 0, "road", 0, inp.agents)
    small = replace(LIMITS, max_agents=0)
    e = rejected(m.decode_objects, objs, TOPIC, small)
    assert (e.category, e.field, e.value) == (m.Reason.OVERSIZED, "agents.ids", 1)
    assert "rt/test/topic: agents.ids=1:" in str(e)
    bad_type = replace(objs, agents=replace(objs.agents, types=[9]))
    assert rejected(m.decode_objects, bad_type, TOPIC, LIMITS).category == m.Reason.INVALID
    lights = m.encode_traffic_lights(meta(), 0, "road", 0, {"L0_1": LightState.RED})
    assert rejected(m.decode_traffic_lights, replace(lights, lights=replace(lights.lights, states=[7])), TOPIC,
                    LIMITS).field == "lights.states"


def test_bad_trajectories_routes_maps_and_features_are_rejected() -> None:
    traj = m.encode_trajectory(meta(), 0, "road", 3, 0.01, "idm", Trajectory(np.zeros((80, 3))))
    few = replace(traj, poses=replace(traj.poses, x=[0.0] * 9, y=[0.0] * 9, heading=[0.0] * 9))
    assert "at least 10" in rejected(m.decode_trajectory, few, TOPIC, LIMITS).reason
    assert rejected(m.decode_trajectory, replace(traj, poses=replace(traj.poses, dt=0.05)), TOPIC,
                    LIMITS).field == "poses.dt"
    inf = replace(traj, poses=replace(traj.poses, heading=[float("inf")] * 80))
    assert rejected(m.decode_trajectory, inf, TOPIC, LIMITS).field == "poses.heading"
    big = replace(LIMITS, max_trajectory_poses=50)
    assert rejected(m.decode_trajectory, traj, TOPIC, big).category == m.Reason.OVERSIZED
    route = m.encode_route(meta(), 0, m.RouteStatus.RUNNING, ScenarioRef("road", ("/d",)), ("L0_0",),
                           np.zeros(3), VehicleParameters())
    assert rejected(m.decode_route, replace(route, status=9), TOPIC, LIMITS).field == "status"
    bad_vehicle = replace(route, vehicle=replace(route.vehicle, wheelbase=-1.0))
    assert rejected(m.decode_route, bad_vehicle, TOPIC, LIMITS).field == "vehicle.wheelbase"
    lane = free_road().map.lanes["L0_3"]
    dangling = LaneMap(lanes={"L0_3": replace(lane, successors=("nowhere",))})
    init = m.encode_init(meta(), "c", 1, PlannerInitialization("road", dangling, (), np.zeros(3), VehicleParameters()))
    assert "unknown lane 'nowhere'" in rejected(m.decode_init, init, TOPIC, LIMITS).reason
    feat = m.encode_semantic_feature(meta(), 0, "road", 0, np.zeros(m.FEATURE_DIM), 0.5, 9)
    nan = replace(feat, feature=[float("nan")] * m.FEATURE_DIM)
    assert rejected(m.decode_semantic_feature, nan, TOPIC, LIMITS).field == "feature"


def test_admission_drops_duplicates_out_of_order_and_late_messages() -> None:
    now = 10**18
    adm = m.Admission(TOPIC, max_age_s=1.0)
    adm.admit(meta(seq=1, stamp_ns=now), now)
    adm.admit(meta(seq=3, stamp_ns=now), now)  # seq 2 was dropped on the way: fine
    with pytest.raises(m.MessageRejected) as dup:
        adm.admit(meta(seq=3, stamp_ns=now), now)
    assert dup.value.category == m.Reason.DUPLICATE
    with pytest.raises(m.MessageRejected) as old:
        adm.admit(meta(seq=2, stamp_ns=now), now)
    assert old.value.category == m.Reason.OUT_OF_ORDER
    with pytest.raises(m.MessageRejected) as late:
        adm.admit(meta(seq=4, stamp_ns=now - 1_500_000_000), now)
    assert late.value.category == m.Reason.LATE
    adm.admit(meta(seq=4, stamp_ns=now), now)  # a rejected message does not advance the sequence
    adm.admit(meta(seq=1, session=8, stamp_ns=now), now)  # a restarted writer starts a new session
    with pytest.raises(m.MessageRejected):
        adm.admit(meta(seq=1, session=8, stamp_ns=now), now)


def test_deploy_config_json_round_trip_and_bad_values() -> None:
    cfg = DeployConfig(domain_id=12, namespace="a/b", planner_hz=4.0, limits=Limits(max_agents=9))
    assert DeployConfig.from_json(cfg.to_json()) == cfg
    with pytest.raises(DataError, match="unknown DeployConfig key"):
        DeployConfig.from_json('{"planner_rate": 5}')
    with pytest.raises(DataError, match="namespace"):
        DeployConfig(namespace="bad name")
    with pytest.raises(DataError, match="domain_id"):
        DeployConfig(domain_id=300)
    with pytest.raises(DataError, match="planner_hz"):
        DeployConfig(planner_hz=0.0)
    with pytest.raises(DataError, match=r"planner_warmup.*must be true or false"):
        DeployConfig.from_json('{"planner_warmup": "yes"}')


def test_lane_kind_and_unique_ids_are_checked() -> None:
    lane = free_road().map.lanes["L0_0"]
    init = PlannerInitialization("road", LaneMap(lanes={"L0_0": lane}), (), np.zeros(3), VehicleParameters())
    msg = m.encode_init(meta(), "c", 1, init)
    bad_kind = replace(msg, lane_map=replace(msg.lane_map, lanes=[replace(msg.lane_map.lanes[0], kind=42)]))
    assert rejected(m.decode_init, bad_kind, TOPIC, LIMITS).field == "lane[L0_0].kind"
    twice = replace(msg, lane_map=replace(msg.lane_map, lanes=[msg.lane_map.lanes[0]] * 2))
    assert "not unique" in rejected(m.decode_init, twice, TOPIC, LIMITS).reason
