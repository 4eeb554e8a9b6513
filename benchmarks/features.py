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
   50, 75, 100 m, and random selection at 50 m (the designated-subject rule), and with every
   vehicle a subject (``--subjects all``, interaction at 50 m). Counts at every radius come from
   one pass at 100 m: the filters and behaviour verdicts do not depend on r and there is no
   per-step cap, so the targets at radius r are exactly those within r;
5. the full cache the README builds (``--subjects all``, interaction at 50 m, a sample every 2 s,
   ``--workers 2``): wall time, samples/s, cache size and the peak resident memory of the whole
   process tree (sampled every 0.2 s), against the targets of 20 minutes and 4 GiB.

Logs are loaded one at a time (the whole data does not fit in memory at once). ``--quick``
(< 1 minute) uses a subset of recordings for every section; the full run covers all data
(about 15 minutes here). The last line is ``RESULT {json}``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "src"))

from _memory import peak_memory  # noqa: E402  (benchmarks/, on sys.path as the script's folder)
from diffplan.features.builder import build_features, features_from_sim  # noqa: E402
from diffplan.features.dataset import CachedDataset, build_dataset, make_loader  # noqa: E402
from diffplan.features.snapshot import planner_view, snapshot_from_scenario  # noqa: E402
from diffplan.scenario.augmentation import AugmentConfig, plan_samples, recenter  # noqa: E402
from diffplan.scenario.datatypes import Scenario  # noqa: E402
from diffplan.scenario.loaders import find_recordings, get_loader  # noqa: E402

RADII = (15.0, 25.0, 50.0, 75.0, 100.0)
QUICK = ("tafbw/recorded_trackfiles/k733_2020-09-15", "nuscenes-mini/sd_nuscenes_v1.0-mini_scene-0061.pkl",
         "nuscenes-mini/sd_nuscenes_v1.0-mini_scene-0916.pkl", "av2/sensor_7fab2350")


def iter_logs(recordings: list[tuple[str, Path]]) -> Iterator[tuple[Path, Scenario]]:
    for fmt, rec in recordings:
        yield rec, get_loader(fmt).load_recording(rec)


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


def sample_counts(log: Scenario) -> dict[str, int]:
    """One log's samples per mode, radius and subject rule (see the module docstring)."""
    wide = plan_samples(log, AugmentConfig(mode="interaction", radius_m=max(RADII)))[0]
    base = sum(not s.augmented for s in wide)
    counts = {"none": base}
    for r in RADII:
        counts[f"interaction_r{r:g}"] = base + sum(s.augmented and s.distance_m <= r for s in wide)
    counts["random_r50"] = plan_samples(log, AugmentConfig(mode="random", radius_m=50.0))[1].total
    counts["all_subjects_interaction_r50"] = plan_samples(
        log, AugmentConfig(mode="interaction", radius_m=50.0, subjects="all"))[1].total
    return counts


