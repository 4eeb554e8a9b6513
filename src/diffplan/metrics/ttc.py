"""nuPlan's ``time_to_collision_within_bound``.

At each step the ego box centre and every considered track move on at constant speed along
their headings, in ``time_step_size`` steps up to (not including) ``time_horizon``; the TTC is the
first projected time at which the ego box meets a track box (inf if none). Considered tracks:
those ahead (within 30 deg of the ego heading, seen from the rear axle), plus those not behind
(> 150 deg) when the ego is not within its lane(s) or its rear axle is in an intersection.
Tracks the ego has collided with are dropped from the collision step on; the TTC is 0 at steps
with an at-fault collision; steps with ego speed <= 5e-3 m/s keep inf. Only tracks whose boxes,
stretched over the horizon, overlap the ego's stretched box are projected (nuPlan's pre-filter).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from diffplan.geometry import box_corners
from diffplan.metrics.base import MetricResult, per_log, readonly, register
from diffplan.metrics.collisions import (
    REAR_ANGLE,
    agent_speed,
    boxes_intersect,
    circles_overlap,
    collisions,
    ego_in_own_lanes,
    relative_angle,
)
from diffplan.sim.datatypes import SimulationLog

AHEAD_ANGLE = np.deg2rad(30.0)


@per_log
def rear_axle_in_intersection(log: SimulationLog) -> NDArray[np.bool_]:
    """(T,) whether the ego rear axle lies in a lane flagged as an intersection."""
    lanes = log.scenario.map
    if not any(lane.is_intersection for lane in lanes.lanes.values()):
        return readonly(np.zeros(log.num_steps, dtype=bool))
    return readonly(np.array([any(lanes.lanes[i].is_intersection for i in lanes.lanes_containing(float(x), float(y)))
                              for x, y in zip(log.ego.x, log.ego.y)], dtype=bool))


def _considered_tracks(log: SimulationLog, t: int, collided: set[int]) -> NDArray[np.intp]:
    a = log.agents
    rear_axle = np.array([log.ego.x[t], log.ego.y[t]])
    angle = relative_angle(rear_axle, log.ego.heading[t], np.stack([a.x[:, t], a.y[:, t]], axis=-1))
    ahead = angle < AHEAD_ANGLE
    wide = (not bool(ego_in_own_lanes(log)[t])) or bool(rear_axle_in_intersection(log)[t])
    keep = (ahead | ~(angle > REAR_ANGLE)) if wide else ahead  # NaN angles count as "not behind"
    keep = keep & a.valid[:, t]
    if collided:
        keep[list(collided)] = False
    return np.nonzero(keep)[0]


def _ttc_at_step(log: SimulationLog, t: int, c_e: NDArray[np.float64], rows: NDArray[np.intp], dt: float,
                 horizon: float) -> float:
    ego, veh, a = log.ego, log.vehicle, log.agents
    h_e = float(ego.heading[t])
    d_e = float(ego.speed[t]) * dt * np.array([np.cos(h_e), np.sin(h_e)])
    h_a = a.heading[rows, t]
    c_a = np.stack([a.x[rows, t], a.y[rows, t]], axis=-1)
    d_a = (agent_speed(log)[rows, t] * dt)[:, None] * np.stack([np.cos(h_a), np.sin(h_a)], axis=-1)
    l_a, w_a = a.length[rows, t], a.width[rows, t]

    # pre-filter: boxes stretched along their motion over the whole horizon
    n_steps = horizon / dt
    le = veh.length + float(np.hypot(*d_e)) * n_steps
    la = l_a + np.hypot(d_a[:, 0], d_a[:, 1]) * n_steps
    ce = c_e + n_steps / 2.0 * d_e
    ca = c_a + n_steps / 2.0 * d_a
    near = circles_overlap(ca, np.hypot(la, w_a) / 2.0, ce[None], float(np.hypot(le, veh.width)) / 2.0)
    ego_long = box_corners(ce[0:1], ce[1:2], np.array([h_e]), np.array([le]), np.array([veh.width]))
    track_long = box_corners(ca[:, 0], ca[:, 1], h_a, la, w_a)
    relevant = np.nonzero(near)[0]
    relevant = relevant[boxes_intersect(track_long[relevant], np.repeat(ego_long, len(relevant), axis=0))]
    if len(relevant) == 0:
        return float("inf")

    times = np.arange(dt, horizon, dt)  # nuPlan's projection times
    k = np.arange(1, len(times) + 1, dtype=np.float64)
    ego_k = box_corners(c_e[0] + k * d_e[0], c_e[1] + k * d_e[1], np.full_like(k, h_e),
                        np.full_like(k, veh.length), np.full_like(k, veh.width))  # (K, 4, 2)
    r = relevant
    tx = c_a[r, 0][None] + k[:, None] * d_a[r, 0][None]  # (K, R)
    ty = c_a[r, 1][None] + k[:, None] * d_a[r, 1][None]
    shape = tx.shape
    track_k = box_corners(tx, ty, np.broadcast_to(h_a[r], shape), np.broadcast_to(l_a[r], shape),
                          np.broadcast_to(w_a[r], shape))  # (K, R, 4, 2)
    hits = boxes_intersect(track_k.reshape(-1, 4, 2),
                           np.repeat(ego_k, len(r), axis=0)).reshape(shape).any(axis=1)
    first = np.nonzero(hits)[0]
    return float(times[first[0]]) if len(first) else float("inf")


def time_to_collision(log: SimulationLog, time_step_size: float = 0.1, time_horizon: float = 3.0,
                      stopped_speed_threshold: float = 5e-3) -> NDArray[np.float64]:
    """Per-step TTC (T,) in seconds, inf where no projected collision is found."""
    at_fault_steps = {c.step for c in collisions(log) if c.at_fault}
    collided_at: dict[int, list[int]] = {}
    index = log.agents.index
    for c in collisions(log):
        collided_at.setdefault(c.step, []).append(index[c.agent_id])
    collided: set[int] = set()
    ttc = np.full(log.num_steps, np.inf)
    centres = log.ego.center(log.vehicle)
    for t in range(log.num_steps):
        collided.update(collided_at.get(t, []))
        if t in at_fault_steps:
            ttc[t] = 0.0
            continue
        if log.ego.speed[t] <= stopped_speed_threshold or log.agents.num_agents == 0:
            continue
        rows = _considered_tracks(log, t, collided)
        if len(rows):
            ttc[t] = _ttc_at_step(log, t, centres[t], rows, time_step_size, time_horizon)
    return ttc


@dataclass(frozen=True)
class TimeToCollisionWithinBound:
    """Score 1 iff the TTC exceeds ``least_min_ttc`` at every step."""

    time_step_size: float = 0.1
    time_horizon: float = 3.0
    least_min_ttc: float = 0.95

    @property
    def name(self) -> str:
        return "time_to_collision_within_bound"

    def __call__(self, log: SimulationLog) -> MetricResult:
        ttc = time_to_collision(log, self.time_step_size, self.time_horizon)
        ok = bool(np.all(ttc > self.least_min_ttc))
        failure = ""
        if not ok:
            k = int(np.argmin(ttc))
            failure = (f"time to collision {ttc[k]:.2f} s <= {self.least_min_ttc:g} s "
                       f"at t={log.timestamps[k]:.1f} s")
        stats = {"min_time_to_collision": float(np.min(ttc)), self.name: float(ok)}
        return MetricResult(self.name, float(ok), stats, failure, ttc)


register(TimeToCollisionWithinBound())
