"""The world node: runs scenarios in real time at 10 Hz in the closed-loop simulator (reactive
IDM agents) and executes the newest planned trajectory through the LQR tracker + bicycle.

Per scenario ("episode"):

1. It publishes the route (latched, so a planner that starts later still gets it) with the map
   *reference*, not the map: data paths, format and scenario id. Each node loads the map itself.
2. It publishes the t = 0 state (ego history buffer, objects over the same 2 s, lights) at 10 Hz
   and waits, up to ``startup_timeout_s``, for a first trajectory; the clock starts when it comes.
3. Every 0.1 s of wall time it steps the simulator with the newest accepted trajectory and
   publishes the new state. A held trajectory planned from iteration i is tracked from the current
   iteration j on (its first j - i poses are dropped: ``sim.timing.shift_trajectory``, the rule
   the in-process loop follows at a ``ReplanTiming``), however old ("stale" beyond
   ``stale_trajectory_s``). Once fewer than 10 poses are left (or there never was a plan) the ego
   brakes at ``fallback_decel`` along the last planned path (straight ahead past its end).
   Trajectories from another episode, planned from an older iteration than the held one,
   duplicated or late are dropped and counted.
4. The episode ends after ``seconds`` (15 s by default) or on the first contact of the ego box
   with another agent, or when the planner reports a failure. Its SimulationLog is saved as a
   rollout archive for scoring, with the runtime figures in ``world_results.json``.

After the last scenario it publishes the route with status SHUTDOWN, and the other nodes exit.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import sys
import tempfile
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import shapely
from numpy.typing import NDArray

from diffplan.deploy import messages as msg
from diffplan.deploy.config import DeployConfig, ScenarioLibrary, ScenarioRef
from diffplan.deploy.dds import LATCHED_QOS, Bus
from diffplan.geometry import box_corners, dedupe_polyline, interpolate_pose
from diffplan.planning.interface import Trajectory
from diffplan.scenario.datatypes import DT, FUTURE_STEPS, AgentTracks, Scenario
from diffplan.sim.controller import BicycleState
from diffplan.sim.datatypes import EgoStates, SimulationLog, VehicleParameters
from diffplan.sim.simulator import SimConfig, SimState, SimWorld, concat_tracks, ego_to_states, history_input
from diffplan.sim.timing import shift_trajectory

log = logging.getLogger("diffplan.deploy.world")

END_COMPLETED = "completed"
END_COLLISION = "collision"
END_PLANNER_FAILED = "planner_failed"
END_NO_PLANNER = "no_planner"
END_STOPPED = "stopped"


def brake_trajectory(ego: BicycleState, path: NDArray[np.float64] | None, decel: float,
                     steps: int = FUTURE_STEPS) -> Trajectory:
    """Brake from the current speed at ``decel`` to a stop along ``path`` ((P, 3) poses; the rest of
    the last plan), continued straight ahead from its last pose; straight ahead without one."""
    x, y, h, v = float(ego.x[0]), float(ego.y[0]), float(ego.heading[0]), max(float(ego.v[0]), 0.0)
    t = np.arange(1, steps + 1) * DT
    stop_t = v / decel
    s = np.where(t < stop_t, v * t - 0.5 * decel * t**2, 0.5 * v * stop_t)
    pts = [np.array([[x, y]])]
    end_h = h
    if path is not None and len(path):
        pts.append(path[:, :2])
        end_h = float(path[-1, 2])
    tail = pts[-1][-1]
    reach = float(s[-1]) + 1.0
    pts.append(tail + reach * np.array([[np.cos(end_h), np.sin(end_h)]]))
    line = dedupe_polyline(np.concatenate(pts))
    poses = interpolate_pose(line, s) if len(line) >= 2 else np.tile([x, y, h], (steps, 1))
    if v < 1e-3:
        poses[:, 2] = h  # standing still: keep the heading rather than the path's
    return Trajectory(poses=poses, speeds=np.maximum(v - decel * t, 0.0))


def ego_collides(state: SimState, agents: AgentTracks, world: SimWorld) -> str | None:
    """Id of an agent whose box overlaps the ego box now, or None."""
    rows = np.flatnonzero(agents.valid[:, -1])
    if not len(rows):
        return None
    ego = ego_to_states([state.ego]).corners(world.cfg.vehicle)  # (1, 4, 2)
    a = agents
    boxes = box_corners(a.x[rows, -1], a.y[rows, -1], a.heading[rows, -1], a.length[rows, -1], a.width[rows, -1])
    hit = shapely.intersects(shapely.polygons(boxes), shapely.polygons(ego[0]))
    return str(a.ids[rows[int(np.argmax(hit))]]) if hit.any() else None


@dataclass
class EpisodeStats:
    """Runtime figures of one episode (wall-clock times in ms/s)."""

    episode: int
    scenario_id: str
    end: str = END_COMPLETED
    detail: str = ""
    steps: int = 0
    startup_s: float = 0.0
    wall_s: float = 0.0
    late_ticks: int = 0
    trajectories: int = 0
    planner_sessions: set[int] = field(default_factory=set)
    fresh_steps: int = 0
    stale_steps: int = 0
    fallback_steps: int = 0
    latency_ms: list[float] = field(default_factory=list)
    #: per accepted plan: [the iteration it was planned from, the iteration it first drove or -1 when a
    #: newer plan replaced it first]; ``sim.timing.PlanSchedule.from_record`` replays it in process
    plan_steps: list[list[int]] = field(default_factory=list)
    planner_compute_ms: list[float] = field(default_factory=list)
    rejected: Counter[str] = field(default_factory=Counter)

    def as_dict(self) -> dict[str, Any]:
        d = {k: v for k, v in self.__dict__.items() if k not in ("planner_sessions", "rejected")}
        return {**d, "planner_sessions": len(self.planner_sessions), "rejected": dict(self.rejected)}


@dataclass(frozen=True, eq=False)
class EpisodeOutcome:
    stats: EpisodeStats
    log: SimulationLog


class WorldNode:
    def __init__(self, bus: Bus, stop: Callable[[], bool] = lambda: False) -> None:
        self.bus = bus
        self.cfg = bus.cfg
        self.stop = stop
        self.period = 1.0 / self.cfg.world_hz
        self.route_out = bus.outbox("route", msg.RouteMsg, LATCHED_QOS)
        self.ego_out = bus.outbox("ego_state", msg.EgoStateMsg)
        self.objects_out = bus.outbox("objects", msg.ObjectsMsg)
        self.lights_out = bus.outbox("traffic_lights", msg.TrafficLightsMsg)
        self.trajectories = bus.inbox("trajectory", msg.TrajectoryMsg, msg.decode_trajectory,
                                      max_age_s=self.cfg.late_message_s)
        self.status = bus.inbox("planner_status", msg.PlannerStatusMsg, msg.decode_planner_status)
        self._held: msg.PlannedTrajectory | None = None
        self._applied = True  # whether the held trajectory has been used for a step yet
        self._failure = ""

    # ------------------------------------------------------------------ messages
    def _publish_state(self, episode: int, world: SimWorld, states: list[SimState],
                       observations: list[AgentTracks]) -> None:
        inp = history_input(world, states, observations)
        sid = world.scenario.id
        now = time.time_ns()
        self.ego_out.write(msg.encode_ego_state(self.ego_out.next_meta(now), episode, sid, inp.iteration,
                                                inp.time_s, inp.ego_history))
        self.objects_out.write(msg.encode_objects(self.objects_out.next_meta(now), episode, sid, inp.iteration,
                                                  inp.agents))
        self.lights_out.write(msg.encode_traffic_lights(self.lights_out.next_meta(now), episode, sid, inp.iteration,
                                                        inp.traffic_lights))

    def publish_route(self, episode: int, status: msg.RouteStatus, ref: ScenarioRef, world: SimWorld | None) -> None:
        if world is not None:
            init = world.initialization()
            route, goal, vehicle = init.route, init.goal, init.vehicle
        else:
            route, goal, vehicle = (), np.zeros(3), SimConfig().vehicle
        self.route_out.write(msg.encode_route(self.route_out.next_meta(), episode, status, ref, route, goal, vehicle))

    def _receive(self, episode: int, scenario_id: str, iteration: int, stats: EpisodeStats) -> None:
        """Take new trajectories and planner status; keep the newest valid plan of this episode."""
        for pt in self.trajectories.poll():
            why = self._refuse(pt, episode, scenario_id, iteration)
            if why is not None:
                self.trajectories.reject(why)
                continue
            self._held, self._applied = pt, False
            stats.plan_steps.append([pt.input_iteration, -1])
            stats.trajectories += 1
            stats.planner_sessions.add(pt.meta.session)
            stats.planner_compute_ms.append(pt.compute_s * 1e3)
        for st in self.status.poll():
            if st.episode == episode and st.scenario_id == scenario_id and st.state == msg.PlannerState.FAILED:
                self._failure = st.detail or "the planner reported a failure"

    def _refuse(self, pt: msg.PlannedTrajectory, episode: int, scenario_id: str,
                iteration: int) -> msg.MessageRejected | None:
        topic = self.trajectories.topic
        if pt.episode != episode or pt.scenario_id != scenario_id:
            return msg.MessageRejected(topic, "episode", (pt.episode, pt.scenario_id),
                                       f"the world runs episode {episode} ({scenario_id})", msg.Reason.OTHER_EPISODE)
        if pt.input_iteration > iteration:
            return msg.MessageRejected(topic, "input_iteration", pt.input_iteration,
                                       f"the world has published up to iteration {iteration}", msg.Reason.INVALID)
        if self._held is not None and pt.input_iteration < self._held.input_iteration:
            return msg.MessageRejected(topic, "input_iteration", pt.input_iteration,
                                       f"older than the held plan (iteration {self._held.input_iteration})",
                                       msg.Reason.OUT_OF_ORDER)
        return None

    # ------------------------------------------------------------------ stepping
    def _select(self, iteration: int, state: SimState, stats: EpisodeStats) -> Trajectory:
        held = self._held
        if held is not None:
            part = shift_trajectory(held.trajectory, held.input_iteration, iteration)
            if part is not None:
                if not self._applied:
                    stats.latency_ms.append((time.time_ns() - held.meta.stamp_ns) / 1e6)
                    stats.plan_steps[-1][1] = iteration  # the held plan is the last accepted one
                    self._applied = True
                if (iteration - held.input_iteration) * DT > self.cfg.stale_trajectory_s:
                    stats.stale_steps += 1
                else:
                    stats.fresh_steps += 1
                return part
        stats.fallback_steps += 1
        rest = None
        if held is not None:
            rest = held.trajectory.poses[max(0, iteration - held.input_iteration):]
        return brake_trajectory(state.ego, rest, self.cfg.fallback_decel)

    def _wait_until(self, deadline: float, episode: int, scenario_id: str, iteration: int,
                    stats: EpisodeStats) -> None:
        while (left := deadline - time.monotonic()) > 0:
            self.bus.wait(min(left, 0.05))
            self._receive(episode, scenario_id, iteration, stats)
        self._receive(episode, scenario_id, iteration, stats)  # also when the tick is already late

    def _startup(self, episode: int, world: SimWorld, states: list[SimState], observations: list[AgentTracks],
                 stats: EpisodeStats) -> str:
        """Publish the t = 0 state at the world rate until a first plan arrives; '' or an end reason."""
        t0 = time.monotonic()
        k = 0
        while True:
            self._publish_state(episode, world, states, observations)
            k += 1
            self._wait_until(t0 + k * self.period, episode, world.scenario.id, 0, stats)
            if self._held is not None:
                stats.startup_s = time.monotonic() - t0
                return ""
            if self._failure:
                return END_PLANNER_FAILED
            if self.stop():
                return END_STOPPED
            if time.monotonic() - t0 > self.cfg.startup_timeout_s:
                stats.detail = f"no trajectory from a planner within {self.cfg.startup_timeout_s:g} s"
                return END_NO_PLANNER

    def run_episode(self, episode: int, ref: ScenarioRef, scenario: Scenario, seconds: float) -> EpisodeOutcome:
        sim_cfg = SimConfig(mode="reactive", steps=max(1, round(seconds / DT)))
        world = SimWorld(scenario, sim_cfg)
        stats = EpisodeStats(episode, scenario.id)
        self._held, self._applied, self._failure = None, True, ""
        self.publish_route(episode, msg.RouteStatus.RUNNING, ref, world)
        states = [world.initial_state()]
        observations = [world.observe(states[0])]
        end = self._startup(episode, world, states, observations, stats)
        t0 = time.monotonic()
        for j in range(world.steps if not end else 0):
            self._wait_until(t0 + j * self.period, episode, scenario.id, j, stats)
            if time.monotonic() - (t0 + j * self.period) > self.period:
                stats.late_ticks += 1
            traj = self._select(j, states[-1], stats)
            states.append(world.step(states[-1], traj))
            observations.append(world.observe(states[-1]))
            hit = ego_collides(states[-1], observations[-1], world)
            end = (END_COLLISION if hit else END_PLANNER_FAILED if self._failure
                   else END_STOPPED if self.stop() else "")
            if hit:
                stats.detail = f"ego box touched agent {hit!r} at t={len(states) * DT - DT:.1f} s"
            if end:
                break
            self._publish_state(episode, world, states, observations)
        stats.end = end or END_COMPLETED
        if self._failure:
            stats.detail = self._failure
        stats.steps = len(states) - 1
        stats.wall_s = time.monotonic() - t0 if stats.steps else 0.0
        stats.rejected = self.trajectories.rejected + self.status.rejected
        self.trajectories.rejected, self.status.rejected = Counter(), Counter()
        sim_log = SimulationLog(scenario=scenario, timestamps=np.arange(len(states), dtype=np.float64) * DT,
                                ego=ego_to_states([s.ego for s in states]), agents=concat_tracks(observations),
                                vehicle=world.cfg.vehicle, mode=sim_cfg.mode, planner="sil")
        log.info("episode %d %s: %s after %d steps (%.1f s wall)%s", episode, scenario.id, stats.end, stats.steps,
                 stats.wall_s, f": {stats.detail}" if stats.detail else "")
        return EpisodeOutcome(stats, sim_log)

    def shutdown(self, ref: ScenarioRef, episode: int) -> None:
        """Tell the other nodes that the run is over (and give the message time to reach them)."""
        self.publish_route(episode, msg.RouteStatus.SHUTDOWN, ref, None)
        self.route_out.flush(1.0)


# ---------------------------------------------------------------------- rollouts and results


def save_rollout(sim_log: SimulationLog, path: Path) -> Path:
    """The simulated ego and agents of a run as one ``.npz`` (no pickles), written atomically."""
    arrays: dict[str, Any] = {"timestamps": sim_log.timestamps,
                              "header": np.array(json.dumps({"scenario_id": sim_log.scenario.id,
                                                             "mode": sim_log.mode, "planner": sim_log.planner,
                                                             "vehicle": asdict(sim_log.vehicle)}))}
    for f in ("x", "y", "heading", "vx", "vy", "ax", "ay", "yaw_rate", "steering_angle"):
        arrays[f"ego_{f}"] = getattr(sim_log.ego, f)
    for f in ("ids", "types", "x", "y", "heading", "vx", "vy", "length", "width", "valid"):
        arrays[f"agents_{f}"] = np.asarray(getattr(sim_log.agents, f))
    arrays["agents_ids"] = arrays["agents_ids"].astype(str)
    _atomic(path, lambda tmp: np.savez_compressed(tmp, **arrays), suffix=".npz")
    return path


def load_rollout(path: Path, scenario: Scenario) -> SimulationLog:
    """The SimulationLog saved by :func:`save_rollout` for ``scenario``."""
    from diffplan.errors import NPY_READ_ERRORS, DataError

    try:
        with np.load(path, allow_pickle=False) as z:
            d = {k: z[k] for k in z.files}
        header = json.loads(str(d["header"]))
        ego = EgoStates(**{f: d[f"ego_{f}"] for f in ("x", "y", "heading", "vx", "vy", "ax", "ay", "yaw_rate",
                                                      "steering_angle")})
        agents = AgentTracks(**{f: d[f"agents_{f}"] for f in ("ids", "types", "x", "y", "heading", "vx", "vy",
                                                              "length", "width", "valid")})
    except NPY_READ_ERRORS as exc:
        raise DataError(path, "rollout", path.name, f"not a readable rollout archive ({exc})") from None
    if header["scenario_id"] != scenario.id:
        raise DataError(path, "scenario_id", header["scenario_id"], f"rollout is not of scenario {scenario.id}")
    try:
        vehicle = VehicleParameters(**header["vehicle"]) if "vehicle" in header else SimConfig().vehicle
    except (TypeError, ValueError) as exc:
        raise DataError(path, "vehicle", header.get("vehicle"), f"not vehicle parameters ({exc})") from None
    return SimulationLog(scenario=scenario, timestamps=d["timestamps"], ego=ego, agents=agents,
                         vehicle=vehicle, mode=header["mode"], planner=header["planner"])


def write_json(path: Path, data: Any) -> None:
    _atomic(path, lambda tmp: Path(tmp).write_text(json.dumps(data, indent=1)), suffix=".json")


def _atomic(path: Path, write: Callable[[str], object], suffix: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp" + suffix)
    os.close(fd)
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def run_world(cfg: DeployConfig, refs: Sequence[ScenarioRef], seconds: float, out_dir: Path,
              stop: Callable[[], bool] = lambda: False) -> list[dict[str, Any]]:
    """Run every scenario in turn; ``out_dir`` gets rollouts/ and world_results.json."""
    library = ScenarioLibrary()
    scenarios = [library.get(r) for r in refs]  # load everything before the clock starts
    node = WorldNode(Bus(cfg), stop)
    results: list[dict[str, Any]] = []
    try:
        for e, (ref, scn) in enumerate(zip(refs, scenarios)):
            out = node.run_episode(e, ref, scn, seconds)
            rollout = save_rollout(out.log, out_dir / "rollouts" / f"{e:03d}.npz")
            results.append({**out.stats.as_dict(), "data": list(ref.data), "format": ref.fmt,
                            "rollout": str(rollout.relative_to(out_dir))})
            write_json(out_dir / "world_results.json", results)
            if stop():
                break
    finally:
        node.shutdown(refs[0], len(results))
    return results


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m diffplan.deploy.world_node", description=__doc__.split("\n")[0])
    p.add_argument("--config", type=Path, help="DeployConfig JSON (default: built-in defaults)")
    p.add_argument("--data", nargs="+", required=True)
    p.add_argument("--format", dest="fmt")
    p.add_argument("--scenario", nargs="+", required=True)
    p.add_argument("--seconds", type=float, default=15.0)
    p.add_argument("-o", "--output", type=Path, required=True)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s world %(levelname)s %(message)s", stream=sys.stderr)
    cfg = DeployConfig.from_json(args.config.read_text(), str(args.config)) if args.config else DeployConfig()
    stopped: list[int] = []
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda s, _f: stopped.append(s))
    refs = [ScenarioRef(sid, tuple(args.data), args.fmt) for sid in args.scenario]
    results = run_world(cfg, refs, args.seconds, args.output, stop=lambda: bool(stopped))
    if stopped:
        log.info("stopped by signal %d after %d of %d scenarios", stopped[0], len(results), len(refs))
        return 128 + stopped[0]
    return 0


if __name__ == "__main__":
    sys.exit(main())