def time_full_cache(paths: list[Path], workers: int) -> dict[str, float]:
    """The README's full cache build, timed, with the peak RSS of the process tree."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "full"
        with peak_memory(0.2) as peak:
            t0 = time.perf_counter()
            m = build_dataset(paths, out, augment="interaction", radius=50.0, subjects="all", sample_every=20,
                              workers=workers)
            wall = time.perf_counter() - t0
        mib = sum(f.stat().st_size for f in out.rglob("*") if f.is_file()) / 2**20
        return {"wall_s": wall, "samples": m.num_samples, "train": m.per_split["train"],
                "samples_per_s": m.num_samples / wall, "peak_rss_mib": peak[0] / 2**20, "cache_mib": mib}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="time a subset of recordings (< 1 minute)")
    ap.add_argument("--data", type=Path, default=Path(os.environ.get("DIFFPLAN_DATA", REPO.parent / "shared" / "data")))
    args = ap.parse_args()
    if not args.data.is_dir():
        print(f"no data at {args.data} (set DIFFPLAN_DATA)")
        return 1
    t_start = time.perf_counter()
    recordings = find_recordings(args.data)
    if args.quick:
        wanted = {(args.data / q).resolve() for q in QUICK}
        recordings = [(f, r) for f, r in recordings if r.resolve() in wanted or r.resolve().parent in wanted]
        cache_paths = [args.data / q for q in QUICK[1:]]
        full_paths = [args.data / q for q in QUICK]
    else:
        cache_paths, full_paths = [args.data / "tafbw", args.data / "nuscenes-mini"], [args.data]
    marks = [time.perf_counter()]
    build_ms, sim_ms, n_timed = [], [], 0
    none = [0, 0.0]
    aug = [0, 0.0]
    counts: dict[str, int] = {}
    for _, log in iter_logs(recordings):  # one log in memory at a time
        b, m, n = time_build_features([log], per_log=8 if args.quick else 10)
        if n:
            build_ms.append(b)
            sim_ms.append(m)
            n_timed += n
        for acc, mode in ((none, "none"), (aug, "interaction")):
            _, k, secs = time_pipeline([log], mode)
            acc[0] += k
            acc[1] += secs
        for k, v in sample_counts(log).items():
            counts[k] = counts.get(k, 0) + v
    none_rate, none_n, none_s = none[0] / max(none[1], 1e-9), none[0], none[1]
    aug_rate, aug_n, aug_s = aug[0] / max(aug[1], 1e-9), aug[0], aug[1]
    build_med, sim_med = float(np.median(build_ms)), float(np.median(sim_ms))
    marks.append(time.perf_counter())
    read_rate, read_n, mib = time_cache(cache_paths)
    marks.append(time.perf_counter())
    full = time_full_cache(full_paths, workers=2)
    marks.append(time.perf_counter())
    sections = dict(zip(("per-log timing and counts", "cache read", "full cache"), np.diff(marks).round(1).tolist()))

    print(f"diffplan feature benchmark ({'quick' if args.quick else 'full'}) on {args.data}: "
          f"{len(recordings)} recordings, {os.cpu_count()} CPUs, one process (the full cache: 2 workers)")
    rows = [
        ("build_features, from a log snapshot (median over logs)", f"{build_med:.2f} ms/sample",
         f"{n_timed} samples"),
        ("build_features, from the simulator input (median over logs)", f"{sim_med:.2f} ms/sample",
         f"{n_timed} samples"),
        ("dataset samples without augmentation (end to end)", f"{none_rate:.1f} samples/s",
         f"{none_n} in {none_s:.1f} s"),
        ("dataset samples, interaction r=50 (end to end)", f"{aug_rate:.1f} samples/s", f"{aug_n} in {aug_s:.1f} s"),
        ("cache read through the DataLoader (batch 32)", f"{read_rate:.0f} samples/s",
         f"{read_n} samples, {mib:.1f} MiB"),
        ("full cache: subjects all, interaction r=50, every 2 s, 2 workers", f"{full['samples_per_s']:.1f} samples/s",
         f"{full['samples']:.0f} samples ({full['train']:.0f} train) in {full['wall_s']:.0f} s "
         f"(target 1200 s), peak RSS {full['peak_rss_mib']:.0f} MiB (target 4096), {full['cache_mib']:.0f} MiB"),
    ]
    width = max(len(r[0]) for r in rows)
    for name, value, note in rows:
        print(f"  {name:<{width}}  {value:>18}  {note}")
    spent = ", ".join(f"{k} {v}" for k, v in sections.items())
    print(f"  (seconds per section: {spent})")
    print(f"training samples in {args.data} ({len(recordings)} recordings):")
    for k, v in counts.items():
        print(f"  {k:<22} {v:6d}  (x{v / max(counts['none'], 1):.2f})")
    result = {
        "build_features_ms": round(build_med, 3), "build_features_sim_ms": round(sim_med, 3),
        "full_cache_s": round(full["wall_s"], 1), "full_cache_samples": int(full["samples"]),
        "full_cache_train_samples": int(full["train"]), "full_cache_samples_per_s": round(full["samples_per_s"], 1),
        "full_cache_peak_rss_mib": round(full["peak_rss_mib"], 1), "full_cache_mib": round(full["cache_mib"], 1),
        "samples_per_s_no_aug": round(none_rate, 2), "samples_per_s_interaction_r50": round(aug_rate, 2),
        "cache_read_samples_per_s": round(read_rate, 1),
        **{f"samples_{k}": v for k, v in counts.items()},
        "quick": args.quick, "wall_s": round(time.perf_counter() - t_start, 1),
    }
    print("RESULT " + json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
