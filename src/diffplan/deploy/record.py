"""Recording SIL episodes as MCAP (``diffplan sil --record run.mcap``): one file per episode,
``run-000.mcap``, ``run-001.mcap``, ... (the episode index, as in ``world/rollouts/000.npz``), each
starting at t = 0, written with :class:`~diffplan.viz.mcap_record.McapRecorder` after the run.

What comes from where:

- ``/map``, ``/ego/*``, ``/tf``, ``/agents``, ``/traffic_lights``: the episode's rollout as the world
  saved it (the SimulationLog it is scored on), one message per simulated step k at k * 0.1 s;
  the lights are the scenario's at that step, as the world published them.
- ``/planner/plan`` and ``/planner/timing`` (``compute_ms``, ``age_s`` on arrival): every
  trajectory the planner node published for the episode, heard by a DDS tap in the SIL process
  (:class:`RecordTap`), at the time of the world iteration it was planned from. The world may
  have dropped some (late, out of order); a plan's candidates do not travel over DDS.
- ``/llm/feature`` (``call`` = the episode's n-th feature update, ``iteration``, ``norm`` of the
  feature vector, ``age_s`` = arrival wall time minus the stamp of the ego state it was computed
  from, ``llm_ms`` from the LLM node's stats) and ``/scheduler/complexity`` (``complexity`` C_t,
  0 for the fixed schedules, and the chosen reuse interval K as ``reuse_frames`` and
  ``reuse_s``): every semantic feature the LLM node published, heard by the same tap; the
  message carries C_t and K, so no node changes for this. Without an LLM node these topics are
  absent.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from diffplan.deploy.config import DeployConfig
from diffplan.errors import DiffplanError
from diffplan.scenario.datatypes import DT
from diffplan.sim.datatypes import SimulationLog

TOPIC_TIMING = "/planner/timing"


@dataclass(frozen=True, eq=False)
class HeardPlan:
    """A trajectory on the wire: rear-axle poses (K, 3) planned from world ``iteration``."""

    episode: int
    iteration: int
    compute_s: float
    age_s: float  #: arrival wall time minus the stamp of the ego state it was planned from
    poses: NDArray[np.float64]


@dataclass(frozen=True)
class HeardFeature:
    """A semantic feature update on the wire (its vector reduced to its norm)."""

    episode: int
    iteration: int
    complexity: float
    reuse_frames: int
    norm: float
    age_s: float


def episode_path(base: Path, episode: int) -> Path:
    """``run.mcap`` -> ``run-003.mcap`` for episode 3."""
    return base.with_name(f"{base.stem}-{episode:03d}{base.suffix}")


def check_record_path(path: Path) -> None:
    """Fail before any process starts: a name that is not ``*.mcap``, a folder, or no MCAP writer."""
    if path.suffix != ".mcap":
        raise DiffplanError(f"--record {path}: the name must end in .mcap (episodes go to "
                            f"{episode_path(path.with_suffix('.mcap'), 0).name}, ...)")
    if path.is_dir():
        raise DiffplanError(f"--record {path}: is a folder; give a file name such as {path / 'run.mcap'}")
    try:
        import diffplan.viz.mcap_record  # noqa: F401  (imports foxglove)
    except ImportError as exc:
        raise DiffplanError(f"--record needs the Foxglove SDK ({exc}): pip install 'diffplan[record]'") from None


@dataclass
class RecordTap:
    """Hears trajectories and semantic features during a run (a DDS participant in the SIL process,
    started before the nodes so that it matches before they publish)."""

    cfg: DeployConfig
    plans: list[HeardPlan] = field(default_factory=list)
    features: list[HeardFeature] = field(default_factory=list)
    error: str = ""
    _stop: threading.Event = field(default_factory=threading.Event)
    _thread: threading.Thread | None = None

    def start(self) -> None:
        from diffplan.deploy import messages as msg
        from diffplan.deploy.dds import Bus

        bus = Bus(self.cfg)
        plans = bus.inbox("trajectory", msg.TrajectoryMsg, msg.decode_trajectory, admit=False)
        features = bus.inbox("semantic_feature", msg.SemanticFeatureMsg, msg.decode_semantic_feature, admit=False)

        def listen() -> None:
            try:
                while not self._stop.is_set():
                    bus.wait(0.05)
                    now = time.time_ns()
                    for p in plans.poll():
                        self.plans.append(HeardPlan(p.episode, p.input_iteration, p.compute_s, p.meta.age_s(now),
                                                    np.asarray(p.trajectory.poses, dtype=np.float64)))
                    for f in features.poll():
                        self.features.append(HeardFeature(f.episode, f.iteration, f.complexity, f.reuse_frames,
                                                          float(np.linalg.norm(f.feature)), f.meta.age_s(now)))
            except Exception as exc:  # the recording loses the rest; the run itself goes on
                self.error = f"{type(exc).__name__}: {exc}"

        self._thread = threading.Thread(target=listen, name="sil-record", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)


def llm_times(llm_stats: Sequence[Mapping[str, Any]]) -> dict[tuple[int, int], float]:
    """LLM call time (ms) by (episode, iteration), from the LLM node's ``updates`` rows."""
    return {(int(u[0]), int(u[1])): float(u[4]) for s in llm_stats for u in s.get("updates", [])}


def episode_series(episode: int, last_iteration: int, plans: Sequence[HeardPlan], features: Sequence[HeardFeature],
                   llm_ms: Mapping[tuple[int, int], float]) -> list[tuple[float, str, dict[str, float]]]:
    """The time series of one episode (see the module docstring), iterations 0..``last_iteration``."""
    from diffplan.viz.mcap_record import llm_update_series

    out: list[tuple[float, str, dict[str, float]]] = [
        (p.iteration * DT, TOPIC_TIMING, {"compute_ms": p.compute_s * 1e3, "age_s": p.age_s})
        for p in plans if p.episode == episode and p.iteration <= last_iteration]
    mine = [f for f in features if f.episode == episode and f.iteration <= last_iteration]
    for call, f in enumerate(mine, 1):
        t = f.iteration * DT
        out.extend((t, topic, values) for topic, values in llm_update_series(
            call, f.iteration, f.norm, f.age_s, llm_ms.get((episode, f.iteration), math.nan), f.complexity,
            f.reuse_frames))
    return out


def record_episode(path: Path, episode: int, sim_log: SimulationLog, tap: RecordTap,
                   llm_ms: Mapping[tuple[int, int], float], metadata: Mapping[str, str]) -> Path:
    """Write one episode's file (atomically); returns its path."""
    from diffplan.viz.mcap_record import McapRecorder, record_log

    last = sim_log.num_steps - 1
    plans = [(p.iteration * DT, p.poses, None) for p in tap.plans if p.episode == episode and p.iteration <= last]
    meta = {**metadata, "episode": str(episode), "scenario_id": sim_log.scenario.id, "mode": sim_log.mode}
    with McapRecorder(path, meta) as rec:
        record_log(rec, sim_log, plans, episode_series(episode, last, tap.plans, tap.features, llm_ms))
    return path
