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
import gc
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
from diffplan.deploy.dds import Bus
from diffplan.deploy.listener import InputAssembler, WorldListener
from diffplan.deploy.world_node import write_json
from diffplan.errors import DiffplanError
from diffplan.evaluation.planners import PlannerSpec, build_planner, parse_options
from diffplan.planning.interface import Planner, PlannerInitialization
from diffplan.scenario.datatypes import Scenario
from diffplan.sim.simulator import SimConfig, SimWorld, history_input

log = logging.getLogger("diffplan.deploy.planner")


@runtime_checkable
class SemanticFeatureConsumer(Protocol):
    """A planner that uses the LLM node's semantic feature (``LearnedPlanner.set_semantic_feature``)."""

    def set_semantic_feature(self, feature: NDArray[np.float32] | None, age_s: float | None) -> None: ...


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


def warm_up(planner: Planner, scenario: Scenario, init: PlannerInitialization) -> None:
    """Plan once from the scenario's state at t = 0 (the world's first state) and initialise the
    planner again, so that its first call in this process (torch's lazy set-up, first allocations)
    is not an episode's first plan."""
    world = SimWorld(scenario, SimConfig(mode="reactive"))
    state = world.initial_state()
    planner.compute_trajectory(history_input(world, [state], [world.observe(state)]))
    planner.initialize(init)


class PlannerNode:
    def __init__(self, bus: Bus, spec: PlannerSpec, stop: Callable[[], bool] = lambda: False,
                 library: ScenarioLibrary | None = None) -> None:
        self.bus = bus
        self.cfg = bus.cfg
        self.spec = spec
        self.stop = stop
        self.library = library or ScenarioLibrary()
        self.stats = PlannerStats()
        self.world = WorldListener(bus)
        self.inputs: InputAssembler = self.world.inputs
        self.feature_in = bus.inbox("semantic_feature", msg.SemanticFeatureMsg, msg.decode_semantic_feature,
                                    max_age_s=self.cfg.feature_max_age_s)
        self.trajectory_out = bus.outbox("trajectory", msg.TrajectoryMsg)
        self.status_out = bus.outbox("planner_status", msg.PlannerStatusMsg)
        self.planner: Planner | None = None
        self.feature: msg.SemanticFeature | None = None
        self._reinitialised = False

    @property
    def route(self) -> msg.RouteInfo | None:
        """The current episode's route (None before the first)."""
        return self.world.route

    # ------------------------------------------------------------------ messages
    def _status(self, state: msg.PlannerState, detail: str = "") -> None:
        r = self.route
        episode, sid = (r.episode, r.ref.scenario_id) if r else (0, "")
        self.status_out.write(msg.encode_planner_status(self.status_out.next_meta(), episode, sid, state, detail))

    def drain(self) -> None:
        """Take every new message; a new episode (re)initialises the planner."""
        self.world.drain(self._start_episode)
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
        self.planner, self.feature = None, None
        self._reinitialised = True
        self._status(msg.PlannerState.INITIALIZING)
        try:
            scenario = self.library.get(info.ref)
            planner = build_planner(self.spec, scenario)
            init = PlannerInitialization(scenario_id=scenario.id, map=scenario.map, route=info.route, goal=info.goal,
                                         vehicle=info.vehicle)
            planner.initialize(init)
            if self.cfg.planner_warmup:
                warm_up(planner, scenario, init)
        except Exception as exc:  # a bad scenario or planner fails this episode, not the node
            log.error("episode %d (%s): planner initialisation failed: %s", info.episode, info.ref.scenario_id, exc)
            self.stats.failures += 1
            self._status(msg.PlannerState.FAILED, f"initialisation failed: {type(exc).__name__}: {exc}")
            return
        self.planner = planner
        # what the episode keeps (the model, the scenario and its map) is collected around once here and
        # moved out of the collector's reach, so that a full collection does not walk it mid-episode;
        # the last episode's is let back in first, so that its garbage cycles are freed
        gc.unfreeze()
        gc.collect()
        gc.freeze()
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

    def run(self, on_stats: Callable[[PlannerStats], None] | None = None, stats_every_s: float = 2.0) -> PlannerStats:
        """The 5 Hz loop until SHUTDOWN, a silent world, a dead parent or ``stop()``."""
        period = 1.0 / self.cfg.planner_hz
        next_due = time.monotonic()
        last_stats = next_due
        while (why := self.world.exit_reason(self.stop)) is None:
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
        log.info("planner node exits (%s): %d plans, %d deadline misses", why, self.stats.plans,
                 self.stats.deadline_misses)
        if self.planner is not None:
            self.planner.close()
        self._collect_rejections()
        if on_stats:
            on_stats(self.stats)
        return self.stats

    def _collect_rejections(self) -> None:
        self.stats.rejected = self.world.rejected(self.feature_in)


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
