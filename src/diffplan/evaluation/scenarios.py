"""Closed-loop scenarios from data paths (every recording under each path, cut and tagged)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from tqdm import tqdm

from diffplan.errors import DataError
from diffplan.scenario.datatypes import Scenario
from diffplan.scenario.extraction import ExtractionConfig, extract_scenarios
from diffplan.scenario.loaders import find_recordings, get_loader


def load_scenarios(paths: Sequence[Path], fmt: str | None = None, cfg: ExtractionConfig = ExtractionConfig(),
                   ids: Sequence[str] | None = None, progress: bool = True) -> list[Scenario]:
    """Every closed-loop scenario of the recordings under ``paths`` (only ``ids`` when given, in
    which case every id must be found)."""
    recordings = [rec for p in paths for rec in find_recordings(Path(p), fmt)]
    out: list[Scenario] = []
    for name, rec in tqdm(recordings, desc="loading", disable=not progress, unit="rec"):
        out += extract_scenarios(get_loader(name).load_recording(rec), cfg)
    if ids is not None:
        wanted = set(ids)
        found = {s.id for s in out}
        missing = sorted(wanted - found)
        if missing:
            raise DataError(", ".join(str(p) for p in paths), "scenario_ids", missing[0],
                            f"{len(missing)} scenario(s) of the split are not in the data")
        out = [s for s in out if s.id in wanted]
    return out
