"""PLUTO's rule-based post-processing of the learned planner's candidates (``post=pdm``), on our
PDM-Closed machinery.

Every step (PLUTO's ``pluto_planner.py``, ``trajectory_evaluator.py``, ``pluto_planner.yaml``):
the top-20 candidates by logit, their logits softmaxed, plus the reference-free trajectory with a
fixed probability of 0.25 (and, when the refinement is on, the refined best candidate with the best
candidate's probability); each candidate's first 4 s are tracked from the current ego state with
PDM's LQR + bicycle and scored by PDM's scorer against PDM's constant-velocity forecast; the
candidate with the highest ``rule score + 0.3 · probability`` is driven, as its own plan (not its
simulated rollout). PDM's emergency brake replaces it when it collides at fault soon while the ego
is slow.

The scorer reads nothing of a proposal but its simulated rollout: progress is the rollout box
centre's advance along the route centreline (PDM's ``progress_along``), which is also how PLUTO
measures it (along the route baseline path), so learned candidates need no IDM path of their own.
Differences from PLUTO kept on purpose: PDM's forecast and scorer (no speed-limit term, PDM's
direction thresholds, no comfort multiplier) instead of PLUTO's evaluator on the network's
predictions; PDM's brake rule (2 s, 5 m/s) instead of PLUTO's max(v/2.4 + 0.5, 3) s, 8 m/s.
Entering a red-light lane scores as an at-fault static collision, as in PLUTO's evaluator: learned
candidates, unlike PDM's IDM proposals, are not stopped at red lights before scoring. Past the end
of the route centreline, where the scenario's map is cut, a candidate is not judged off the road
(``PDMScorerConfig.open_route_end_width_m``): otherwise, in the last seconds of a highD window,
every candidate that keeps its speed leaves the cut map within the 4 s rollout and the only
survivors are hard brakes. The exemption ends when the ego comes within 25 m of the end
(``open_route_end_until_m``): from there the cut is judged as PDM does and the ego stops on the map.
Without that, on SinD's short intersection maps the ego itself drove off the cut (the expert ends
8–17 m before it there, 34–51 m before it in highD windows). Not in PLUTO either: before the
rollouts, every candidate is re-timed along its own path so that it runs nowhere ahead of the ego
speeding up at 2 m/s² (``limit_acceleration``). Learned plans often start far faster than the ego
drives, PDM's comfort check (one Savitzky–Golay fit over the 4 s rollout) does not see such a
burst, and replanning every 0.1 s drives it: on SinD, B's seed 1 broke nuPlan's 2.40 m/s² bound in
43 of 64 scenarios.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace

import numpy as np
import torch
from numpy.typing import NDArray

from diffplan.geometry import wrap_angle
from diffplan.model.planner_model import INVALID_SCORE, PlannerOutput
from diffplan.planning.interface import PlannerInitialization, PlannerInput, Trajectory
from diffplan.planning.pdm.config import PDMConfig, PDMScorerConfig
from diffplan.planning.pdm.observation import build_observation
from diffplan.planning.pdm.planner import brake_trajectory, needs_emergency_brake, simulate, start_offroad_tolerance
from diffplan.planning.pdm.proposals import Proposals, proposal_paths
from diffplan.planning.pdm.scorer import EgoRollouts, PDMScores, ScoringMap, score_proposals
from diffplan.planning.route_path import route_candidates, route_centerline
from diffplan.scenario.datatypes import LightState

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]
REF_FREE = -1  #: candidate index of the reference-free trajectory
REFINED = -2  #: candidate index of the refined best candidate
#: past the route centreline's end (where the scenario's map is cut) a candidate is not judged off
#: the road within this distance of the end's tangent line: two lanes either side of the route lane
OPEN_ROUTE_END_WIDTH_M = 8.0
#: ... until the ego comes this close to the end (then it must stop on the map)
OPEN_ROUTE_END_UNTIL_M = 25.0
#: the fastest speed-up a driven candidate may plan: below nuPlan's comfort bound of 2.40 m/s² on the
#: driven longitudinal acceleration, with room for the tracker's overshoot
MAX_ACCEL_MPS2 = 2.0


@dataclass(frozen=True)
class PostConfig:
    """``pluto_planner.yaml``'s post-processing numbers; ``pdm`` gives the rollout horizon
    (``proposal_steps``, 40 × 0.1 s as PLUTO's ``eval_num_frames``), forecast, scorer and brake."""

    top_k: int = 20  # candidate_max_num
    ref_free_prob: float = 0.25
    learned_weight: float = 0.3  # learning_based_score_weight
    # not PLUTO's: candidates re-timed along their paths to run nowhere ahead of the ego speeding up
    # at this (m/s², None: as planned) before they are rolled out, so what is scored is what is
    # driven (``limit_acceleration``)
    max_accel_mps2: float | None = MAX_ACCEL_MPS2
    pdm: PDMConfig = field(default_factory=lambda: PDMConfig(
        scorer=PDMScorerConfig(red_light_is_collision=True, open_route_end_width_m=OPEN_ROUTE_END_WIDTH_M,
                               open_route_end_until_m=OPEN_ROUTE_END_UNTIL_M)))

    def __post_init__(self) -> None:
        if self.top_k < 1:
            raise ValueError(f"top_k {self.top_k} must be >= 1")
        if self.max_accel_mps2 is not None and not self.max_accel_mps2 > 0:
            raise ValueError(f"max_accel_mps2 {self.max_accel_mps2} must be > 0 (or None)")


@dataclass(frozen=True, eq=False)
class Candidates:
    """K candidate plans in the world: rear-axle poses (K, T, 3) at dt .. T·dt, speeds (K, T),
    learned probability (K,), index (K,): the flat query r·M + m, ``REF_FREE`` or ``REFINED``."""

    poses: FloatArray
    speeds: FloatArray
    prob: FloatArray
    index: IntArray

    def __len__(self) -> int:
        return int(self.poses.shape[0])


@dataclass(frozen=True, eq=False)
class PostStep:
    """What one post-processed step saw and decided. ``final`` (K,) = rule score + weight ·
    learned probability; ``chosen`` the row driven (its plan, or the brake when ``emergency_brake``)."""

    candidates: Candidates
    rollouts: EgoRollouts
    scores: PDMScores
    final: FloatArray
    chosen: int
    emergency_brake: bool
    trajectory: Trajectory

    @property
    def rule_scores(self) -> FloatArray:
        return self.scores.total

    @property
    def chosen_index(self) -> int:
        """The chosen candidate's model index (flat query, ``REF_FREE`` or ``REFINED``)."""
        return int(self.candidates.index[self.chosen])


def top_candidates(logits: FloatArray, top_k: int, ref_free_prob: float) -> tuple[IntArray, FloatArray]:
    """PLUTO's ``_trim_candidates``: (index (K,), probability (K,)) of the ``top_k`` highest logits
    (N,) (padded queries at ``INVALID_SCORE`` left out), softmaxed among themselves, then
    ``REF_FREE`` with ``ref_free_prob``."""
    valid = np.flatnonzero(logits > INVALID_SCORE)
    order = valid[np.argsort(-logits[valid], kind="stable")][:top_k]
    z = np.exp(logits[order] - (logits[order].max() if len(order) else 0.0))
    prob = z / z.sum() if len(order) else z
    return np.append(order, REF_FREE).astype(np.intp), np.append(prob, ref_free_prob)


def combine(rule: FloatArray, prob: FloatArray, weight: float) -> FloatArray:
    """PLUTO's final score: rule score + ``weight`` · learned probability."""
    return np.asarray(rule + weight * prob, dtype=np.float64)


def candidate_plans(out: PlannerOutput, refined: torch.Tensor | None,
                    cfg: PostConfig) -> tuple[FloatArray, IntArray, FloatArray]:
    """(plans (K, T, 4) box-centre x, y, θ, v in the subject frame, index (K,), probability (K,)) of
    sample 0: the top candidates and the reference-free one, then the refined best candidate
    (B, T, 4) when given, with the probability of the candidate it refined."""
    t = out.ref_free.shape[1]
    logits = out.scores[0].reshape(-1).detach().cpu().double().numpy()
    index, prob = top_candidates(logits, cfg.top_k, cfg.ref_free_prob)
    queries = out.trajectories[0].reshape(-1, t, 4)[torch.as_tensor(index[:-1], device=out.ref_free.device)]
    plans = [queries, out.ref_free[0:1]]
    if refined is not None:
        best = int(out.best_index[0])
        index = np.append(index, REFINED).astype(np.intp)
        prob = np.append(prob, prob[index[:-1] == best][0])
        plans.append(refined[0:1])
    return torch.cat(plans).detach().cpu().double().numpy(), index, prob


def limit_acceleration(cands: Candidates, pose: FloatArray, speed: float, max_accel: float,
                       dt: float) -> Candidates:
    """The candidates re-timed along their own paths (from the rear axle ``pose`` now) so that none
    runs ahead of the ego speeding up at ``max_accel`` from its ``speed``: a plan point is reached
    at its planned time where the envelope v·t + a·t²/2 allows, else later, on the envelope. A plan
    that never runs ahead is driven as planned; a re-timed one reaches each point of its path later,
    never sooner, and stays on the path. The envelope caps the distance, not each step's speed, so
    the jitter of a plan's points does not ratchet its speed down. Learned plans often begin far
    faster than the ego drives (5–8 m/s² in the first 0.5 s on SinD), and PDM's comfort check, one
    Savitzky–Golay fit over the 4 s rollout, smooths such a burst away while the closed loop,
    replanning every step, drives it."""
    k, t = cands.speeds.shape
    xy = np.concatenate([np.broadcast_to(pose[:2], (k, 1, 2)), cands.poses[:, :, :2]], axis=1)  # (K, T+1, 2)
    s = np.concatenate([np.zeros((k, 1)), np.cumsum(np.linalg.norm(np.diff(xy, axis=1), axis=-1), axis=1)], axis=1)
    time = dt * np.arange(1, t + 1)
    envelope = max(float(speed), 0.0) * time + 0.5 * max_accel * time ** 2
    capped = s[:, 1:] > envelope
    if not capped.any():
        return cands
    s_new = np.minimum(s[:, 1:], envelope)
    v = np.diff(s_new, axis=1, prepend=0.0) / dt
    heading = np.unwrap(np.concatenate([np.full((k, 1), pose[2]), cands.poses[:, :, 2]], axis=1), axis=1)
    poses = np.stack([np.stack([np.interp(s_new[r], s[r], xy[r, :, 0]), np.interp(s_new[r], s[r], xy[r, :, 1]),
                                wrap_angle(np.interp(s_new[r], s[r], heading[r]))], axis=-1) for r in range(k)])
    poses[~capped] = cands.poses[~capped]
    return replace(cands, poses=poses, speeds=np.where(capped, v, cands.speeds))


def _learned_proposals(poses: FloatArray) -> Proposals:
    """Reference poses (K, k + 1, 3) (now first) as PDM proposals. ``simulate`` reads only the
    poses; the IDM fields mean nothing for a learned plan and are NaN so that nothing uses them."""
    b, n = poses.shape[:2]
    nan = np.full((b, n), np.nan)
    return Proposals(poses=poses, progress=nan, velocity=nan, leader=np.full((b, n, 3), np.nan),
                     lateral=np.full(b, -1, np.intp), target_velocity=np.full(b, np.nan))


def _row(scores: PDMScores, i: int) -> PDMScores:
    """The score table of row ``i`` alone (so PDM's brake rule reads the chosen candidate)."""
    return replace(scores, **{f.name: getattr(scores, f.name)[i:i + 1] for f in fields(scores)})


class PDMPostProcessor:
    """Chooses among a step's learned candidates by PDM's rule score plus the learned probability.
    The route centreline and the scoring map are fixed at the first step (as PDM-Closed does)."""

    def __init__(self, init: PlannerInitialization, cfg: PostConfig = PostConfig()) -> None:
        self.init, self.cfg = init, cfg
        self._route_lanes = route_candidates(init.map, init.route)
        self._smap: ScoringMap | None = None
        self._collided: frozenset[str] = frozenset()
        self.skipped = 0  # steps without a route centreline near the ego (the learned choice is driven)

    def _scoring_map(self, pose: FloatArray) -> ScoringMap | None:
        if self._smap is None:
            line = route_centerline(self.init.map, self.init.route, pose[:2], float(pose[2]))
            if line is None or line.length < 1.0:
                return None
            path = proposal_paths(line, ())[0]
            tolerance = max(self.cfg.pdm.scorer.drivable_area_tolerance_m,
                            start_offroad_tolerance(self.init.map, pose, self.init.vehicle))
            self._smap = ScoringMap.build(self.init.map, self._route_lanes, path.poses[:, :2], tolerance)
        return self._smap

    def select(self, inp: PlannerInput, cands: Candidates) -> PostStep | None:
        """The step's decision, or None (and ``skipped`` counts it) when there is no route
        centreline to measure progress on."""
        cfg, vehicle = self.cfg.pdm, self.init.vehicle
        ego = inp.ego_history
        pose = np.array([ego.x[-1], ego.y[-1], ego.heading[-1]])
        smap = self._scoring_map(pose)
        if smap is None:
            self.skipped += 1
            return None
        red = {lid: self.init.map.lanes[lid].polygon for lid, state in inp.traffic_lights.items()
               if state == LightState.RED and lid in self._route_lanes}
        speed = float(np.hypot(ego.vx[-1], ego.vy[-1]))
        if self.cfg.max_accel_mps2 is not None:
            cands = limit_acceleration(cands, pose, speed, self.cfg.max_accel_mps2, cfg.dt)
        obs = build_observation(inp.agents, pose, vehicle, red, self._collided, cfg)
        self._collided = obs.collided
        k = min(cfg.proposal_steps, cands.poses.shape[1])
        ref = np.concatenate([np.broadcast_to(pose, (len(cands), 1, 3)), cands.poses[:, :k]], axis=1)
        rollouts = simulate(_learned_proposals(ref), ego, vehicle, cfg.dt)
        scores = score_proposals(rollouts, obs, smap, vehicle, cfg)
        final = combine(scores.total, cands.prob, self.cfg.learned_weight)
        chosen = int(np.argmax(final))
        brake = needs_emergency_brake(_row(scores, chosen), speed, cfg)
        traj = (brake_trajectory(ego, vehicle, cfg) if brake
                else Trajectory(poses=cands.poses[chosen].copy(), speeds=cands.speeds[chosen].copy()))
        return PostStep(cands, rollouts, scores, final, chosen, brake, traj)
