"""``SceneSnapshot``: what the feature builder reads, taken from a log or from the simulator.

Both entry points produce the same world-frame description of one planning moment, so one code
path (``features.builder.build_features``) turns either into ``PlanningFeatures``:

- ``snapshot_from_scenario``: a logged scenario at a time step, any track as the planning subject
  (training; the future is known). Missing dynamics come from central differences (Eq. 2).
- ``snapshot_from_sim``: the planner interface's inputs (closed loop; no future). The simulator
  carries rear-axle ``EgoStates`` with their own acceleration, yaw rate and steering.

Dynamics mean the same in both: ``v`` is the box-centre speed, ``a`` the longitudinal acceleration
of the rear axle (the kinematic bicycle's state), ``yaw_rate`` rad/s and ``steering`` the front-wheel
angle of a bicycle with the subject's wheelbase.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from diffplan.errors import DataError
from diffplan.geometry import wrap_angle
from diffplan.planning.interface import PlannerInitialization, PlannerInput
from diffplan.scenario.augmentation import logged_route
from diffplan.scenario.datatypes import DT, FUTURE_STEPS, HISTORY_STEPS, AgentTracks, LaneMap, LightState, Scenario
from diffplan.sim.datatypes import STEERING_WINDOW, EgoStates, VehicleParameters, logged_steering

_PACIFICA = VehicleParameters()


def subject_vehicle(length: float, width: float) -> VehicleParameters:
    """Axle geometry for a logged box of the given size: the Pacifica's overhang ratios scaled to
    the box length, its wheelbase (3.089 m) and steering limit kept. Logs give box sizes only."""
    scale = length / _PACIFICA.length
    return VehicleParameters(width=width, front_length=_PACIFICA.front_length * scale,
                             rear_length=_PACIFICA.rear_length * scale, wheelbase=_PACIFICA.wheelbase,
                             max_steering_angle=_PACIFICA.max_steering_angle)


@dataclass(frozen=True, eq=False)
class SceneSnapshot:
    """One planning moment in the world frame (box centres, radians, m/s).

    origin (3,) subject box centre x, y and heading now; dynamics (4,) v, a, yaw_rate, steering;
    size (2,) subject length, width; subject_history (H, 7) AGENT_STATE oldest first, the last row
    is now; subject_history_valid (H,); agents: the other agents over the same H steps (the subject
    is not among them); lights: state now of each lit lane; route: ordered lane ids.
    Targets, None in closed loop: subject_future (F, 4) x, y, heading, v at steps 1..F after now,
    subject_future_valid (F,), agent_future: the same agents (same rows) over those F steps.
    """

    scenario_id: str
    map: LaneMap
    route: tuple[str, ...]
    origin: NDArray[np.float64]
    dynamics: NDArray[np.float64]
    size: NDArray[np.float64]
    subject_history: NDArray[np.float64]
    subject_history_valid: NDArray[np.bool_]
    agents: AgentTracks
    lights: Mapping[str, LightState] = field(default_factory=dict)
    subject_future: NDArray[np.float64] | None = None
    subject_future_valid: NDArray[np.bool_] | None = None
    agent_future: AgentTracks | None = None

    @property
    def has_future(self) -> bool:
        return self.subject_future is not None

    def validate(self) -> SceneSnapshot:
        """Shapes agree with each other; raises DataError naming the field."""
        h = len(self.subject_history)
        checks = {
            "origin": (self.origin.shape, (3,)), "dynamics": (self.dynamics.shape, (4,)),
            "size": (self.size.shape, (2,)), "subject_history": (self.subject_history.shape, (h, 7)),
            "subject_history_valid": (self.subject_history_valid.shape, (h,)),
            "agents.num_steps": ((self.agents.num_steps,), (h,)),
        }
        if self.subject_future is not None:
            f = len(self.subject_future)
            checks["subject_future"] = (self.subject_future.shape, (f, 4))
            valid = self.subject_future_valid
            checks["subject_future_valid"] = ((None,) if valid is None else valid.shape, (f,))
            fut = self.agent_future
            checks["agent_future"] = ((None,) if fut is None else (fut.num_agents, fut.num_steps),
                                      (self.agents.num_agents, f))
        for name, (got, want) in checks.items():
            if got != want:
                raise DataError(self.scenario_id, f"snapshot.{name}", got, f"expected shape {want}")
        if not np.isfinite(self.origin).all() or not np.isfinite(self.dynamics).all():
            raise DataError(self.scenario_id, "snapshot.origin", self.origin.tolist(), "non-finite subject state")
        return self


# ------------------------------------------------------------------ from a log

def _derivative(values: NDArray[np.float64], valid: NDArray[np.bool_], k: int, wrap: bool = False) -> float:
    """Eq. 2 at step k: (x[k+1] - x[k-1]) / (2 dt), one-sided where a neighbour is missing (the
    angle difference wrapped); 0 when neither neighbour is valid."""
    lo = k - 1 if k >= 1 and valid[k - 1] else k
    hi = k + 1 if k + 1 < len(values) and valid[k + 1] else k
    if hi == lo:
        return 0.0
    diff = values[hi] - values[lo]
    return float(wrap_angle(diff) if wrap else diff) / ((hi - lo) * DT)


def _rear_velocity(tr: AgentTracks, row: int, k: int, d: float) -> NDArray[np.float64]:
    """Rear-axle world velocity at step k: centre velocity minus omega x r (r = d along the heading)."""
    w = _derivative(tr.heading[row], tr.valid[row], k, wrap=True)
    h = tr.heading[row, k]
    return np.array([tr.vx[row, k] + w * d * np.sin(h), tr.vy[row, k] - w * d * np.cos(h)])


def log_dynamics(tr: AgentTracks, row: int, k: int, vehicle: VehicleParameters) -> NDArray[np.float64]:
    """(v, a, yaw_rate, steering) of a logged track at step k by central differences (Eq. 2).

    v: centre speed; yaw_rate = wrap(theta[k+1] - theta[k-1]) / (2 dt); a: the rear-axle velocity
    differenced the same way and projected on the heading; steering = arctan(L * path curvature)
    (``sim.datatypes.logged_steering``: 0 for a stopped or creeping car, whose yaw rate is heading
    noise), clipped to the steering limit."""
    valid = tr.valid[row]
    d = vehicle.rear_axle_to_center
    yaw_rate = _derivative(tr.heading[row], valid, k, wrap=True)
    lo = k - 1 if k >= 1 and valid[k - 1] else k
    hi = k + 1 if k + 1 < tr.num_steps and valid[k + 1] else k
    h = tr.heading[row, k]
    accel = 0.0
    if hi != lo:
        dv = (_rear_velocity(tr, row, hi, d) - _rear_velocity(tr, row, lo, d)) / ((hi - lo) * DT)
        accel = float(dv[0] * np.cos(h) + dv[1] * np.sin(h))
    # the simulator's rule for a logged state (path curvature over +-0.5 s and >= 1 m of travel),
    # so that a planner sees in training the steering angle closed loop starts it with
    lo_w, hi_w = max(k - STEERING_WINDOW, 0), min(k + STEERING_WINDOW + 1, tr.num_steps)
    hw = tr.heading[row, lo_w:hi_w]
    rear_v = _rear_velocity(tr, row, k, d)
    steering = float(logged_steering(tr.x[row, lo_w:hi_w] - d * np.cos(hw), tr.y[row, lo_w:hi_w] - d * np.sin(hw),
                                     hw, np.full(len(hw), rear_v[0] * np.cos(h) + rear_v[1] * np.sin(h)),
                                     tr.valid[row, lo_w:hi_w], vehicle)[k - lo_w])
    speed = float(np.hypot(tr.vx[row, k], tr.vy[row, k]))
    return np.array([speed, accel, yaw_rate, steering])


def _track_states(tr: AgentTracks, row: int, start: int, stop: int) -> NDArray[np.float64]:
    """AGENT_STATE (stop - start, 7) of one track over [start, stop); rows outside the log are 0."""
    out = np.zeros((stop - start, 7))
    lo, hi = max(start, 0), min(stop, tr.num_steps)
    if hi > lo:
        cols = (tr.x, tr.y, tr.heading, tr.vx, tr.vy, tr.length, tr.width)
        out[lo - start:hi - start] = np.stack([c[row, lo:hi] for c in cols], axis=-1)
    return out


def _track_valid(tr: AgentTracks, row: int, start: int, stop: int) -> NDArray[np.bool_]:
    out = np.zeros(stop - start, bool)
    lo, hi = max(start, 0), min(stop, tr.num_steps)
    if hi > lo:
        out[lo - start:hi - start] = tr.valid[row, lo:hi]
    return out


def _padded_window(tr: AgentTracks, start: int, stop: int) -> AgentTracks:
    """Steps [start, stop) of every track; steps outside the log are invalid zeros."""
    lo, hi = max(start, 0), min(stop, tr.num_steps)
    before, after = lo - start, stop - hi
    cut = tr.slice_time(lo, hi)
    if not before and not after:
        return cut
    kw = {f: np.pad(getattr(cut, f), ((0, 0), (before, after))) for f in
          ("x", "y", "heading", "vx", "vy", "length", "width", "valid")}
    return AgentTracks(ids=tr.ids, types=tr.types, **kw)


def snapshot_from_scenario(scenario: Scenario, subject_id: str, step: int, route: tuple[str, ...] | None = None,
                           history_steps: int = HISTORY_STEPS, future_steps: int = FUTURE_STEPS) -> SceneSnapshot:
    """The moment ``step`` of a logged scenario with track ``subject_id`` as the planning subject.

    ``route`` defaults to the scenario's route when the subject is its ego, else the subject's own
    logged path matched to lanes (``logged_route``). Steps before or after the log are invalid.
    """
    tr = scenario.tracks
    if subject_id not in tr.index:
        raise DataError(scenario.id, "subject_id", subject_id, "no such track in the scenario")
    if not 0 <= step < scenario.num_steps:
        raise DataError(scenario.id, "step", step, f"outside [0, {scenario.num_steps})")
    row = tr.index[subject_id]
    if not tr.valid[row, step]:
        raise DataError(scenario.id, "step", step, f"track {subject_id!r} is not observed at this step")
    if route is None:
        route = scenario.route if subject_id == scenario.ego_id and scenario.route else \
            logged_route(scenario, row, step, history_steps, future_steps)
    unknown = [lid for lid in route if lid not in scenario.map.lanes]
    if unknown:
        raise DataError(scenario.id, "route", unknown[0], "route lane is not in the map")
    start, now, stop = step - history_steps, step + 1, step + future_steps + 1
    hist = _track_states(tr, row, start, now)
    fut = _track_states(tr, row, now, stop)
    others = np.array([r for r in range(tr.num_agents) if r != row], dtype=np.intp)
    # cut the time window first: selecting rows of a whole long log would copy all of it
    window = _padded_window(tr, start, stop).select(others)
    hist_steps = now - start
    tl = scenario.traffic_lights
    lights = {lid: LightState(int(s)) for lid, s in zip(tl.lane_ids, tl.states[:, step])} if tl.lane_ids else {}
    return SceneSnapshot(
        scenario_id=scenario.id, map=scenario.map, route=tuple(route), origin=hist[-1, :3].copy(),
        dynamics=log_dynamics(tr, row, step, subject_vehicle(float(tr.length[row, step]), float(tr.width[row, step]))),
        size=hist[-1, 5:7].copy(), subject_history=hist, subject_history_valid=_track_valid(tr, row, start, now),
        agents=window.slice_time(0, hist_steps), lights=lights,
        subject_future=np.concatenate([fut[:, :3], np.hypot(fut[:, 3], fut[:, 4])[:, None]], axis=-1),
        subject_future_valid=_track_valid(tr, row, now, stop), agent_future=window.slice_time(hist_steps, stop - start),
    ).validate()


# ------------------------------------------------------------------ from the simulator

def _centre_states(ego: EgoStates, vehicle: VehicleParameters) -> NDArray[np.float64]:
    """AGENT_STATE (T, 7) of rear-axle states: box centre, centre velocity = rear velocity + omega x r."""
    c, s = np.cos(ego.heading), np.sin(ego.heading)
    d = vehicle.rear_axle_to_center
    centre = ego.center(vehicle)
    vx = c * ego.vx - s * ego.vy - ego.yaw_rate * d * s
    vy = s * ego.vx + c * ego.vy + ego.yaw_rate * d * c
    n = len(ego)
    return np.stack([centre[:, 0], centre[:, 1], ego.heading, vx, vy, np.full(n, vehicle.length),
                     np.full(n, vehicle.width)], axis=-1)


def snapshot_from_sim(init: PlannerInitialization, inp: PlannerInput) -> SceneSnapshot:
    """The closed-loop moment the planner sees: its history buffer, the map, route and lights."""
    ego = inp.ego_history
    if len(ego) == 0:
        raise DataError(init.scenario_id, "ego_history", 0, "the planner input holds no ego state")
    if inp.agents.num_steps != len(ego):
        raise DataError(init.scenario_id, "agents.num_steps", inp.agents.num_steps,
                        f"the agent history must span the ego history's {len(ego)} steps")
    hist = _centre_states(ego, init.vehicle)
    dyn = np.array([np.hypot(hist[-1, 3], hist[-1, 4]), ego.ax[-1], ego.yaw_rate[-1], ego.steering_angle[-1]])
    return SceneSnapshot(
        scenario_id=init.scenario_id, map=init.map, route=tuple(init.route), origin=hist[-1, :3].copy(),
        dynamics=dyn.astype(np.float64), size=np.array([init.vehicle.length, init.vehicle.width]),
        subject_history=hist, subject_history_valid=np.ones(len(ego), bool), agents=inp.agents,
        lights=dict(inp.traffic_lights),
    ).validate()


def planner_view(scenario: Scenario, subject_id: str, step: int, history_steps: int = HISTORY_STEPS) -> tuple[
        PlannerInitialization, PlannerInput]:
    """What the simulator would hand a planner at ``step`` had ``subject_id`` driven its logged track:
    rear-axle ``EgoStates.from_track`` states (a box-sized vehicle, ``subject_vehicle``), the other
    tracks over the same history, the lights now. For open-loop checks of planners on logs."""
    tr = scenario.tracks
    if subject_id not in tr.index:
        raise DataError(scenario.id, "subject_id", subject_id, "no such track in the scenario")
    row = tr.index[subject_id]
    if not 0 <= step < scenario.num_steps or not tr.valid[row, step]:
        raise DataError(scenario.id, "step", step, f"track {subject_id!r} is not observed at this step")
    start = max(0, step - history_steps)
    vehicle = subject_vehicle(float(tr.length[row, step]), float(tr.width[row, step]))
    ego = EgoStates.from_track(tr, row, vehicle).select(slice(start, step + 1))
    others = np.array([r for r in range(tr.num_agents) if r != row], dtype=np.intp)
    agents = tr.slice_time(start, step + 1).select(others)
    tl = scenario.traffic_lights
    lights = {lid: LightState(int(s)) for lid, s in zip(tl.lane_ids, tl.states[:, step])} if tl.lane_ids else {}
    goal = np.array([tr.x[row, step], tr.y[row, step], tr.heading[row, step]])
    init = PlannerInitialization(scenario_id=scenario.id, map=scenario.map, route=scenario.route, goal=goal,
                                 vehicle=vehicle)
    return init, PlannerInput(iteration=0, time_s=0.0, ego_history=ego, agents=agents, traffic_lights=lights)
