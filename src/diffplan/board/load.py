"""The runs a board shows, read from the files evaluations and experiments leave behind.

Two kinds of input folder:

- a ``diffplan evaluate -o`` folder: ``summary.json`` (one planner, one mode, every scenario's
  score, metrics and failure reasons) and, where recorded, ``rollouts/<scenario>.json.gz``;
- a ``diffplan experiment … -o`` folder: ``results/<xx>/<key>.json`` entries of the result store,
  one per table cell, mode and seed (checked against their checksums by ``ResultStore``); they
  hold no rollouts.

A file that does not parse or lacks a field raises ``DataError`` naming the file, the field and
the value; nothing in a run file is executed or trusted as HTML.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from diffplan.errors import DataError
from diffplan.evaluation.rollout import safe_name
from diffplan.evaluation.runner import ScenarioResult


@dataclass(frozen=True)
class BoardRun:
    """A planner in one mode on a set of scenarios; ``rollouts`` the folder of its records (None
    when it has none). ``name`` is unique on a board."""

    name: str
    planner: str
    mode: str
    path: str
    rows: tuple[ScenarioResult, ...]
    rollouts: Path | None = None

    def rollout_path(self, scenario_id: str) -> Path | None:
        if self.rollouts is None:
            return None
        p = self.rollouts / f"{safe_name(scenario_id)}.json.gz"
        return p if p.is_file() else None


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, UnicodeDecodeError) as exc:
        raise DataError(path, "file", str(path), f"cannot be read: {exc}") from None
    except json.JSONDecodeError as exc:
        raise DataError(path, "json", f"line {exc.lineno}", f"not JSON: {exc.msg}") from None
    except RecursionError:
        raise DataError(path, "json", "nesting", "nested too deeply") from None


def _number(path: Path, where: str, value: Any, unit: bool = True) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value) \
            or (unit and not 0.0 <= value <= 1.0):
        raise DataError(path, where, value, "a number in [0, 1]" if unit else "a finite number")
    return float(value)


def _rows(path: Path, items: Any, where: str) -> tuple[ScenarioResult, ...]:
    """Per-scenario results as ``summary.json`` (``id``) or the store (``scenario_id``) writes them."""
    if not isinstance(items, list) or not items:
        raise DataError(path, where, type(items).__name__, "a non-empty list of per-scenario results")
    rows: list[ScenarioResult] = []
    seen: set[str] = set()
    for i, item in enumerate(items):
        at = f"{where}[{i}]"
        if not isinstance(item, dict):
            raise DataError(path, at, type(item).__name__, "a per-scenario result object")
        sid = item.get("id", item.get("scenario_id"))
        if not isinstance(sid, str) or not sid:
            raise DataError(path, f"{at}.id", sid, "a scenario id string")
        if sid in seen:
            raise DataError(path, f"{at}.id", sid, "scenario listed twice")
        seen.add(sid)
        metrics = item.get("metrics", {})
        if not isinstance(metrics, dict):
            raise DataError(path, f"{at}.metrics", type(metrics).__name__, "an object of metric scores")
        clean = {str(k): None if v is None else _number(path, f"{at}.metrics.{k}", v) for k, v in metrics.items()}
        reasons = item.get("reasons", {})
        if not isinstance(reasons, dict) or not all(isinstance(v, str) for v in reasons.values()):
            raise DataError(path, f"{at}.reasons", type(reasons).__name__, "an object of reason strings")
        texts = {k: item.get(k, "") for k in ("type", "scenario_type", "source", "failure")}
        for k, v in texts.items():
            if not isinstance(v, str):
                raise DataError(path, f"{at}.{k}", v, "a string")
        rows.append(ScenarioResult(sid, texts["type"] or texts["scenario_type"], texts["source"],
                                _number(path, f"{at}.score", item.get("score")), clean, texts["failure"],
                                {str(k): v for k, v in reasons.items()}))
    return tuple(rows)


def read_evaluation(folder: Path) -> BoardRun:
    """The run of a ``diffplan evaluate -o`` folder (or its ``summary.json``)."""
    path = folder / "summary.json" if folder.is_dir() else folder
    if not path.is_file():
        raise DataError(path, "file", str(path), "no summary.json here (the output of `diffplan evaluate -o`)")
    raw = _read_json(path)
    if not isinstance(raw, dict):
        raise DataError(path, "summary", type(raw).__name__, "a summary is a JSON object")
    for key in ("planner", "mode"):
        if not isinstance(raw.get(key), str):
            raise DataError(path, key, raw.get(key), "missing or not a string")
    rollouts = path.parent / "rollouts"
    return BoardRun(name=path.parent.name, planner=raw["planner"], mode=raw["mode"], path=str(path.parent),
                    rows=_rows(path, raw.get("per_scenario"), "per_scenario"),
                    rollouts=rollouts if rollouts.is_dir() else None)


def read_experiment(folder: Path) -> list[BoardRun]:
    """One run per stored cell, mode and seed of an experiment output folder (``results/``)."""
    from diffplan.experiments.store import ResultStore

    broken: list[str] = []
    store = ResultStore(folder / "results", warn=broken.append)
    runs: list[BoardRun] = []
    for file in sorted((folder / "results").glob("*/*.json")):
        entry = store.get(file.stem)
        if entry is None:
            continue
        spec, payload = entry.spec, entry.payload
        if not isinstance(spec, dict):
            raise DataError(file, "spec", type(spec).__name__, "a result entry's spec is an object")
        results = payload.get("results")
        if results is None:
            continue
        label = str(entry.labels[0]) if entry.labels else str(spec.get("planner", file.stem[:8]))
        model = spec.get("model")
        train = model.get("train") if isinstance(model, dict) else None
        seed = train.get("seed") if isinstance(train, dict) else None
        mode = str(spec.get("mode", ""))
        name = f"{label} {'NR' if mode == 'nonreactive' else 'R'}" + ("" if seed is None else f" s{seed}")
        runs.append(BoardRun(name=name, planner=str(spec.get("planner", "")), mode=mode, path=str(file),
                             rows=_rows(file, results, "payload.results")))
    if broken:
        raise DataError(folder / "results", "entry", broken[0].replace("; recomputing it", ""),
                        "a damaged result-store entry")
    if not runs:
        raise DataError(folder, "results", str(folder / "results"), "no experiment results here")
    return runs


def read_runs(folders: Sequence[str | Path]) -> list[BoardRun]:
    """Every run of the given evaluation or experiment folders, names made unique (``name (2)``)."""
    runs: list[BoardRun] = []
    for f in folders:
        p = Path(f)
        if (p / "results").is_dir() and not (p / "summary.json").is_file():
            runs += read_experiment(p)
        else:
            runs.append(read_evaluation(p))
    seen: dict[str, int] = {}
    unique: list[BoardRun] = []
    for r in runs:
        n = seen[r.name] = seen.get(r.name, 0) + 1
        unique.append(r if n == 1 else BoardRun(f"{r.name} ({n})", r.planner, r.mode, r.path, r.rows, r.rollouts))
    return unique
