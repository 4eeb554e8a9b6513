"""The LLM node: the complexity-aware scheduler and the frozen LLM encoder of an LLM run, publishing
semantic features for the planner node.

It hears what the planner node hears (the latched route, ego state, objects and lights, decoded and
validated the same way) and builds the same simulation-entry features as the learned planner for
the newest complete iteration of the current episode. Each such iteration is one step of the
scheduler (``ScheduledSemantics``): the LLM runs only when the schedule says it is due; between
updates nothing is published, and the planner keeps using the last feature (the longest reuse,
29 frames = 2.9 s, is below ``feature_max_age_s``). An update is published as a
``SemanticFeatureMsg`` stamped with the stamp of the ego state it was computed from (so the age the
planner sees is the age of the scene the feature describes), with the world iteration, the reuse
length K of Eq. 8 and the complexity C_t of Eq. 7 (0 for the fixed schedules, which do not compute
it). An iteration that arrives while the LLM is busy is skipped (the newest one is taken next) and
counted. A new episode resets the scheduler (the first iteration always calls the LLM), so a
restarted node picks up at the current iteration.

The node exits when the world announces SHUTDOWN, when a world it heard goes silent for
``world_timeout_s``, when its parent process dies, or on SIGTERM / SIGINT.
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import signal
import sys
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from diffplan.deploy import messages as msg
from diffplan.deploy.config import DeployConfig, ScenarioLibrary
from diffplan.deploy.dds import Bus
from diffplan.deploy.listener import InputAssembler, WorldListener
from diffplan.deploy.world_node import write_json
from diffplan.errors import DiffplanError
from diffplan.planning.interface import PlannerInitialization, PlannerInput

if TYPE_CHECKING:
    from diffplan.features.batch import FeatureConfig
    from diffplan.model.semantics.scheduler import ScheduledSemantics

log = logging.getLogger("diffplan.deploy.llm")


@dataclass
class LlmStats:
    """What the node did. ``updates`` holds one ``[episode, iteration, reuse, complexity, llm_ms]``
    per published feature."""

    episodes: int = 0
    steps: int = 0  #: iterations given to the scheduler
    skipped: int = 0  #: iterations never processed because a newer one had arrived
    calls: int = 0  #: LLM calls (every call is published)
    failures: int = 0  #: iterations whose features or LLM call raised
    feature_ms: list[float] = field(default_factory=list)
    updates: list[list[float]] = field(default_factory=list)
    rejected: Counter[str] = field(default_factory=Counter)

    @property
    def llm_ms(self) -> list[float]:
        return [u[4] for u in self.updates]

    def as_dict(self) -> dict[str, Any]:
        d = {k: v for k, v in self.__dict__.items() if k != "rejected"}
        return {**d, "published": len(self.updates), "rejected": dict(self.rejected), "pid": os.getpid()}


@dataclass(frozen=True)
class LlmSource:
    """The scheduled frozen LLM and the feature config its scene encoder was trained on."""

    semantic: ScheduledSemantics
    features: FeatureConfig
    run: str
    schedule: str


def load_source(run_dir: str, schedule: str, checkpoint: str | None = None, device: str = "cpu") -> LlmSource:
    """The LLM run behind ``schedule``; with a planner ``checkpoint``, checked against that planner
    (F_sem width and feature config), as the in-process learned planner checks it."""
    from diffplan.model.semantics.run import load_run, scheduled_source
    from diffplan.model.semantics.scheduler import ScheduledSemantics, get_schedule

    if checkpoint is not None:
        from diffplan.training.checkpoint import load_weights

        _, cfg = load_weights(Path(checkpoint))
        if cfg.semantic_dim != msg.FEATURE_DIM:
            raise DiffplanError(f"{checkpoint}: the planner takes semantic_dim={cfg.semantic_dim} features; the "
                                f"semantic feature message carries {msg.FEATURE_DIM}")
        semantic = scheduled_source(run_dir, schedule, cfg, device)
        features = cfg.features
    else:
        chosen = get_schedule(schedule)
        run = load_run(run_dir, device)
        if run.encoder.feature_dim != msg.FEATURE_DIM:
            raise DiffplanError(f"{run_dir}: the LLM gives {run.encoder.feature_dim}-d features; the semantic feature "
                                f"message carries {msg.FEATURE_DIM}")
        semantic = ScheduledSemantics(run.encoder.features, chosen)
        features = run.encoder.features_config
    return LlmSource(semantic, features, str(run_dir), schedule)


def _origin(init: PlannerInitialization, inp: PlannerInput) -> np.ndarray:
    """The subject's box centre and heading in the world, as the learned planner computes it."""
    e = inp.ego_now
    centre = e.center(init.vehicle)[0]
    return np.array([centre[0], centre[1], float(e.heading[0])])


