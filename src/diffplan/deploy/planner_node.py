"""The planner node: any planner by name on a 5 Hz wall-clock timer.

It follows the world's latched route: for each new episode it loads the scenario by reference
(the map stays local), builds the planner with ``build_planner`` and initialises it. On every tick
it plans from the newest iteration for which ego state, objects and lights have all arrived
(older or other-episode frames are dropped), and publishes the trajectory stamped with that ego
state's stamp and its own compute time. A deadline miss is a compute longer than
``planner_deadline_s`` or a tick skipped because a compute overran the next one.

Semantic features (the LLM node's topic): the newest valid feature of the episode is kept with its
age; a planner that has ``set_semantic_feature`` receives it before each compute, or None when
there is none or it is older than ``feature_max_age_s``. Planners without the hook ignore it, and
the node runs the same without an LLM node.

The node exits when the world announces SHUTDOWN, when a world it heard goes silent for
``world_timeout_s``, when its parent process dies, or on SIGTERM / SIGINT.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from diffplan.deploy import messages as msg
from diffplan.deploy.config import DeployConfig, ScenarioLibrary
from diffplan.deploy.dds import LATCHED_QOS, Bus, Inbox
from diffplan.deploy.world_node import write_json
from diffplan.errors import DiffplanError
from diffplan.evaluation.planners import PlannerSpec, build_planner, parse_options
from diffplan.planning.interface import Planner, PlannerInitialization, PlannerInput

log = logging.getLogger("diffplan.deploy.planner")


@runtime_checkable
class SemanticFeatureConsumer(Protocol):
    """A planner that uses the LLM node's semantic feature (``LearnedPlanner.set_semantic_feature``)."""

    def set_semantic_feature(self, feature: NDArray[np.float32] | None, age_s: float | None) -> None: ...


class InputAssembler:
    """Pairs the ego state, objects and lights of one iteration of the current episode."""

    keep = 8  #: iterations kept per stream while waiting for the other two

    def __init__(self) -> None:
        self.episode = -1
        self._frames: dict[str, dict[int, Any]] = {"ego": {}, "objects": {}, "lights": {}}

    def reset(self, episode: int) -> None:
        self.episode = episode
        for d in self._frames.values():
            d.clear()

    def add(self, kind: str, frame: msg.EgoFrame | msg.ObjectsFrame | msg.LightsFrame,
            topic: str) -> msg.MessageRejected | None:
        """Keep a frame, or say why it is dropped (other episode, or older than one already held)."""
        frames = self._frames[kind]
        if frame.episode != self.episode:
            return msg.MessageRejected(topic, "episode", frame.episode, f"the current episode is {self.episode}",
                                       msg.Reason.OTHER_EPISODE)
        if frames and frame.iteration < max(frames):
            return msg.MessageRejected(topic, "iteration", frame.iteration,
                                       f"older than iteration {max(frames)} already received",
                                       msg.Reason.OUT_OF_ORDER)
        frames[frame.iteration] = frame  # the same iteration again (the world waiting at t = 0) replaces it
        while len(frames) > self.keep:
            frames.pop(min(frames))
        return None

    def newest(self) -> tuple[PlannerInput, msg.EgoFrame] | None:
        """The planner input of the newest complete iteration, with its ego frame."""
        common = set(self._frames["ego"]) & set(self._frames["objects"]) & set(self._frames["lights"])
        if not common:
            return None
        k = max(common)
        ego: msg.EgoFrame = self._frames["ego"][k]
        inp = PlannerInput(iteration=k, time_s=ego.time_s, ego_history=ego.ego,
                           agents=self._frames["objects"][k].agents, traffic_lights=self._frames["lights"][k].lights)
        return inp, ego


@dataclass
class PlannerStats:
    ticks: int = 0
    plans: int = 0
    deadline_overruns: int = 0  #: computes longer than the deadline
    skipped_ticks: int = 0
    failures: int = 0
    episodes: int = 0
    feature_updates: int = 0
    ticks_with_feature: int = 0
    compute_ms: list[float] = field(default_factory=list)
    init_s: list[float] = field(default_factory=list)
    rejected: Counter[str] = field(default_factory=Counter)

    @property
    def deadline_misses(self) -> int:
        return self.deadline_overruns + self.skipped_ticks

    def as_dict(self) -> dict[str, Any]:
        d = {k: v for k, v in self.__dict__.items() if k != "rejected"}
        return {**d, "deadline_misses": self.deadline_misses, "rejected": dict(self.rejected), "pid": os.getpid()}


