"""``diffplan board``: a static HTML site over evaluation and experiment outputs.

The site opens from disk (``file://``) and works offline: every page is plain HTML with one
script and one style sheet shipped with the package, and the data is written as JavaScript files
that the pages include with ``<script src>`` (browsers refuse ``fetch`` of local files). Nothing
is loaded from the network, and run files are never trusted as HTML: the script writes every
text with ``textContent``.

    board/index.html              every scenario × run: score, each metric, what zeroed it;
                                  sortable, filterable by type, source, run, failed metric
    board/paired.html             two runs on the scenarios they share: the paired bootstrap of
                                  B − A (as ``diffplan compare``) and the scenarios by |B − A|
    board/scenarios/<id>.html     one scenario: every run's metrics and failure reasons, and the
                                  recorded rollouts side by side (map, agents, ego, plan,
                                  candidates) with a time slider
    board/data/*.js               the numbers the pages show
    board/assets/board.{js,css}
"""

from __future__ import annotations

import html
import json
import os
import shutil
from collections.abc import Sequence
from dataclasses import dataclass
from importlib import resources
from itertools import combinations
from pathlib import Path
from typing import Any

from diffplan.board.load import BoardRun, read_runs
from diffplan.errors import DataError
from diffplan.evaluation import rollout
from diffplan.evaluation.stats import bootstrap_mean, paired_difference
from diffplan.metrics import CLS_METRICS

FORMAT = "diffplan.board/1"


@dataclass(frozen=True)
class BoardSummary:
    """What ``build_board`` wrote: the site's folder and its counts."""

    out: Path
    runs: int
    scenarios: int
    rollouts: int
    pages: int
    warnings: tuple[str, ...] = ()  # records that could not be read (left out of their pages)


def _js(name: str, data: Any) -> str:
    """``window.<name> = <data>;`` safe inside a script file: no ``</script>``, no HTML comment."""
    text = json.dumps(data, separators=(",", ":"), allow_nan=False, ensure_ascii=True)
    return f"window.{name} = " + text.replace("</", "<\\/").replace("<!--", "<\\!--") + ";\n"


def _write(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)


def _page(title: str, depth: int, scripts: Sequence[str], page: str) -> str:
    """A page: the board's style, its data scripts, then the board script, which draws ``page``.
    The content security policy admits the site's own files only: no request leaves the disk."""
    up = "../" * depth
    tags = "\n".join(f'<script src="{up}{html.escape(s)}"></script>' for s in (*scripts, "assets/board.js"))
    return f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8">
