"""Many SUMO recordings in one go, resumable and in parallel, and the fixed train/test benchmarks.

A corpus is a list of jobs (network, traffic seed, minutes, warm-up); each job is one recording
``<network>_s<seed>`` written by :func:`diffplan.scenario.sumo_gen.generate`, in a process of its
own when ``workers > 1`` (libsumo runs one simulation per process). A job whose folder already holds
a complete recording with the same parameters is skipped, so an interrupted run resumes.

The train/test rule: **traffic seeds and generated-network layouts from** :data:`TEST_BASE`
**(1000) on are reserved for testing.** A recording is a test recording when its traffic seed is
>= 1000 or its network is a generated layout ``<family>-<k>`` with k >= 1000 (a map no training
data has seen); everything else is training data. Nothing trained may use a test recording: the
demo's embedded default (``commands/demo.py``: cross and ingolstadt, seeds 0 and 1) and the
:data:`TRAIN` benchmark lie below the line, :data:`TEST` above it, and the tests check all three.

:data:`TEST` holds held-out traffic on every shipped network and held-out maps of each generated
family (1 and 2 lanes, 50 and 60 km/h): 8 networks x 2 seeds x 1 minute. Measured with SUMO 1.28
on 2 shared cores: it generates in 17-30 s, and extraction cuts it into 4845 closed-loop scenarios
(1041 distinct ego tracks), 305 to 1344 per network, so the overall and every per-network score
rest on well over 200 scenarios; every type has at least 89 but ``merging`` (2: these urban
networks have no ramps or lane drops), and ``evaluate --max-scenarios 500`` (round robin over
types) takes about 55 of each of the others. One minute per
recording, not less: a vehicle waiting at a red light needs the 17 s window to fit in its track,
and half-minute logs lose most ``stationary_at_red_light`` and ``starting_from_standstill`` cases.
"""

from __future__ import annotations

import json
import multiprocessing
import re
import time
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from diffplan.errors import DataError, DiffplanError
from diffplan.scenario import sumo_gen
from diffplan.scenario.sumo_networks import FAMILIES, generated_network, is_generated, netgenerate_command

TEST_BASE = 1000
_MAX_SEED = 2**31
_RANGE = re.compile(r"^(\d+)-(\d+)$")


@dataclass(frozen=True)
class Job:
    """One recording to generate."""

    network: str  #: canonical name (``grid-0``, never ``grid``)
    seed: int
    minutes: float
    warmup_s: float = 60.0

    @property
    def name(self) -> str:
        return f"{self.network}_s{self.seed}"


@dataclass(frozen=True)
class Benchmark:
    """A fixed set of recordings: every seed on every network, all of the same length."""

    name: str
    description: str
    networks: tuple[str, ...]
    seeds: tuple[int, ...]
    minutes: float
    warmup_s: float = 60.0

    def jobs(self) -> list[Job]:
        return make_jobs(self.networks, self.seeds, self.minutes, self.warmup_s)


#: spelt out rather than taken from sumo_gen.NETWORKS: a network registered later must not change a benchmark
_SHIPPED = ("ingolstadt", "braunschweig", "cross", "square")
TEST = Benchmark(
    "test", "held-out SUMO test set: unseen traffic on the shipped networks, unseen generated maps",
    networks=(*_SHIPPED, "grid-1001", "spider-1002", "random-1000", "random-1003"),
    seeds=(TEST_BASE, TEST_BASE + 1), minutes=1.0)
TRAIN = Benchmark(
    "train", "SUMO training set: shipped networks and generated layouts 0-9 of each family, seeds 0-3",
    networks=(*_SHIPPED, *(f"{f}-{k}" for f in FAMILIES for k in range(10))),
    seeds=tuple(range(4)), minutes=2.0)
BENCHMARKS = {b.name: b for b in (TRAIN, TEST)}


def split_of(network: str, seed: int) -> str:
    """``"test"`` or ``"train"`` by the rule in the module docstring."""
    network = sumo_gen.canonical_network(network)
    held_out_map = is_generated(network) and generated_network(network).layout >= TEST_BASE
    return "test" if seed >= TEST_BASE or held_out_map else "train"


def parse_seeds(tokens: Iterable[str | int]) -> tuple[int, ...]:
    """Seeds from ``3``, ``0-49`` (inclusive) or ``0,1,2`` tokens, in order, without repeats."""
    seeds: list[int] = []
    for token in tokens:
        for part in str(token).split(","):
            part = part.strip()
            m = _RANGE.match(part)
            if m:
                lo, hi = int(m[1]), int(m[2])
                if hi < lo:
                    raise DataError("-", "--seeds", part, "a range A-B needs A <= B")
                new = range(lo, hi + 1)
            elif part.isdigit():
                new = range(int(part), int(part) + 1)
            else:
                raise DataError("-", "--seeds", part, "give non-negative integers or inclusive ranges like 0-49")
            if new.stop > _MAX_SEED:
                raise DataError("-", "--seeds", part, "seeds must be below 2**31")
            seeds += [s for s in new if s not in seeds]
    if not seeds:
        raise DataError("-", "--seeds", list(tokens), "no seed given")
    return tuple(seeds)