class PlannerNode:
    def __init__(self, bus: Bus, spec: PlannerSpec, stop: Callable[[], bool] = lambda: False,
                 library: ScenarioLibrary | None = None) -> None:
        self.bus = bus
        self.cfg = bus.cfg
        self.spec = spec
        self.stop = stop
        self.library = library or ScenarioLibrary()
        self.stats = PlannerStats()
        late = self.cfg.late_message_s
        self.route_in = bus.inbox("route", msg.RouteMsg, msg.decode_route, qos=LATCHED_QOS)
        self.world_in: dict[str, Inbox[Any]] = {
            "ego": bus.inbox("ego_state", msg.EgoStateMsg, msg.decode_ego_state, max_age_s=late),
            "objects": bus.inbox("objects", msg.ObjectsMsg, msg.decode_objects, max_age_s=late),
            "lights": bus.inbox("traffic_lights", msg.TrafficLightsMsg, msg.decode_traffic_lights, max_age_s=late),
        }
        self.feature_in = bus.inbox("semantic_feature", msg.SemanticFeatureMsg, msg.decode_semantic_feature,
                                    max_age_s=self.cfg.feature_max_age_s)
        self.trajectory_out = bus.outbox("trajectory", msg.TrajectoryMsg)
        self.status_out = bus.outbox("planner_status", msg.PlannerStatusMsg)
        self.inputs = InputAssembler()
        self.planner: Planner | None = None
        self.route: msg.RouteInfo | None = None
        self.feature: msg.SemanticFeature | None = None
        self.shutdown = False
        self._heard_ns: int | None = None
        self._reinitialised = False

    # ------------------------------------------------------------------ messages
    def _status(self, state: msg.PlannerState, detail: str = "") -> None:
        r = self.route
        episode, sid = (r.episode, r.ref.scenario_id) if r else (0, "")
        self.status_out.write(msg.encode_planner_status(self.status_out.next_meta(), episode, sid, state, detail))

    def drain(self) -> None:
        """Take every new message; a new episode (re)initialises the planner."""
        for info in self.route_in.poll():
            self._heard_ns = time.time_ns()
            if info.status == msg.RouteStatus.SHUTDOWN:
                self.shutdown = True
            elif self.route is None or info.episode != self.route.episode:
                self._start_episode(info)
        for kind, inbox in self.world_in.items():
            for frame in inbox.poll():
                self._heard_ns = time.time_ns()
                why = self.inputs.add(kind, frame, inbox.topic)
                if why is not None:
                    inbox.reject(why)
        for feat in self.feature_in.poll():
            if self.route is None or feat.episode != self.route.episode:
                self.feature_in.reject(msg.MessageRejected(self.feature_in.topic, "episode", feat.episode,
                                                           "not the current episode", msg.Reason.OTHER_EPISODE))
            elif self.feature is None or feat.iteration >= self.feature.iteration:
                self.feature = feat
                self.stats.feature_updates += 1

    def _start_episode(self, info: msg.RouteInfo) -> None:
        t0 = time.perf_counter()
        if self.planner is not None:
            self.planner.close()
        self.planner, self.route, self.feature = None, info, None
        self.inputs.reset(info.episode)
        self._reinitialised = True
        self._status(msg.PlannerState.INITIALIZING)
        try:
            scenario = self.library.get(info.ref)
            planner = build_planner(self.spec, scenario)
            planner.initialize(PlannerInitialization(scenario_id=scenario.id, map=scenario.map, route=info.route,
                                                     goal=info.goal, vehicle=info.vehicle))
        except Exception as exc:  # a bad scenario or planner fails this episode, not the node
            log.error("episode %d (%s): planner initialisation failed: %s", info.episode, info.ref.scenario_id, exc)
            self.stats.failures += 1
            self._status(msg.PlannerState.FAILED, f"initialisation failed: {type(exc).__name__}: {exc}")
            return
        self.planner = planner
        self.stats.episodes += 1
        self.stats.init_s.append(time.perf_counter() - t0)
        self._status(msg.PlannerState.READY)
        log.info("episode %d (%s): %s ready in %.2f s", info.episode, info.ref.scenario_id, self.spec.name,
                 time.perf_counter() - t0)

    # ------------------------------------------------------------------ planning
    def _feature_now(self) -> tuple[NDArray[np.float32] | None, float | None]:
        if self.feature is None:
            return None, None
        age = self.feature.meta.age_s()
        if age > self.cfg.feature_max_age_s:
            return None, age
        return self.feature.feature, age

    def tick(self) -> bool:
        """Plan once from the newest complete input; True if a trajectory was published."""
        self.stats.ticks += 1
        newest = self.inputs.newest()
        if self.planner is None or self.route is None or newest is None:
            return False
        inp, ego = newest
        if ego.meta.age_s() > self.cfg.late_message_s:  # the world has stalled: nothing current to plan on
            return False
        feature, age = self._feature_now()
        if isinstance(self.planner, SemanticFeatureConsumer):
            self.planner.set_semantic_feature(feature, age)
        self.stats.ticks_with_feature += feature is not None
        t0 = time.perf_counter()
        try:
            traj = self.planner.compute_trajectory(inp).validate()
        except Exception as exc:  # reported to the world, which ends the episode as a planner failure
            log.error("planner failed at t=%.1f s: %s: %s", inp.time_s, type(exc).__name__, exc)
            self.stats.failures += 1
            self._status(msg.PlannerState.FAILED, f"planner raised {type(exc).__name__} at t={inp.time_s:.1f} s: {exc}")
            self.planner = None
            return False
        compute = time.perf_counter() - t0
        self.stats.plans += 1
        self.stats.compute_ms.append(compute * 1e3)
        self.stats.deadline_overruns += compute > self.cfg.planner_deadline_s
        r = self.route
        self.trajectory_out.write(msg.encode_trajectory(self.trajectory_out.next_meta(ego.meta.stamp_ns), r.episode,
                                                        r.ref.scenario_id, inp.iteration, compute, self.spec.name,
                                                        traj))
        return True

    def _world_gone(self) -> bool:
        return self._heard_ns is not None and (time.time_ns() - self._heard_ns) / 1e9 > self.cfg.world_timeout_s

    def run(self, on_stats: Callable[[PlannerStats], None] | None = None, stats_every_s: float = 2.0) -> PlannerStats:
        """The 5 Hz loop until SHUTDOWN, a silent world, a dead parent or ``stop()``."""
        period = 1.0 / self.cfg.planner_hz
        parent = os.getppid()
        next_due = time.monotonic()
        last_stats = next_due
        while not (self.shutdown or self.stop() or self._world_gone() or os.getppid() != parent):
            self.drain()
            if self._reinitialised:  # initialisation time is neither a deadline miss nor skipped ticks
                self._reinitialised = False
                next_due = time.monotonic()
            now = time.monotonic()
            if now < next_due:
                self.bus.wait(min(next_due - now, 0.05))
                continue
            planned = self.tick()
            end = time.monotonic()
            next_due += period
            if planned and end > next_due:  # the compute ran past the next tick: run that one now, count the rest
                passed = int((end - next_due) // period)
                self.stats.skipped_ticks += passed
                next_due += passed * period
            elif end > next_due:
                next_due = end  # an idle tick that ran late has no deadline to miss
            if on_stats and end - last_stats > stats_every_s:
                self._collect_rejections()
                on_stats(self.stats)
                last_stats = end
        why = ("SHUTDOWN from the world" if self.shutdown else "stop requested" if self.stop()
               else "world silent" if self._world_gone() else "parent process gone")
        log.info("planner node exits (%s): %d plans, %d deadline misses", why, self.stats.plans,
                 self.stats.deadline_misses)
        if self.planner is not None:
            self.planner.close()
        self._collect_rejections()
        if on_stats:
            on_stats(self.stats)
        return self.stats

    def _collect_rejections(self) -> None:
        total: Counter[str] = Counter()
        inboxes: list[Inbox[Any]] = [self.route_in, self.feature_in, *self.world_in.values()]
        for inbox in inboxes:
            total += inbox.rejected
        self.stats.rejected = total


def _node_options(pairs: list[str]) -> tuple[tuple[str, str], ...]:
    try:
        return parse_options(pairs)
    except DiffplanError as exc:  # a bad command line ends the node process with the reason
        raise SystemExit(str(exc)) from None


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m diffplan.deploy.planner_node", description=__doc__.split("\n")[0])
    p.add_argument("--config", type=Path, help="DeployConfig JSON (default: built-in defaults)")
    p.add_argument("--planner", required=True)
    p.add_argument("--checkpoint", default=None)
    p.add_argument("--option", action="append", default=[], help="planner option KEY=VALUE (repeatable)")
    p.add_argument("--stats", help="write the node's statistics here (JSON; '{pid}' becomes the process id)")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s planner %(levelname)s %(message)s",
                        stream=sys.stderr)
    cfg = DeployConfig.from_json(args.config.read_text(), str(args.config)) if args.config else DeployConfig()
    stopped: list[int] = []
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda s, _f: stopped.append(s))
    node = PlannerNode(Bus(cfg), PlannerSpec(args.planner, args.checkpoint, _node_options(args.option)),
                       stop=lambda: bool(stopped))
    stats_path = Path(args.stats.replace("{pid}", str(os.getpid()))) if args.stats else None
    node.run(on_stats=(lambda s: write_json(stats_path, s.as_dict())) if stats_path is not None else None)
    return 0


if __name__ == "__main__":
    sys.exit(main())
