"""Benchmark splits: the hard split (our Hard20) and split files the evaluator accepts.

Hard split rule (in the spirit of the paper's Hard20, which AsyncDriver picked as the
lowest-scoring scenarios per type): evaluate PDM-Closed in non-reactive mode on every candidate
scenario, and keep per scenario type the N scenarios with the LOWEST PDM-Closed score (ties broken
by scenario id, so the split is deterministic). Types with fewer than N scenarios keep all of them.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from diffplan.errors import DataError
from diffplan.evaluation.runner import ScenarioResult

SPLIT_VERSION = 1


def hard_split(results: Sequence[ScenarioResult], per_type: int = 20) -> list[str]:
    groups: dict[str, list[ScenarioResult]] = {}
    for r in results:
        groups.setdefault(r.scenario_type, []).append(r)
    chosen: list[str] = []
    for _, group in sorted(groups.items()):
        chosen += [r.scenario_id for r in sorted(group, key=lambda r: (r.score, r.scenario_id))[:per_type]]
    return sorted(chosen)


def write_split(path: Path, ids: Sequence[str], rule: str, data: Sequence[str]) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"version": SPLIT_VERSION, "rule": rule, "data": list(data),
                                "scenario_ids": list(ids)}, indent=2))
    return path


def _read_split_file(path: Path) -> dict[str, Any]:
    """The checked contents of a split file (its ``scenario_ids`` a list of strings)."""
    try:
        raw = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise DataError(path, "file", str(path), "split file does not exist") from None
    except json.JSONDecodeError as e:
        raise DataError(path, "json", f"line {e.lineno}", f"not a JSON split file: {e.msg}") from None
    if not isinstance(raw, dict) or not isinstance(raw.get("scenario_ids"), list):
        raise DataError(path, "scenario_ids", type(raw).__name__, "a split file holds a list 'scenario_ids'")
    bad = [i for i in raw["scenario_ids"] if not isinstance(i, str)]
    if bad:
        raise DataError(path, "scenario_ids", bad[0], "scenario ids are strings")
    return raw


def read_split(path: Path) -> list[str]:
    return list(_read_split_file(path)["scenario_ids"])


def split_data(path: Path) -> list[Path]:
    """The recordings a split file was cut from (its ``data`` list), for ``evaluate --split`` alone."""
    data = _read_split_file(path).get("data")
    if not isinstance(data, list) or not data or not all(isinstance(d, str) and d for d in data):
        raise DataError(path, "data", data, "the split names no recordings: give --data")
    return [Path(d) for d in data]