def parse_networks(tokens: Iterable[str]) -> tuple[str, ...]:
    """Canonical network names; ``all`` stands for every shipped network and layout 0 of each family."""
    names: list[str] = []
    for token in tokens:
        for part in str(token).split(","):
            part = part.strip()
            expanded = [*sumo_gen.NETWORKS, *(f"{f}-0" for f in FAMILIES)] if part == "all" else [part]
            names += [n for n in map(sumo_gen.canonical_network, expanded) if n not in names]
    if not names:
        raise DataError("-", "--network", list(tokens), "no network given")
    return tuple(names)


def make_jobs(networks: Sequence[str], seeds: Sequence[int], minutes: float, warmup_s: float = 60.0) -> list[Job]:
    """Every (network, seed) pair, networks outermost; arguments are checked before anything runs."""
    jobs = [Job(sumo_gen.canonical_network(n), int(s), float(minutes), float(warmup_s))
            for n in networks for s in seeds]
    for job in jobs:
        sumo_gen.check_args(job.network, job.minutes, job.seed, job.warmup_s)
    return jobs


def _expected(job: Job) -> dict[str, Any]:
    """The generation.json entries that must match for a recording to stand for ``job``: its
    arguments, the SUMO version, the demand and, for a generated network, the netgenerate command."""
    import libsumo

    spec = sumo_gen.network_spec(job.network)
    out = {"network": job.network, "seed": job.seed, "minutes": job.minutes, "warmup_s": job.warmup_s,
           "step_length_s": sumo_gen.DT, "sumo_version": libsumo.getVersion()[1],
           "vehicles_per_hour": spec.vehicles_per_hour}
    if spec.generated is not None:
        out["netgenerate_command"] = netgenerate_command(spec.generated, sumo_gen.GENERATED_NET)
    return out


def read_info(folder: Path) -> dict[str, Any] | None:
    """The recording's generation.json, or None when the folder is no complete recording."""
    try:
        info = json.loads((folder / "generation.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return info if isinstance(info, dict) and (folder / "sumo_log.npz").is_file() else None


def is_complete(folder: Path, job: Job) -> bool:
    """Whether ``folder`` holds a finished recording generated with ``job``'s parameters."""
    info = read_info(folder)
    if info is None:
        return False
    netgen = info.get("netgenerate")
    if isinstance(netgen, dict):
        info = {**info, "netgenerate_command": netgen.get("command")}
    return all(info.get(k) == v for k, v in _expected(job).items())


@dataclass(frozen=True)
class Outcome:
    """What became of one job: its folder and record, whether it was already there, or its error."""

    job: Job
    path: Path
    info: dict[str, Any]
    skipped: bool
    wall_s: float
    error: str | None = None


def _attempt(job: Job, out_dir: Path) -> Outcome:
    """Generate one job (in whichever process runs this); a failure becomes the outcome's error."""
    t0 = time.perf_counter()
    try:
        path = sumo_gen.generate(job.network, out_dir, minutes=job.minutes, seed=job.seed, warmup_s=job.warmup_s)
    except Exception as exc:  # one failed recording must not lose the others: it is reported at the end
        return _failed(job, out_dir, exc)
    return Outcome(job, path, read_info(path) or {}, False, time.perf_counter() - t0)


def _failed(job: Job, out_dir: Path, exc: BaseException) -> Outcome:
    return Outcome(job, out_dir / job.name, {}, False, 0.0, f"{type(exc).__name__}: {exc}")


def run_jobs(jobs: Sequence[Job], out_dir: Path, workers: int = 1,
             on_done: Callable[[Outcome], None] | None = None) -> list[Outcome]:
    """Generate every job not already complete under ``out_dir``, ``workers`` at a time.

    Each outcome goes to ``on_done`` as it arrives; the list comes back in job order. A job that
    fails leaves nothing behind and is reported as an outcome with ``error`` set.
    """
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise DataError("-", "--workers", workers, "must be an integer of at least 1")
    out_dir = Path(out_dir)
    done: dict[Job, Outcome] = {}

    def finish(outcome: Outcome) -> None:
        done[outcome.job] = outcome
        if on_done is not None:
            on_done(outcome)

    todo = []
    for job in jobs:
        if is_complete(out_dir / job.name, job):
            finish(Outcome(job, out_dir / job.name, read_info(out_dir / job.name) or {}, True, 0.0))
        else:
            todo.append(job)
    if workers == 1:
        for job in todo:
            finish(_attempt(job, out_dir))
    elif todo:
        # spawn, not fork: the parent may run threads (a progress bar) that a fork would copy mid-lock
        ctx = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(max_workers=min(workers, len(todo)), mp_context=ctx) as pool:
            pending: dict[Future[Outcome], Job] = {pool.submit(_attempt, job, out_dir): job for job in todo}
            while pending:
                ready, _ = wait(pending, return_when=FIRST_COMPLETED)
                for fut in ready:
                    job = pending.pop(fut)
                    try:
                        finish(fut.result())
                    except Exception as exc:  # the worker process itself died (e.g. killed for memory)
                        finish(_failed(job, out_dir, exc))
    return [done[job] for job in jobs]


def raise_failures(outcomes: Sequence[Outcome]) -> None:
    """One error line naming the first failed recording and how many failed."""
    failed = [o for o in outcomes if o.error is not None]
    if failed:
        raise DiffplanError(f"{len(failed)} of {len(outcomes)} recordings failed; first {failed[0].job.name}: "
                            f"{failed[0].error} (rerun the same command to retry only those)")
