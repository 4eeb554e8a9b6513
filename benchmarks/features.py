"""Feature-building and augmentation throughput, cache read speed, and sample counts.

    python benchmarks/features.py [--quick] [--data DIR]

Measured side by side in one run on the real logs in ../shared/data (DIFFPLAN_DATA overrides):

1. per-sample cost of ``build_features`` alone (warm per-map cache), from a log snapshot and from
   the simulator's planner input;
2. end-to-end samples/s of dataset building without augmentation (sample planning + re-centring +
   features) and with interaction-aware augmentation at r = 50 m;
3. cache read throughput: a cache written to a temporary folder, read back through a DataLoader
   (batch 32, chunk-wise shuffling, one process);
4. how many training samples the data yields: no augmentation, interaction-aware at r = 15, 25,
   50, 75, 100 m, and random selection at 50 m. Counts at every radius come from one pass at
   100 m: the filters and behaviour verdicts do not depend on r and there is no per-step cap, so
   the targets at radius r are exactly those within r (the full run also recomputes each radius
   directly and checks that they agree).

``--quick`` (< 1 minute) times a subset of recordings; the sample counts always cover all data.
The last line is ``RESULT {json}``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "src"))

from diffplan.features.builder import build_features, features_from_sim  # noqa: E402
from diffplan.features.dataset import CachedDataset, build_dataset, make_loader  # noqa: E402
from diffplan.features.snapshot import planner_view, snapshot_from_scenario  # noqa: E402
from diffplan.scenario.augmentation import AugmentConfig, plan_samples, recenter  # noqa: E402
from diffplan.scenario.datatypes import Scenario  # noqa: E402
from diffplan.scenario.loaders import find_recordings, get_loader  # noqa: E402

RADII = (15.0, 25.0, 50.0, 75.0, 100.0)
QUICK = ("tafbw/recorded_trackfiles/k733_2020-09-15", "nuscenes-mini/sd_nuscenes_v1.0-mini_scene-0061.pkl",
         "nuscenes-mini/sd_nuscenes_v1.0-mini_scene-0916.pkl", "av2/sensor_7fab2350")


def load_all(root: Path) -> list[tuple[Path, Scenario]]:
    return [(rec, get_loader(fmt).load_recording(rec)) for fmt, rec in find_recordings(root)]


def time_build_features(logs: list[Scenario], per_log: int) -> tuple[float, float, int]:
    """(ms per sample from a log snapshot, ms per sample from a simulator input, samples)."""
    log_ms, sim_ms = [], []
    for log in logs:
        specs, _ = plan_samples(log, AugmentConfig(mode="interaction"))
        chosen = specs[:: max(1, len(specs) // per_log)][:per_log]
        snaps, inputs = [], []
        for s in chosen:
            scn = recenter(log, s)
            snaps.append(snapshot_from_scenario(scn, s.subject_id, s.step, scn.route))
            inputs.append(planner_view(scn, s.subject_id, s.step))
        if not snaps:
            continue
        build_features(snaps[0])  # fills the per-map cache
        for snap, (init, inp) in zip(snaps, inputs):
            t0 = time.perf_counter()
            build_features(snap)
            t1 = time.perf_counter()
            features_from_sim(init, inp)
            t2 = time.perf_counter()
            log_ms.append((t1 - t0) * 1e3)
            sim_ms.append((t2 - t1) * 1e3)
    return float(np.median(log_ms)), float(np.median(sim_ms)), len(log_ms)


def time_pipeline(logs: list[Scenario], mode: str) -> tuple[float, int, float]:
    """(samples/s, samples, seconds) of planning + re-centring + features over the logs."""
    from diffplan.features.builder import features_from_scenario

    t0 = time.perf_counter()
    n = 0
    for log in logs:
        specs, _ = plan_samples(log, AugmentConfig(mode=mode, radius_m=50.0))  # type: ignore[arg-type]
        for s in specs:
            scn = recenter(log, s)
            features_from_scenario(scn, s.subject_id, s.step, scn.route)
            n += 1
    dt = time.perf_counter() - t0
    return n / dt, n, dt


def time_cache(paths: list[Path]) -> tuple[float, int, float]:
    """(samples/s read through the DataLoader, samples, cache MiB)."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "ds"
        build_dataset(paths, out, augment="interaction", radius=50.0)
        mib = sum(f.stat().st_size for f in out.rglob("*") if f.is_file()) / 2**20
        data = CachedDataset(out, "train")
        for _ in make_loader(data, batch_size=32):  # warm-up epoch (file cache)
            pass
        data = CachedDataset(out, "train")
        t0 = time.perf_counter()
        n = sum(b.batch_size for b in make_loader(data, batch_size=32))
        return n / (time.perf_counter() - t0), n, mib


