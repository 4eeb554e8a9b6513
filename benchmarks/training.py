"""Training throughput of the tiny preset: our Lightning run against a bare PyTorch loop.

    python benchmarks/training.py [--quick] [--cache DIR] [--steps N] [--batch-size B]

Measured side by side in one run, on the same feature cache (``--cache``, e.g. the README's full
cache ``runs/cache-all``; without it a cache of a few real recordings of ../shared/data is built in
a temporary folder first):

1. **bare**: a plain PyTorch loop (the same model, losses and AdamW settings) over batches that were
   read and collated beforehand and sit in memory: the compute floor of one optimizer step, with no
   data loading and no Lightning;
2. **ours**: ``diffplan.training.train`` exactly as ``diffplan train`` runs it (Lightning, the cache
   read through ``CachedDataset`` with chunk-wise shuffling, checkpoints off the measured window),
   once with ``num_workers=0`` and once with ``num_workers=1``. A callback stamps the start and end
   of every training batch: the time between one batch's end and the next one's start is waiting for
   data (plus Lightning's own bookkeeping), the rest is the step. The first ``WARMUP`` steps are not
   counted.

Reported per run: optimizer steps/s, samples/s, the share of wall time spent waiting for data, the
peak resident memory of the process tree (sampled every 0.1 s), and the seconds one epoch of the
cache's training split takes at that speed. The headline figures in the ``RESULT`` line are those
of the better of the two ``ours`` settings. ``--quick`` (< 1 minute) runs fewer steps.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "src"))

import lightning as L  # noqa: E402
import torch  # noqa: E402

from _memory import peak_memory  # noqa: E402  (benchmarks/, on sys.path as the script's folder)
from diffplan.features.batch import collate  # noqa: E402
from diffplan.features.dataset import CachedDataset, ChunkShuffleSampler, build_dataset  # noqa: E402
from diffplan.model.config import preset  # noqa: E402
from diffplan.training.module import TRAIN_PRESETS, PlannerModule, parameter_groups  # noqa: E402
from diffplan.training.train import train  # noqa: E402

WARMUP = 3
DEFAULT_RECORDINGS = (
    "tafbw/recorded_trackfiles/k733_2020-09-15",
    "nuscenes-mini/sd_nuscenes_v1.0-mini_scene-0061.pkl",
    "nuscenes-mini/sd_nuscenes_v1.0-mini_scene-0103.pkl",
    "commonroad/sind/CHN_SIND-831_1_T-75.cr.xml.gz",
    "commonroad/sind/CHN_SIND-831_752_T-827.cr.xml.gz",
)


@dataclass(frozen=True)
class Throughput:
    name: str
    steps: int
    seconds: float
    batch_size: int
    data_wait_s: float
    peak_rss_mib: float

    @property
    def steps_per_s(self) -> float:
        return self.steps / self.seconds

    @property
    def samples_per_s(self) -> float:
        return self.steps * self.batch_size / self.seconds

    @property
    def data_wait_frac(self) -> float:
        return self.data_wait_s / self.seconds


class Stamps(L.Callback):
    """Wall-clock stamps of every training batch's start and end."""

    def __init__(self) -> None:
        self.starts: list[float] = []
        self.ends: list[float] = []

    def on_train_batch_start(self, *args: Any) -> None:
        self.starts.append(time.perf_counter())

    def on_train_batch_end(self, *args: Any) -> None:
        self.ends.append(time.perf_counter())

    def measured(self) -> tuple[int, float, float]:
        """(steps, seconds, data-wait seconds) after the warm-up steps."""
        n = min(len(self.starts), len(self.ends))
        if n <= WARMUP + 1:
            raise SystemExit(f"only {n} training steps ran; ask for more with --steps")
        t0 = self.ends[WARMUP - 1]
        wait = sum(self.starts[i] - self.ends[i - 1] for i in range(WARMUP, n))
        return n - WARMUP, self.ends[n - 1] - t0, wait


def run_ours(cache: Path, steps: int, batch_size: int, workers: int) -> Throughput:
    stamps = Stamps()
    with tempfile.TemporaryDirectory() as tmp, peak_memory() as peak:
        train("tiny", cache, Path(tmp) / "run",
              {"batch_size": batch_size, "max_steps": steps + WARMUP, "num_workers": workers,
               "checkpoint_every": 10 * (steps + WARMUP), "epochs": 1000, "warmup_epochs": 0.0},
              progress=False, callbacks=[stamps])
    n, seconds, wait = stamps.measured()
    return Throughput(f"ours, num_workers={workers}", n, seconds, batch_size, wait, peak[0] / 2**20)


