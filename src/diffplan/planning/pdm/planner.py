"""PDM-Closed (tuplan_garage's ``PDMClosedPlanner``) on diffplan's planner interface.

At the first step the route centreline is fixed and offset by ±1 m. Every step: forecast the
objects at constant velocity, unroll 15 IDM proposals for 4 s, simulate each through nuPlan's
LQR tracker and kinematic bicycle, score the simulated proposals with PDM's metrics and continue
the best one's IDM to 8 s. If the best proposal still collides at fault within 2 s while the ego
is at most 5 m/s fast, PDM's emergency brake replaces it. The output keeps the sideways approach
of PDM's own simulation (see ``PDMClosedPlanner._output``) because our tracker, unlike nuPlan's,
starts its reference at the ego pose.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import shapely
from numpy.typing import NDArray

from diffplan.errors import DataError
from diffplan.geometry import wrap_angle
from diffplan.planning.interface import Planner, PlannerInitialization, PlannerInput, Trajectory
from diffplan.planning.pdm.config import PDMConfig
from diffplan.planning.pdm.observation import PDMObservation, build_observation, ego_box
from diffplan.planning.pdm.proposals import ProposalGenerator, ProposalPath, Proposals, proposal_paths
from diffplan.planning.pdm.scorer import EgoRollouts, PDMScores, ScoringMap, score_proposals
from diffplan.planning.route_path import route_candidates, route_centerline, start_lane
from diffplan.scenario.datatypes import LaneMap, LightState
from diffplan.sim.controller import BicycleState, rollout
from diffplan.sim.datatypes import EgoStates, VehicleParameters

FloatArray = NDArray[np.float64]
NUPLAN_DRIVABLE_THRESHOLD_M = 0.3  # drivable_area_compliance's max_violation_threshold


@dataclass(frozen=True, eq=False)
class PDMStep:
    """What one planning step saw and decided (kept for inspection and tests)."""

    observation: PDMObservation
    proposals: Proposals
    rollouts: EgoRollouts
    scores: PDMScores
    chosen: int
    emergency_brake: bool


def simulate(proposals: Proposals, ego: EgoStates, vehicle: VehicleParameters, dt: float) -> EgoRollouts:
    """Track every proposal from the current ego state (the last of ``ego``) with the LQR + bicycle."""
    b, k = len(proposals), proposals.poses.shape[1] - 1
    prev = ego.select(slice(-2, None)) if len(ego) > 1 else ego

    def now(a: FloatArray) -> FloatArray:
        return np.full(b, a[-1])

    def rate(a: FloatArray) -> FloatArray:
        return np.full(b, (a[-1] - a[0]) / dt if len(a) > 1 else 0.0)

    state = BicycleState(x=now(ego.x), y=now(ego.y), heading=now(ego.heading), v=now(ego.vx), accel=now(ego.ax),
                         steering=now(ego.steering_angle), steering_rate=rate(prev.steering_angle),
                         yaw_rate=now(ego.yaw_rate), yaw_accel=rate(prev.yaw_rate))
    states = rollout(state, proposals.poses, k, vehicle, dt)
    cat = {f: np.stack([getattr(s, f) for s in states], axis=1) for f in ("x", "y", "heading", "v", "accel")}
    ay = np.zeros_like(cat["x"])
    ay[:, 0] = ego.ay[-1]  # the bicycle has no lateral acceleration after the first step
    return EgoRollouts(x=cat["x"], y=cat["y"], heading=cat["heading"], v=cat["v"], ax=cat["accel"], ay=ay)


def brake_trajectory(ego: EgoStates, vehicle: VehicleParameters, cfg: PDMConfig) -> Trajectory:
    """PDM's emergency brake: poses straight ahead at a "correcting" constant velocity from a
    PD law on the box-centre speed (a strong pull to zero above 0.2 m/s)."""
    b = cfg.brake
    v = float(ego.vx[-1])
    a = float(ego.ax[-1] - ego.yaw_rate[-1] ** 2 * vehicle.rear_axle_to_center)  # box-centre acceleration
    if v > 0.2:
        velocity = 1.1 * (v + float(np.clip(-10.0 * v, b.min_long_accel, b.max_long_accel)))
    else:
        velocity = float(np.clip(-4.0 * v - a, b.min_long_accel, b.max_long_accel))
    t = np.arange(1, cfg.trajectory_steps + 1) * cfg.dt
    h = float(ego.heading[-1])
    poses = np.stack([ego.x[-1] + velocity * t * np.cos(h), ego.y[-1] + velocity * t * np.sin(h),
                      np.full_like(t, h)], axis=-1)
    return Trajectory(poses=poses, speeds=np.full_like(t, velocity), dt=cfg.dt)


def offset_like(path: ProposalPath, progress: FloatArray, sim: FloatArray) -> FloatArray:
    """Poses (N, 3) at arc lengths ``progress`` (N,) on ``path``, displaced along the path normal
    and turned as the poses ``sim`` (k <= N, 3) were relative to their foot points on the path at
    the same steps; the last displacement is held after step k."""
    foot = path.interpolate(path.project(sim[:, :2]))
    normal = np.stack([-np.sin(foot[:, 2]), np.cos(foot[:, 2])], axis=-1)
    lateral = ((sim[:, :2] - foot[:, :2]) * normal).sum(axis=-1)
    turn = wrap_angle(sim[:, 2] - foot[:, 2])
    extra = len(progress) - len(sim)
    lateral = np.concatenate([lateral, np.full(extra, lateral[-1])])
    turn = np.concatenate([turn, np.zeros(extra)])
    out = path.interpolate(progress)
    out[:, 0] -= lateral * np.sin(out[:, 2])
    out[:, 1] += lateral * np.cos(out[:, 2])
    out[:, 2] = wrap_angle(out[:, 2] + turn)
    return out


def start_offroad_tolerance(lane_map: LaneMap, pose: FloatArray, vehicle: VehicleParameters) -> float:
    """How far (m) the ego's starting box already lies off the drivable surface, when that is less
    than nuPlan's ``drivable_area_compliance`` threshold (0.3 m); else 0.

    PDM marks a pose off-road when any corner is outside the surface, with no margin. On nuPlan the
    logged start is on the map, but a map a few centimetres off the log puts the start outside: then
    every proposal scores 0 at every step and the argmax falls to the first, slowest one (0.2 × the
    limit) for the whole run. Widening the surface by the start's own offset (a centimetre more)
    keeps PDM's rule for everything beyond it; a start the metric already fails gets no margin.
    """
    area = lane_map.drivable_area
    if area.is_empty:
        return 0.0
    corners = ego_box(pose[0], pose[1], pose[2], vehicle)
    d = float(np.max(shapely.distance(area, shapely.points(corners))))
    return d + 0.01 if 0.0 < d < NUPLAN_DRIVABLE_THRESHOLD_M else 0.0


def needs_emergency_brake(scores: PDMScores, ego_speed: float, cfg: PDMConfig) -> bool:
    """The best proposal collides at fault within the threshold and the ego is slow enough."""
    return bool(scores.collision_step[scores.best] * cfg.dt <= cfg.brake.time_to_infraction_s
                and ego_speed <= cfg.brake.max_ego_speed)


class PDMClosedPlanner(Planner):
    name = "pdm-closed"

    def __init__(self, cfg: PDMConfig = PDMConfig()) -> None:
        self.cfg = cfg
        self._init: PlannerInitialization | None = None
        self._candidates: dict[str, int] = {}
        self._paths: tuple[ProposalPath, ...] = ()
        self._smap: ScoringMap | None = None
        self._collided: frozenset[str] = frozenset()
        self.last_step: PDMStep | None = None

    def initialize(self, init: PlannerInitialization) -> None:
        self._init = init
        self._candidates = route_candidates(init.map, init.route)
        self._paths, self._smap, self._collided, self.last_step = (), None, frozenset(), None

    def _setup(self, pose: FloatArray) -> None:
        """Fix the proposal paths at the first step (PDM plans them at iteration 0 only)."""
        assert self._init is not None
        centerline = route_centerline(self._init.map, self._init.route, pose[:2], float(pose[2]))
        if centerline is None or centerline.length < 1.0:
            raise DataError(self._init.scenario_id, "route", self._init.route,
                            f"no route centreline near the ego at ({pose[0]:.1f}, {pose[1]:.1f})")
        self._paths = proposal_paths(centerline, self.cfg.lateral_offsets)
        tolerance = max(self.cfg.scorer.drivable_area_tolerance_m,
                        start_offroad_tolerance(self._init.map, pose, self._init.vehicle))
        self._smap = ScoringMap.build(self._init.map, self._candidates, self._paths[0].poses[:, :2], tolerance)

    def _speed_limit(self, pose: FloatArray) -> float:
        """Limit of the on-route lane the ego is on now (NaN when unknown)."""
        assert self._init is not None
        lane = start_lane(self._init.map, self._candidates, pose[:2], float(pose[2]))
        return float("nan") if lane is None else float(self._init.map.lanes[lane].speed_limit)

    def compute_trajectory(self, inp: PlannerInput) -> Trajectory:
        assert self._init is not None, "initialize() first"
        cfg, vehicle, lane_map = self.cfg, self._init.vehicle, self._init.map
        ego = inp.ego_history
        pose = np.array([ego.x[-1], ego.y[-1], ego.heading[-1]])
        if not self._paths:
            self._setup(pose)
        assert self._smap is not None
        red = {lid: lane_map.lanes[lid].polygon for lid, state in inp.traffic_lights.items()
               if state == LightState.RED and lid in self._candidates}
        obs = build_observation(inp.agents, pose, vehicle, red, self._collided, cfg)
        self._collided = obs.collided
        generator = ProposalGenerator(self._paths, obs, vehicle, cfg)
        proposals = generator.generate(pose, float(ego.vx[-1]), self._speed_limit(pose))
        rollouts = simulate(proposals, ego, vehicle, cfg.dt)
        scores = score_proposals(rollouts, obs, self._smap, vehicle, cfg)
        brake = needs_emergency_brake(scores, float(np.hypot(ego.vx[-1], ego.vy[-1])), cfg)
        self.last_step = PDMStep(obs, proposals, rollouts, scores, scores.best, brake)
        order = np.argsort(-scores.total, kind="stable")  # the proposals' simulated paths, best first
        candidates = np.stack([rollouts.x[order], rollouts.y[order], rollouts.heading[order]], axis=-1)
        if brake:
            return replace(brake_trajectory(ego, vehicle, cfg), candidates=candidates)
        return replace(self._output(generator.extend(proposals, scores.best), rollouts, scores.best),
                       candidates=candidates)

    def _output(self, best: Proposals, rollouts: EgoRollouts, index: int) -> Trajectory:
        """The chosen proposal as a trajectory to 8 s: PDM's IDM progress along its path, shifted
        sideways the way PDM's own simulation of it approached the path.

        PDM hands nuPlan its IDM poses, which start at the ego's projection on the path, and
        nuPlan's tracker reads the lateral offset to them at t = 0. Our tracker prepends the ego
        pose instead, so a path 1 m to the side with parallel headings would never be steered to.
        The simulated rollout (the same LQR and bicycle) carries that steering; its timing lags the
        IDM profile, so only its lateral offset and relative heading are kept.
        """
        sim = np.stack([rollouts.x[index, 1:], rollouts.y[index, 1:], rollouts.heading[index, 1:]], axis=-1)
        poses = offset_like(self._paths[int(best.lateral[0])], best.progress[0, 1:], sim)
        return Trajectory(poses=poses, speeds=best.velocity[0, 1:].copy(), dt=self.cfg.dt)
