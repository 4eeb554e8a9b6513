"""The closed-loop simulator: nuPlan's protocol (15 s at 0.1 s, planner every step, 2 s history).

``SimWorld`` holds what does not change during a run (scenario, mode, vehicle, reactive paths);
``SimState`` is everything that does; ``SimWorld.step(state, trajectory)`` is pure and
deterministic: state in, new state out. ``run_scenario`` drives a planner through it and returns
the ``SimulationLog`` every metric reads; ``SimConfig.timing`` (``diffplan.sim.timing``) runs it at a
deployment's replanning rate and plan latency instead of nuPlan's planner-every-step.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from diffplan.planning.interface import Planner, PlannerError, PlannerInitialization, PlannerInput, Trajectory
from diffplan.scenario.datatypes import DT, HISTORY_STEPS, SIM_STEPS, AgentTracks, AgentType, LightState, Scenario
from diffplan.sim.controller import BicycleConfig, BicycleState, LQRConfig, track_step
from diffplan.sim.datatypes import EgoStates, Mode, SimulationLog, VehicleParameters
from diffplan.sim.reactive import ACTIVE, ReactiveConfig, ReactiveState, ReactiveWorld
from diffplan.sim.timing import ReplanTiming, Timing, shift_trajectory

Controller = Literal["lqr", "perfect"]

#: the closed-loop protocol's revision: bump it when a change to the simulator, its planners'
#: reference behaviour or the metrics changes scores with no setting changed, so that stored
#: experiment results computed under the old rules are recomputed (2: logged states start with a
#: path-curvature steering angle, log replay is tracked against the log; 3: the ego starts with the
#: bicycle's yaw rate for that steering angle, reactive agents show their logged heading along a
#: path cleared of standing jitter)
PROTOCOL_VERSION = 3


@dataclass(frozen=True)
class SimConfig:
    mode: Mode = "nonreactive"
    steps: int = SIM_STEPS
    history_steps: int = HISTORY_STEPS
    controller: Controller = "lqr"  # "perfect": the ego follows the plan exactly (log playback)
    vehicle: VehicleParameters = field(default_factory=VehicleParameters)
    # "log": the ego is simulated with the logged ego's own box (``vehicle`` scaled to it; on
    # nuPlan's logs that is the Pacifica anyway); "config": with ``vehicle`` as given
    ego_size: Literal["log", "config"] = "log"
    lqr: LQRConfig = field(default_factory=LQRConfig)
    bicycle: BicycleConfig = field(default_factory=BicycleConfig)
    reactive: ReactiveConfig = field(default_factory=ReactiveConfig)
    #: when the planner is called and when its plans drive (default: every step, at once)
    timing: Timing = field(default_factory=ReplanTiming)


@dataclass(frozen=True, eq=False)
class SimState:
    iteration: int
    ego: BicycleState  # B = 1
    reactive: ReactiveState | None


@dataclass(frozen=True, eq=False)
class RunResult:
    """A finished (or failed) run: the log, the planner's time per step and a failure reason."""

    log: SimulationLog
    planner_ms: NDArray[np.float64]
    failure: str = ""
    #: the trajectory the planner returned at each executed step (plan and candidates, for
    #: recording and drawing), len = log.num_steps - 1
    plans: tuple[Trajectory, ...] = ()


def ego_to_states(ego: list[BicycleState]) -> EgoStates:
    """Bicycle states as rear-axle EgoStates (body-frame lateral velocity and acceleration are 0
    in a kinematic bicycle, as in nuPlan)."""
    cat = {k: np.concatenate([getattr(e, k) for e in ego]) for k in ("x", "y", "heading", "v", "accel",
                                                                     "steering", "yaw_rate")}
    zeros = np.zeros_like(cat["x"])
    return EgoStates(x=cat["x"], y=cat["y"], heading=cat["heading"], vx=cat["v"], vy=zeros, ax=cat["accel"],
                     ay=zeros, yaw_rate=cat["yaw_rate"], steering_angle=cat["steering"])


def logged_vehicle(scenario: Scenario) -> VehicleParameters:
    """The ego's simulated vehicle: its logged box at the current step (the nearest valid step)."""
    tr, row, c = scenario.tracks, scenario.ego_index, scenario.current_step
    valid = np.flatnonzero(tr.valid[row])
    k = int(valid[np.argmin(np.abs(valid - c))]) if len(valid) else c
    length, width = float(tr.length[row, k]), float(tr.width[row, k])
    if not (np.isfinite(length) and np.isfinite(width) and length > 0 and width > 0):
        return VehicleParameters()
    return VehicleParameters.scaled_to(length, width)