<meta http-equiv="Content-Security-Policy" content="default-src 'none'; script-src 'self'; style-src 'self'; \
img-src 'self' data:">
<title>{html.escape(title)}</title>
<link rel="stylesheet" href="{up}assets/board.css"></head>
<body data-page="{page}">
<nav><a href="{up}index.html">scenarios</a> · <a href="{up}paired.html">paired</a></nav>
<main id="app"></main>
{tags}
</body></html>
"""


def _metric_names(runs: Sequence[BoardRun]) -> list[str]:
    names = list(CLS_METRICS)
    for r in runs:
        for row in r.rows:
            names += [m for m in row.metrics if m not in names]
    return names


def _failed_by(failure: str) -> str:
    """The metric (or ``planner``, ``metrics``, ``scenario``) named before the colon of a failure."""
    return failure.split(":", 1)[0].strip() if failure else ""


def _index(runs: Sequence[BoardRun], metrics: Sequence[str]) -> dict[str, Any]:
    scenarios: dict[str, dict[str, Any]] = {}
    rows: list[dict[str, Any]] = []
    for k, run in enumerate(runs):
        for row in run.rows:
            s = scenarios.setdefault(row.scenario_id, {"id": row.scenario_id, "type": row.scenario_type,
                                                       "source": row.source,
                                                       "page": f"scenarios/{rollout.safe_name(row.scenario_id)}.html"})
            s["type"] = s["type"] or row.scenario_type
            s["source"] = s["source"] or row.source
            rows.append({"scenario": row.scenario_id, "run": k, "score": row.score,
                         "metrics": [row.metrics.get(m) for m in metrics], "failure": row.failure,
                         "zeroed_by": _failed_by(row.failure),
                         "rollout": run.rollout_path(row.scenario_id) is not None})
    runs_out = []
    for run in runs:
        ci = bootstrap_mean([r.score for r in run.rows])
        runs_out.append({"name": run.name, "planner": run.planner, "mode": run.mode, "path": run.path,
                         "n": ci.n, "score": ci.mean, "low": ci.low, "high": ci.high})
    pairs: dict[str, Any] = {}
    for a, b in combinations(range(len(runs)), 2):
        pc = paired_difference({r.scenario_id: r.score for r in runs[a].rows},
                               {r.scenario_id: r.score for r in runs[b].rows})
        d = pc.difference
        pairs[f"{a},{b}"] = {"n": d.n, "mean": d.mean if d.n else None, "low": d.low if d.n else None,
                             "high": d.high if d.n else None, "better": pc.better, "worse": pc.worse,
                             "same": pc.same, "only_a": len(pc.only_a), "only_b": len(pc.only_b)}
    return {"format": FORMAT, "metrics": list(metrics), "runs": runs_out,
            "scenarios": sorted(scenarios.values(), key=lambda s: s["id"]), "rows": rows, "pairs": pairs}


def _scenario_data(sid: str, runs: Sequence[BoardRun], metrics: Sequence[str],
                   warnings: list[str]) -> tuple[dict[str, Any], int]:
    """A scenario page's data; a record that cannot be read is left out, its error in ``warnings``
    and on the page (the rest of the board is still built)."""
    results, records, unreadable = [], [], []
    for k, run in enumerate(runs):
        row = next((r for r in run.rows if r.scenario_id == sid), None)
        if row is None:
            continue
        results.append({"run": k, "score": row.score, "metrics": [row.metrics.get(m) for m in metrics],
                        "failure": row.failure, "reasons": row.reasons})
        path = run.rollout_path(sid)
        if path is None:
            continue
        try:
            rec = rollout.read(path)
            if rec.scenario_id != sid:
                raise DataError(path, "scenario_id", rec.scenario_id, f"the record of another scenario (not {sid})")
        except DataError as exc:
            warnings.append(str(exc))
            unreadable.append({"run": k, "error": str(exc)})
            continue
        records.append({"run": k, **rollout.as_dict(rec)})
    return {"id": sid, "results": results, "rollouts": records, "unreadable": unreadable}, len(records)


def build_board(inputs: Sequence[str | Path], out: str | Path) -> BoardSummary:
    """Write the board of the runs in ``inputs`` (evaluation or experiment folders) into ``out``."""
    out = Path(out)
    runs = read_runs(inputs)
    metrics = _metric_names(runs)
    index = _index(runs, metrics)
    assets = resources.files("diffplan.board") / "static"
    for name in ("board.js", "board.css"):
        _write(out / "assets" / name, (assets / name).read_text(encoding="utf-8"))
    _write(out / "data" / "index.js", _js("BOARD_INDEX", index))
    _write(out / "index.html", _page("diffplan board: scenarios", 0, ["data/index.js"], "index"))
    _write(out / "paired.html", _page("diffplan board: paired", 0, ["data/index.js"], "paired"))
    stale = out / "scenarios"
    if stale.is_dir():  # pages of scenarios no longer on the board would link to nothing
        shutil.rmtree(stale)
    shutil.rmtree(out / "data" / "scn", ignore_errors=True)
    recorded, warnings = 0, list[str]()
    for s in index["scenarios"]:
        name = rollout.safe_name(s["id"])
        data, n = _scenario_data(s["id"], runs, metrics, warnings)
        recorded += n
        _write(out / "data" / "scn" / f"{name}.js", _js("BOARD_SCENARIO", data))
        _write(out / s["page"], _page(f"diffplan board: {s['id']}", 1, ["data/index.js", f"data/scn/{name}.js"],
                                      "scenario"))
    return BoardSummary(out, len(runs), len(index["scenarios"]), recorded, 2 + len(index["scenarios"]), tuple(warnings))
