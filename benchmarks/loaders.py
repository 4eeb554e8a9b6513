"""Loader benchmark: load and extract every scenario of ../shared/data, side by side with a raw read.

    python benchmarks/loaders.py [--quick] [--data DIR]

For each recording: our loader (parse, map, lights, validation) next to the bare read of the same
files with pandas / pyarrow / pickle / gzip + lxml (the floor any loader pays), then scenario
extraction. Reports wall time, peak traced memory, closed-loop scenarios per source and type, and
the busiest TAF-BW recording's load time (target < 2 s). ``--quick`` reads one recording per
format with one repetition (under a minute); the default reads every recording, best of 3 for
the small ones (one repetition for formats with more than 10 recordings). The last line is
``RESULT {json}``.
"""

from __future__ import annotations

import argparse
import gzip
import json
import os
import pickle
import resource
import time
import tracemalloc
from collections import Counter
from pathlib import Path
from typing import Any

import pandas as pd
import pyarrow.feather as feather
import pyarrow.parquet as pq
from rich.console import Console
from rich.table import Table

from diffplan.scenario.extraction import SCENARIO_TYPES, extract_scenarios
from diffplan.scenario.loaders import find_recordings, get_loader

DEFAULT_DATA = Path(os.environ.get("DIFFPLAN_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))
BUSIEST_TAFBW = "k733_2020-09-15"


class _PermissiveUnpickler(pickle.Unpickler):
    """The C unpickler with ScenarioNet's two container classes as dicts (metadrive is not installed)."""

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) == ("metadrive.scenario.scenario_description", "ScenarioDescription"):
            return dict
        if (module, name) == ("collections", "defaultdict"):
            return _plain_dict  # defaultdict(factory): its items follow as SETITEMS
        return super().find_class(module, name)


def _plain_dict(*_: object) -> dict[Any, Any]:
    return {}


def raw_read(fmt: str, rec: Path) -> float:
    """Seconds to read the recording's files with no interpretation at all."""
    t = time.perf_counter()
    if fmt == "tafbw":
        pd.read_csv(rec)
        signals = rec.with_name(rec.name.replace("vehicle_tracks", "signal_phases"))
        if signals.exists():
            pd.read_csv(signals)
        for osm in (rec.parents[2] / "maps").glob("*.osm"):
            osm.read_bytes()
    elif fmt == "scenarionet":
        with rec.open("rb") as f:
            _PermissiveUnpickler(f).load()  # the raw floor, on the shared data only; the loader never does this
    elif fmt == "commonroad":
        from lxml import etree

        from diffplan.scenario.loaders import commonroad

        for w in commonroad._log_of(rec):
            etree.fromstring(gzip.decompress(w.path.read_bytes()) if w.path.name.endswith(".gz")
                             else w.path.read_bytes())
    elif fmt == "av2-forecasting":
        pq.read_table(rec)
        for js in rec.parent.glob("log_map_archive_*.json"):
            json.loads(js.read_text())
    elif fmt == "av2-sensor":
        feather.read_table(rec / "annotations.feather")
        feather.read_table(rec / "city_SE3_egovehicle.feather")
        for js in rec.glob("log_map_archive_*.json"):
            json.loads(js.read_text())
    else:
        rec.read_bytes()
    return time.perf_counter() - t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA)
    ap.add_argument("--quick", action="store_true", help="one recording per format, one repetition")
    args = ap.parse_args()
    recordings = find_recordings(args.data)
    per_format = Counter(fmt for fmt, _ in recordings)
    if args.quick:  # one per format: the busiest TAF-BW one where there is a choice
        recordings = [next((r for r in recordings if r[0] == fmt and BUSIEST_TAFBW in str(r[1])),
                           next(r for r in recordings if r[0] == fmt)) for fmt in per_format]
    what = "quick: one recording per format" if args.quick else "every recording"
    table = Table(title=f"loaders on {args.data} ({what})")
    for col in ("source", "recording", "raw read s", "ours load s", "extract s", "scenarios"):
        table.add_column(col, justify="left" if col in ("source", "recording") else "right")
    per_source: Counter[str] = Counter()
    recs_per_source: Counter[str] = Counter()
    load_per_source: Counter[str] = Counter()
    per_type: Counter[str] = Counter()
    per_source_type: dict[str, Counter[str]] = {}
    total_load = total_extract = total_raw = 0.0
    busiest = float("nan")
    tracemalloc.start()
    for fmt, rec in recordings:
        loader = get_loader(fmt)
        reps = 1 if args.quick or per_format[fmt] > 10 else 3
        raw = min(raw_read(fmt, rec) for _ in range(reps))
        loads = []
        for _ in range(reps):
            t = time.perf_counter()
            log = loader.load_recording(rec)
            loads.append(time.perf_counter() - t)
        t = time.perf_counter()
        scenarios = extract_scenarios(log)
        extract = time.perf_counter() - t
        load = min(loads)
        total_load, total_extract, total_raw = total_load + load, total_extract + extract, total_raw + raw
        if fmt == "tafbw" and BUSIEST_TAFBW in str(rec):
            busiest = load
        src = log.metadata.source
        per_source[src] += len(scenarios)
        recs_per_source[src] += 1
        load_per_source[src] += load
        per_source_type.setdefault(src, Counter()).update(s.metadata.scenario_type for s in scenarios)
        per_type.update(s.metadata.scenario_type for s in scenarios)
        table.add_row(src, log.id[:48], f"{raw:.3f}", f"{load:.3f}", f"{extract:.3f}", str(len(scenarios)))
        del log
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    console = Console(width=150)
    console.print(table)
    types = Table(title="closed-loop scenarios (2 s history + 15 s) per source and type")
    types.add_column("type")
    for src in per_source_type:
        types.add_column(src, justify="right")
    types.add_column("all", justify="right")
    for t in SCENARIO_TYPES:
        types.add_row(t, *(str(per_source_type[s].get(t, 0)) for s in per_source_type), str(per_type.get(t, 0)))
    types.add_row("total", *(str(per_source[s]) for s in per_source_type), str(sum(per_source.values())))
    console.print(types)
    max_rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    console.print(f"total: raw read {total_raw:.2f} s, our load {total_load:.2f} s, extraction "
                  f"{total_extract:.2f} s, peak traced memory {peak / 2**20:.0f} MiB, max RSS {max_rss_mb:.0f} MiB; "
                  f"busiest TAF-BW recording ({BUSIEST_TAFBW}) loads in {busiest:.2f} s (target < 2 s)")
    result = {
        "recordings": len(recordings),
        "quick": bool(args.quick),
        "recordings_per_source": dict(recs_per_source),
        "load_s_per_source": {k: round(v, 3) for k, v in load_per_source.items()},
        "load_all_s": round(total_load, 3),
        "extract_all_s": round(total_extract, 3),
        "raw_read_all_s": round(total_raw, 3),
        "load_and_extract_s": round(total_load + total_extract, 3),
        "peak_traced_mib": round(peak / 2**20, 1),
        "max_rss_mib": round(max_rss_mb, 1),
        "tafbw_busiest_load_s": None if busiest != busiest else round(busiest, 3),
        "scenarios_total": sum(per_source.values()),
        "scenarios_per_source": dict(per_source),
        "scenarios_per_type": {t: per_type.get(t, 0) for t in SCENARIO_TYPES},
    }
    print("RESULT " + json.dumps(result))


if __name__ == "__main__":
    main()