class SimWorld:
    def __init__(self, scenario: Scenario, cfg: SimConfig = SimConfig()) -> None:
        if scenario.ego_id is None:
            raise ValueError(f"scenario {scenario.id} has no ego")
        self.scenario = scenario
        if cfg.ego_size == "log":
            cfg = replace(cfg, vehicle=logged_vehicle(scenario))
        self.cfg = cfg
        self.steps = min(cfg.steps, scenario.num_steps - 1 - scenario.current_step)
        self.reactive = ReactiveWorld(scenario, cfg.reactive) if cfg.mode == "reactive" else None
        tr = scenario.tracks
        self.other_rows = np.array([r for r in range(tr.num_agents) if r != scenario.ego_index], dtype=np.intp)
        self.expert = EgoStates.from_track(tr, scenario.ego_index, cfg.vehicle)

    # ------------------------------------------------------------------ state
    def initial_state(self) -> SimState:
        c = self.scenario.current_step
        e = self.expert
        # the yaw rate the bicycle itself has at the logged speed and (path-curvature) steering angle:
        # the log's finite-difference yaw rate is heading noise at a standstill (e.g. -0.24 rad/s at
        # 6 mm/s), and the bicycle's first step would reset it to v tan(steering) / L, a yaw
        # acceleration spike the comfort metric reads at t = 0 whatever the planner does
        v = e.vx[c:c + 1]
        steering = e.steering_angle[c:c + 1]
        ego = BicycleState(x=e.x[c:c + 1], y=e.y[c:c + 1], heading=e.heading[c:c + 1], v=v,
                           accel=e.ax[c:c + 1], steering=steering, steering_rate=np.zeros(1),
                           yaw_rate=v * np.tan(steering) / self.cfg.vehicle.wheelbase, yaw_accel=np.zeros(1))
        return SimState(0, ego, self.reactive.initial_state() if self.reactive else None)

    def step(self, state: SimState, trajectory: Trajectory) -> SimState:
        """Execute one planner trajectory for DT: the ego through the controller, agents by mode."""
        v = self.cfg.vehicle
        e = state.ego
        if self.cfg.controller == "perfect":
            p = trajectory.poses[0]
            speed = float(trajectory.speeds[0]) if trajectory.speeds is not None else float(
                np.hypot(p[0] - e.x[0], p[1] - e.y[0]) / DT)
            yaw_rate = float((p[2] - e.heading[0] + np.pi) % (2 * np.pi) - np.pi) / DT
            ego = BicycleState(x=p[:1].copy(), y=p[1:2].copy(), heading=p[2:3].copy(), v=np.array([speed]),
                               accel=(np.array([speed]) - e.v) / DT, steering=np.arctan(
                                   v.wheelbase * np.array([yaw_rate]) / max(speed, 0.2)),
                               steering_rate=np.zeros(1), yaw_rate=np.array([yaw_rate]),
                               yaw_accel=(np.array([yaw_rate]) - e.yaw_rate) / DT)
        else:
            start = np.stack([e.x, e.y, e.heading], axis=-1) if trajectory.start_pose is None else \
                np.asarray(trajectory.start_pose, dtype=np.float64)[None]
            poses = np.concatenate([start, trajectory.poses])[None]
            ego = track_step(e, poses, v, DT, self.cfg.lqr, self.cfg.bicycle)
        reactive = state.reactive
        if self.reactive is not None and reactive is not None:
            d = v.rear_axle_to_center
            center = np.array([e.x[0] + d * np.cos(e.heading[0]), e.y[0] + d * np.sin(e.heading[0])])
            reactive = self.reactive.step(reactive, self.scenario.current_step + state.iteration,
                                          (center, float(e.heading[0]), v.length, v.width, float(e.v[0])), DT)
        return SimState(state.iteration + 1, ego, reactive)

    # ------------------------------------------------------------------ observations
    def observe(self, state: SimState) -> AgentTracks:
        """The other agents at this iteration, one step (N, 1); IDM agents replace their log rows."""
        step = self.scenario.current_step + state.iteration
        tr = self.scenario.tracks.select(self.other_rows).slice_time(step, step + 1)
        if self.reactive is None or state.reactive is None:
            return tr
        cols = {f: getattr(tr, f).copy() for f in ("x", "y", "heading", "vx", "vy", "length", "width", "valid")}
        poses = self.reactive.poses(state.reactive)
        row_of = {int(r): k for k, r in enumerate(self.other_rows)}
        for i, path in enumerate(self.reactive.paths):
            k = row_of[path.row]
            active = state.reactive.status[i] == ACTIVE
            cols["valid"][k, 0] = active
            if active:
                x, y, h = poses[i]
                sp = state.reactive.speed[i]
                cols["x"][k, 0], cols["y"][k, 0], cols["heading"][k, 0] = x, y, h
                cols["vx"][k, 0], cols["vy"][k, 0] = sp * np.cos(h), sp * np.sin(h)
                cols["length"][k, 0], cols["width"][k, 0] = path.length, path.width
        # moving vehicles that are not (yet / any more) IDM agents are absent in reactive mode
        return AgentTracks(ids=tr.ids, types=tr.types, **cols)

    def lights(self, state: SimState) -> dict[str, LightState]:
        tl = self.scenario.traffic_lights
        step = self.scenario.current_step + state.iteration
        if not tl.lane_ids or step >= tl.states.shape[1]:
            return {}
        return {lid: LightState(int(s)) for lid, s in zip(tl.lane_ids, tl.states[:, step])}

    def initialization(self) -> PlannerInitialization:
        scn = self.scenario
        r = scn.ego_index
        last = int(np.flatnonzero(scn.tracks.valid[r])[-1])
        goal = np.array([scn.tracks.x[r, last], scn.tracks.y[r, last], scn.tracks.heading[r, last]])
        return PlannerInitialization(scenario_id=scn.id, map=scn.map, route=scn.route, goal=goal,
                                     vehicle=self.cfg.vehicle)