def sample_counts(logs: list[Scenario], full: bool) -> dict[str, int]:
    """Samples per mode and radius (see the module docstring). In quick mode the random count is
    taken from the interaction count at 50 m, which random selection matches per sample time by
    construction; the full run draws the random targets and counts them."""
    wide = [plan_samples(log, AugmentConfig(mode="interaction", radius_m=max(RADII)))[0] for log in logs]
    base = sum(not s.augmented for specs in wide for s in specs)
    counts = {"none": base}
    for r in RADII:
        counts[f"interaction_r{r:g}"] = base + sum(s.augmented and s.distance_m <= r for specs in wide for s in specs)
    if full:
        for r in RADII[:-1]:
            direct = sum(plan_samples(log, AugmentConfig(mode="interaction", radius_m=r))[1].total for log in logs)
            assert direct == counts[f"interaction_r{r:g}"], (r, direct, counts)
        assert base == sum(plan_samples(log, AugmentConfig(mode="none"))[1].total for log in logs)
        counts["random_r50"] = sum(plan_samples(log, AugmentConfig(mode="random", radius_m=50.0))[1].total
                                   for log in logs)
    else:
        counts["random_r50"] = counts["interaction_r50"]
    return counts


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="time a subset of recordings (< 1 minute)")
    ap.add_argument("--data", type=Path, default=Path(os.environ.get("DIFFPLAN_DATA", REPO.parent / "shared" / "data")))
    args = ap.parse_args()
    if not args.data.is_dir():
        print(f"no data at {args.data} (set DIFFPLAN_DATA)")
        return 1
    t_start = time.perf_counter()
    loaded = load_all(args.data)
    logs = [log for _, log in loaded]
    if args.quick:
        wanted = {(args.data / q).resolve() for q in QUICK}
        timed = [log for rec, log in loaded if rec.resolve() in wanted or rec.resolve().parent in wanted]
        cache_paths = [args.data / q for q in QUICK[1:]]
    else:
        timed, cache_paths = logs, [args.data]
    marks = [time.perf_counter()]
    build_ms, sim_ms, n_timed = time_build_features(timed, per_log=8 if args.quick else 30)
    marks.append(time.perf_counter())
    none_rate, none_n, none_s = time_pipeline(timed, "none")
    aug_rate, aug_n, aug_s = time_pipeline(timed, "interaction")
    marks.append(time.perf_counter())
    read_rate, read_n, mib = time_cache(cache_paths)
    marks.append(time.perf_counter())
    counts = sample_counts(logs, full=not args.quick)
    marks.append(time.perf_counter())
    sections = dict(zip(("build_features", "pipeline", "cache", "counts"), np.diff(marks).round(1).tolist()))

    print(f"diffplan feature benchmark ({'quick' if args.quick else 'full'}) on {args.data}: "
          f"{len(timed)} of {len(logs)} recordings timed, {os.cpu_count()} CPUs, one process")
    rows = [
        ("build_features, from a log snapshot (median)", f"{build_ms:.2f} ms/sample", f"{n_timed} samples"),
        ("build_features, from the simulator input (median)", f"{sim_ms:.2f} ms/sample", f"{n_timed} samples"),
        ("dataset samples without augmentation (end to end)", f"{none_rate:.1f} samples/s",
         f"{none_n} in {none_s:.1f} s"),
        ("dataset samples, interaction r=50 (end to end)", f"{aug_rate:.1f} samples/s", f"{aug_n} in {aug_s:.1f} s"),
        ("cache read through the DataLoader (batch 32)", f"{read_rate:.0f} samples/s",
         f"{read_n} samples, {mib:.1f} MiB"),
    ]
    width = max(len(r[0]) for r in rows)
    for name, value, note in rows:
        print(f"  {name:<{width}}  {value:>18}  {note}")
    spent = ", ".join(f"{k} {v}" for k, v in sections.items())
    print(f"  (seconds per section: load {marks[0] - t_start:.1f}, {spent})")
    print(f"training samples in {args.data} (all {len(logs)} recordings):")
    for k, v in counts.items():
        print(f"  {k:<22} {v:6d}  (x{v / max(counts['none'], 1):.2f})")
    result = {
        "build_features_ms": round(build_ms, 3), "build_features_sim_ms": round(sim_ms, 3),
        "samples_per_s_no_aug": round(none_rate, 2), "samples_per_s_interaction_r50": round(aug_rate, 2),
        "cache_read_samples_per_s": round(read_rate, 1),
        **{f"samples_{k}": v for k, v in counts.items()},
        "quick": args.quick, "wall_s": round(time.perf_counter() - t_start, 1),
    }
    print("RESULT " + json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
