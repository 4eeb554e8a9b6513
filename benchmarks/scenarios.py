"""Benchmark v2 on the shared data: closed-loop scenarios per source and type, the test candidates,
and the expert (log replay, non-reactive) scored per source with what it fails and why.

    python benchmarks/scenarios.py [--quick] [--data DIR] [--per-source N] [--workers N]

1. Every recording is loaded (one at a time) and cut into closed-loop scenarios by
   ``diffplan.scenario.extraction`` (2 s history + 15 s, the map-coverage rule on the logged box).
2. The split rule of the training cache (``features.dataset.split_recordings``) sends whole
   recordings to validation; the closed-loop scenarios of those recordings are the test candidates.
3. Log replay (nuPlan's ``LogFuturePlanner``: the logged future tracked by the LQR) runs
   non-reactive on up to ``--per-source`` candidates of each source (round robin over types),
   and each source's score is printed with its 95 % bootstrap interval, with the count of
   scenarios on which each metric scored below 1 and the most frequent reasons (the metrics'
   own explanations) beside it. This is what the coverage rule on the *tracked* replay
   (``experiments.runner._Run._covered``) then removes from the test set: a scenario the expert
   cannot drive measures the map or the log, not the planner.

``--quick`` reads one recording per source folder and scores 3 of its scenarios per source
(every scenario is a candidate there: one recording per source is all training by the split
rule); about a minute.
The last line is ``RESULT {json}``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections import Counter
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "src"))

from rich.console import Console  # noqa: E402
from rich.table import Table  # noqa: E402

from diffplan.evaluation.planners import PlannerSpec  # noqa: E402
from diffplan.evaluation.report import SHORT, metric_failures  # noqa: E402
from diffplan.evaluation.runner import evaluate  # noqa: E402
from diffplan.evaluation.scenarios import per_source  # noqa: E402
from diffplan.evaluation.stats import bootstrap_mean  # noqa: E402
from diffplan.features.dataset import split_recordings  # noqa: E402
from diffplan.metrics import CLS_METRICS  # noqa: E402
from diffplan.scenario.datatypes import Scenario  # noqa: E402
from diffplan.scenario.extraction import SCENARIO_TYPES, extract_scenarios  # noqa: E402
from diffplan.scenario.loaders import find_recordings, get_loader  # noqa: E402
from diffplan.sim.simulator import SimConfig  # noqa: E402

DEFAULT_DATA = Path(os.environ.get("DIFFPLAN_DATA", REPO.parent / "shared" / "data"))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--per-source", type=int, default=60, help="test candidates scored per source")
    ap.add_argument("--workers", type=int, default=1)
    args = ap.parse_args()
    if not args.data.exists():
        print(f"no data at {args.data} (set DIFFPLAN_DATA)")
        return 1
    t0 = time.perf_counter()
    recordings = find_recordings(args.data)
    if args.quick:  # the first recording of every source folder
        seen: set[tuple[str, ...]] = set()
        picked = []
        for fmt, rec in recordings:
            parts = rec.resolve().relative_to(args.data.resolve()).parts
            group = parts[:2] if parts[0] == "commonroad" else parts[:1]
            if group not in seen:
                seen.add(group)
                picked.append((fmt, rec))
        recordings = picked
    per_count: dict[str, Counter[str]] = {}
    found: list[tuple[str, str, Scenario]] = []
    for fmt, rec in recordings:
        log = get_loader(fmt).load_recording(rec)
        for scn in extract_scenarios(log):
            per_count.setdefault(log.metadata.source, Counter())[scn.metadata.scenario_type] += 1
            found.append((log.metadata.source, log.metadata.recording, scn))
        del log
    split, _ = split_recordings(sorted({(s, r) for s, r, _ in found}))
    # quick: one recording per source is all training by the split rule; score its scenarios instead
    candidates = [scn for s, r, scn in found if args.quick or split[(s, r)] == "val"]
    val_count: Counter[str] = Counter(scn.metadata.source for scn in candidates)
    t_load = time.perf_counter() - t0

    console = Console(width=160)
    sources = sorted(per_count)
    types = Table(title=f"closed-loop scenarios per source and type ({len(recordings)} recordings)")
    types.add_column("type")
    for src in sources:
        types.add_column(src, justify="right")
    types.add_column("all", justify="right")
    for t in SCENARIO_TYPES:
        types.add_row(t, *(str(per_count[s].get(t, 0)) for s in sources),
                      str(sum(c.get(t, 0) for c in per_count.values())))
    types.add_row("[b]total[/b]", *(str(sum(per_count[s].values())) for s in sources),
                  str(sum(sum(c.values()) for c in per_count.values())))
    label = "test candidates" if args.quick else "test candidates (val recordings)"
    types.add_row(label, *(str(val_count.get(s, 0)) for s in sources),
                  str(len(candidates)))
    console.print(types)

    n = 3 if args.quick else args.per_source
    chosen = per_source(candidates, n)
    t1 = time.perf_counter()
    results = evaluate(chosen, PlannerSpec("log-replay"), SimConfig(mode="nonreactive"), workers=args.workers)
    t_eval = time.perf_counter() - t1
    fails = metric_failures(results)
    expert = Table(title=f"the expert (log replay, non-reactive) on up to {n} test candidates per source")
    for col in ("source", "n", "score", "95 % CI", *(SHORT[m] for m in CLS_METRICS), "most frequent reasons"):
        expert.add_column(col, justify="left" if col in ("source", "most frequent reasons") else "right")
    scores: dict[str, dict[str, float]] = {}
    for src in sorted({r.source for r in results}):
        mine = [r for r in results if r.source == src]
        ci = bootstrap_mean([r.score for r in mine])
        scores[src] = {"score": round(ci.mean, 2), "low": round(ci.low, 2), "high": round(ci.high, 2), "n": ci.n}
        reasons = Counter(f"{SHORT.get(m, m)}: {why[:60]}" for r in mine for m, why in r.reasons.items())
        expert.add_row(src, str(len(mine)), f"{ci.mean:.2f}", f"{ci.low:.1f}-{ci.high:.1f}",
                       *(str(fails.get(src, {}).get(m, 0)) for m in CLS_METRICS),
                       "; ".join(f"{k} ({v})" for k, v in reasons.most_common(3)))
    console.print(expert)
    console.print(f"load + extract {t_load:.0f} s, log replay {t_eval:.0f} s")
    result = {
        "quick": bool(args.quick),
        "recordings": len(recordings),
        "scenarios_per_source": {s: sum(c.values()) for s, c in per_count.items()},
        "scenarios_per_source_type": {s: dict(c) for s, c in per_count.items()},
        "test_candidates_per_source": dict(val_count),
        "log_replay_nr_per_source": scores,
        "log_replay_failures_per_source": fails,
        "load_extract_s": round(t_load, 1),
        "log_replay_s": round(t_eval, 1),
    }
    print("RESULT " + json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