def concat_tracks(cols: list[AgentTracks]) -> AgentTracks:
    first = cols[0]
    kw = {f: np.concatenate([getattr(c, f) for c in cols], axis=1)
          for f in ("x", "y", "heading", "vx", "vy", "length", "width", "valid")}
    return AgentTracks(ids=first.ids, types=first.types, **kw)


def history_input(world: SimWorld, states: list[SimState], observations: list[AgentTracks]) -> PlannerInput:
    """The planner's 2 s buffer: logged past before the simulation start, simulated after it."""
    h = world.cfg.history_steps
    k = len(states) - 1
    c = world.scenario.current_step
    past = max(0, h - k)  # steps still taken from the log
    e = world.expert
    ego_parts = []
    if past:
        lo = max(0, c - past)
        ego_parts.append(e.select(slice(lo, c)))
    ego_parts.append(ego_to_states([s.ego for s in states[max(0, k - h):]]))
    agent_cols = []
    if past:
        lo = max(0, c - past)
        agent_cols.append(world.scenario.tracks.select(world.other_rows).slice_time(lo, c))
    agent_cols += observations[max(0, k - h):]
    return PlannerInput(iteration=k, time_s=k * DT, ego_history=EgoStates.stack(ego_parts),
                        agents=concat_tracks(agent_cols), traffic_lights=world.lights(states[-1]))


def run_scenario(scenario: Scenario, planner: Planner, cfg: SimConfig = SimConfig()) -> RunResult:
    """Simulate one scenario closed loop. A planner that raises or returns an unusable trajectory
    ends the run; the log then holds the steps up to the failure and ``failure`` says why.

    At ``cfg.timing`` the planner is called only at its replanning steps, and every step executes
    the newest plan whose latency has passed (or, at a ``PlanSchedule``, that has reached the step
    it first drove in the recorded episode), shifted to that step (``RunResult.plans`` holds those
    executed parts, ``planner_ms`` one time per call)."""
    world = SimWorld(scenario, cfg)
    timing = cfg.timing
    planner.initialize(world.initialization())
    states = [world.initial_state()]
    observations = [world.observe(states[0])]
    times: list[float] = []
    plans: list[Trajectory] = []
    pending: list[tuple[int, int, Trajectory]] = []  # (drives from, planned at, plan), oldest first
    held: tuple[int, Trajectory] | None = None
    failure = ""
    for j in range(world.steps):
        if timing.replans_at(j):
            inp = history_input(world, states, observations)
            t0 = time.perf_counter()
            try:
                plan = planner.compute_trajectory(inp).validate()
            except PlannerError as exc:
                failure = f"planner returned an unusable trajectory at t={inp.time_s:.1f} s: {exc}"
            except Exception as exc:  # a planner bug must not end the evaluation of other scenarios
                failure = f"planner raised {type(exc).__name__} at t={inp.time_s:.1f} s: {exc}"
            times.append((time.perf_counter() - t0) * 1e3)
            if failure:
                break
            start = timing.drives_from(j)
            if start is not None:  # None: a recorded plan that a newer one replaced before it drove
                pending.append((start, j, plan))
        # the first plan drives at once (a deployed world waits for it); later ones after their latency
        while pending and (held is None or pending[0][0] <= j):
            _, made, newest = pending.pop(0)
            held = (made, newest)
        assert held is not None  # step 0 always plans
        traj = shift_trajectory(held[1], held[0], j)
        if traj is None:
            failure = (f"the plan made at t={held[0] * DT:.1f} s ran out at t={j * DT:.1f} s before a newer one "
                       f"drove ({timing.describe()})")
            break
        plans.append(traj)
        states.append(world.step(states[-1], traj))
        observations.append(world.observe(states[-1]))
    log = SimulationLog(scenario=scenario, timestamps=np.arange(len(states), dtype=np.float64) * DT,
                        ego=ego_to_states([s.ego for s in states]), agents=concat_tracks(observations),
                        vehicle=world.cfg.vehicle, mode=cfg.mode, planner=planner.name)
    return RunResult(log=log, planner_ms=np.asarray(times), failure=failure, plans=tuple(plans))


__all__ = ["AgentType", "RunResult", "SimConfig", "SimState", "SimWorld", "run_scenario"]