class LlmNode:
    log_failures = 5  #: failed iterations logged in full (then every 100th)

    def __init__(self, bus: Bus, source: LlmSource, stop: Callable[[], bool] = lambda: False,
                 library: ScenarioLibrary | None = None, device: str = "cpu") -> None:
        self.bus = bus
        self.cfg = bus.cfg
        self.source = source
        self.stop = stop
        self.library = library or ScenarioLibrary()
        self.device = device
        self.stats = LlmStats()
        self.world = WorldListener(bus)
        self.inputs: InputAssembler = self.world.inputs
        self.feature_out = bus.outbox("semantic_feature", msg.SemanticFeatureMsg)
        self.init: PlannerInitialization | None = None
        self.last_iteration = -1  #: the newest iteration given to the scheduler in this episode

    @property
    def route(self) -> msg.RouteInfo | None:
        """The current episode's route (None before the first)."""
        return self.world.route

    # ------------------------------------------------------------------ messages
    def drain(self) -> None:
        """Take every new message; a new episode resets the scheduler."""
        self.world.drain(self._start_episode)

    def _start_episode(self, info: msg.RouteInfo) -> None:
        self.init, self.last_iteration = None, -1
        self.source.semantic.reset()
        try:
            scenario = self.library.get(info.ref)
        except Exception as exc:  # a scenario this node cannot load fails the episode's features, not the node
            log.error("episode %d (%s): cannot load the scenario: %s", info.episode, info.ref.scenario_id, exc)
            self.stats.failures += 1
            return
        self.init = PlannerInitialization(scenario_id=scenario.id, map=scenario.map, route=info.route,
                                          goal=info.goal, vehicle=info.vehicle)
        self.stats.episodes += 1
        log.info("episode %d (%s): schedule %s", info.episode, info.ref.scenario_id, self.source.schedule)

    # ------------------------------------------------------------------ the scheduler
    def process(self) -> msg.SemanticFeature | None:
        """One scheduler step on the newest complete iteration not processed yet; the feature it
        published, or None (nothing new, or the schedule reused the last feature)."""
        from diffplan.features.batch import collate
        from diffplan.features.builder import features_from_sim
        from diffplan.model.semantics.scheduler import StepContext

        newest = self.inputs.newest()
        if self.init is None or self.route is None or newest is None:
            return None
        inp, ego = newest
        if inp.iteration <= self.last_iteration or ego.meta.age_s() > self.cfg.late_message_s:
            return None
        if self.last_iteration >= 0:
            self.stats.skipped += inp.iteration - self.last_iteration - 1
        self.last_iteration = inp.iteration
        semantic = self.source.semantic
        try:
            t0 = time.perf_counter()
            feats = features_from_sim(self.init, inp, self.source.features)
            batch = collate([feats]).to(self.device)
            self.stats.feature_ms.append((time.perf_counter() - t0) * 1e3)
            ctx = StepContext(inp.iteration, feats, batch, self.init.map, self.init.route, _origin(self.init, inp),
                              inp.traffic_lights)
            step = semantic.step(ctx)
        except Exception as exc:  # one bad step must not take the node down: the planner keeps the last feature
            self.stats.failures += 1
            if self.stats.failures <= self.log_failures or self.stats.failures % 100 == 0:
                log.error("iteration %d: semantic step failed (#%d): %s: %s", inp.iteration, self.stats.failures,
                          type(exc).__name__, exc)
            return None
        self.stats.steps += 1
        rec = step.record
        if not rec.called:
            return None
        self.stats.calls += 1
        complexity = 0.0 if math.isnan(rec.complexity) else rec.complexity  # fixed schedules do not compute C_t
        vec = step.feature.detach().float().cpu().numpy().reshape(-1)
        r = self.route
        meta = self.feature_out.next_meta(ego.meta.stamp_ns)
        self.feature_out.write(msg.encode_semantic_feature(meta, r.episode, r.ref.scenario_id, inp.iteration, vec,
                                                           complexity, rec.reuse))
        self.stats.updates.append([r.episode, inp.iteration, rec.reuse, complexity, rec.llm_ms])
        return msg.SemanticFeature(meta, r.episode, r.ref.scenario_id, inp.iteration, complexity, rec.reuse,
                                   vec.astype(np.float32))

    def run(self, on_stats: Callable[[LlmStats], None] | None = None, stats_every_s: float = 1.0) -> LlmStats:
        """Process iterations as they come until SHUTDOWN, a silent world, a dead parent or ``stop()``."""
        last_stats = time.monotonic()
        while (why := self.world.exit_reason(self.stop)) is None:
            self.drain()
            published = self.process()
            if published is None:
                self.bus.wait(0.05)
            now = time.monotonic()
            if on_stats and (published is not None or now - last_stats > stats_every_s):
                self._collect_rejections()
                on_stats(self.stats)
                last_stats = now
        log.info("LLM node exits (%s): %d steps, %d LLM calls, %d skipped iterations", why, self.stats.steps,
                 self.stats.calls, self.stats.skipped)
        self._collect_rejections()
        if on_stats:
            on_stats(self.stats)
        return self.stats

    def _collect_rejections(self) -> None:
        self.stats.rejected = self.world.rejected()


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m diffplan.deploy.llm_node", description=__doc__.split("\n")[0])
    p.add_argument("--config", type=Path, help="DeployConfig JSON (default: built-in defaults)")
    p.add_argument("--llm", required=True, help="LLM run directory (`diffplan llm train`)")
    p.add_argument("--schedule", default="adaptive", help="LLM schedule (default: the complexity-aware one)")
    p.add_argument("--checkpoint", default=None, help="the planner's checkpoint, to check the run against it")
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=1, help="torch intra-op threads (0: the process setting)")
    p.add_argument("--stats", help="write the node's statistics here (JSON; '{pid}' becomes the process id)")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s llm %(levelname)s %(message)s", stream=sys.stderr)
    cfg = DeployConfig.from_json(args.config.read_text(), str(args.config)) if args.config else DeployConfig()
    def stop_now(_sig: int, _frame: object) -> None:  # while starting up there is nothing to finish
        raise SystemExit(0)

    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, stop_now)
    import torch

    if args.threads > 0:
        torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)  # subnormal activations make CPU kernels several times slower
    t0 = time.perf_counter()
    try:
        source = load_source(args.llm, args.schedule, args.checkpoint, args.device)
    except DiffplanError as exc:
        log.error("cannot start: %s", exc)
        return 2
    log.info("LLM run %s (schedule %s) ready in %.1f s", args.llm, args.schedule, time.perf_counter() - t0)
    stopped: list[int] = []
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda s, _f: stopped.append(s))
    node = LlmNode(Bus(cfg), source, stop=lambda: bool(stopped), device=args.device)
    stats_path = Path(args.stats.replace("{pid}", str(os.getpid()))) if args.stats else None
    node.run(on_stats=(lambda s: write_json(stats_path, s.as_dict())) if stats_path is not None else None)
    for sig in (signal.SIGTERM, signal.SIGINT):  # done: a signal now would only cut short the interpreter's
        signal.signal(sig, signal.SIG_IGN)  # teardown (torch's takes seconds) and turn a clean exit into a kill
    return 0


if __name__ == "__main__":
    sys.exit(main())