def run_bare(cache: Path, steps: int, batch_size: int) -> Throughput:
    """A plain loop over pre-collated batches (the same first batches our loader yields)."""
    ds = CachedDataset(cache, "train")
    order = list(ChunkShuffleSampler(ds, seed=0))
    batches = []
    for b in range(min(steps + WARMUP, len(order) // batch_size)):
        batches.append(collate([ds[i] for i in order[b * batch_size:(b + 1) * batch_size]]))
    cfg = TRAIN_PRESETS["tiny"]
    module = PlannerModule(preset("tiny").to_dict(), cfg.to_dict())
    module.train()
    opt = torch.optim.AdamW(parameter_groups(module.model, cfg.weight_decay), lr=cfg.lr)
    ends = []
    with peak_memory() as peak:
        for i in range(steps + WARMUP):
            batch = batches[i % len(batches)]
            opt.zero_grad(set_to_none=True)
            _, loss = module.losses(batch)
            loss.total.backward()
            torch.nn.utils.clip_grad_norm_(module.parameters(), cfg.grad_clip)
            opt.step()
            ends.append(time.perf_counter())
    return Throughput("bare PyTorch loop (batches in memory)", steps, ends[-1] - ends[WARMUP - 1], batch_size,
                      0.0, peak[0] / 2**20)


def default_cache(data: Path, out: Path) -> Path:
    paths = [data / rel for rel in DEFAULT_RECORDINGS if (data / rel).exists()]
    if not paths:
        raise SystemExit(f"none of the benchmark's recordings is under {data} (pass --cache DIR)")
    print(f"building a cache of {len(paths)} recordings (every vehicle a subject, interaction augmentation) ...",
          flush=True)
    build_dataset(paths, out, augment="interaction", subjects="all", sample_every=20)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer steps (< 1 minute)")
    ap.add_argument("--cache", type=Path, help="a feature cache (diffplan dataset build); default: a small one")
    ap.add_argument("--data", type=Path, default=Path(os.environ.get("DIFFPLAN_DATA", REPO.parent / "shared" / "data")))
    ap.add_argument("--steps", type=int, help="measured optimizer steps per run (default 60, quick 12)")
    ap.add_argument("--batch-size", type=int, default=32)
    args = ap.parse_args()
    steps = args.steps or (12 if args.quick else 60)
    torch.set_num_threads(os.cpu_count() or 1)
    with tempfile.TemporaryDirectory() as tmp:
        cache = args.cache or default_cache(args.data, Path(tmp) / "cache")
        train_samples = len(CachedDataset(cache, "train"))
        print(f"cache {cache}: {train_samples} training samples; {steps} measured steps of batch "
              f"{args.batch_size}, {torch.get_num_threads()} threads", flush=True)
        runs = [run_bare(cache, steps, args.batch_size)]
        for workers in (0, 1):
            runs.append(run_ours(cache, steps, args.batch_size, workers))
    print(f"\n{'run':<40} {'steps/s':>8} {'samples/s':>10} {'data wait':>10} {'peak RSS':>10} {'s/epoch':>9}")
    for r in runs:
        print(f"{r.name:<40} {r.steps_per_s:>8.2f} {r.samples_per_s:>10.1f} {100 * r.data_wait_frac:>9.1f}% "
              f"{r.peak_rss_mib:>7.0f} MiB {train_samples / r.samples_per_s:>9.0f}")
    best = max(runs[1:], key=lambda r: r.samples_per_s)
    bare = runs[0]
    print(f"\nours reaches {100 * best.samples_per_s / bare.samples_per_s:.0f} % of the bare loop's speed "
          f"({best.name}); one epoch of {train_samples} samples: {train_samples / best.samples_per_s / 60:.1f} min")
    result = {"preset": "tiny", "batch_size": args.batch_size, "train_samples": train_samples,
              "samples_per_s": round(best.samples_per_s, 1), "steps_per_s": round(best.steps_per_s, 3),
              "s_per_epoch": round(train_samples / best.samples_per_s, 1),
              "peak_rss_mib": round(best.peak_rss_mib), "data_wait_frac": round(best.data_wait_frac, 4),
              "best_num_workers": int(best.name[-1]),
              "workers0_samples_per_s": round(runs[1].samples_per_s, 1),
              "workers1_samples_per_s": round(runs[2].samples_per_s, 1),
              "workers0_data_wait_frac": round(runs[1].data_wait_frac, 4),
              "workers1_data_wait_frac": round(runs[2].data_wait_frac, 4),
              "bare_samples_per_s": round(bare.samples_per_s, 1),
              "ours_vs_bare": round(best.samples_per_s / bare.samples_per_s, 3)}
    print("RESULT " + json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
