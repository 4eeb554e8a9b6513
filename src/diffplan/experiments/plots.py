"""PNG plots: score vs runtime per planning step (LLM schedules, scheduler settings) and score vs
screening radius (augmentation), ours (mean ± std over seeds) beside the paper's numbers; the
generalisation table's training group x test group heat map (ours only: the paper has none)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from diffplan.evaluation.stats import mean_std
from diffplan.experiments.cells import RADII, TableDef
from diffplan.experiments.tables import MODE_TITLE, RowValues, collect, group_seed_scores, test_groups

if TYPE_CHECKING:
    from diffplan.experiments.runner import Outcome


def _mean_err(values: Sequence[float | None]) -> tuple[float, float]:
    mean, std = mean_std([v for v in values if v is not None])
    return mean, 0.0 if std is None else std


def score_vs_runtime(rows: Sequence[RowValues], path: Path, title: str) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ours, paper) = plt.subplots(1, 2, figsize=(11, 4.2))
    for r in rows:
        x, xe = _mean_err(r.values("step_ms_mean"))
        y, ye = _mean_err(r.values("score"))
        ours.errorbar(x, y, xerr=xe, yerr=ye, fmt="o", capsize=3)
        ours.annotate(r.variant, (x, y), textcoords="offset points", xytext=(5, 4), fontsize=8)
        if r.paper is not None and r.paper[1] is not None:
            paper.plot(r.paper[1], r.paper[0], "s", color="grey")
            paper.annotate(r.variant, (r.paper[1], r.paper[0]), textcoords="offset points", xytext=(5, 4), fontsize=8)
    ours.set(title="diffplan (this benchmark)", xlabel="runtime per planning step (ms, mean)", ylabel="score")
    paper.set(title="paper (nuPlan Hard20)", xlabel="runtime (ms)", ylabel="score")
    for ax in (ours, paper):
        ax.grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def score_vs_radius(rows: Sequence[RowValues], path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    by_variant = {r.variant: r for r in rows}
    sweep = [(rad, by_variant[f"r={rad:g}"]) for rad in RADII if f"r={rad:g}" in by_variant]
    fig, ax = plt.subplots(figsize=(6, 4.2))
    stats = [_mean_err(r.values("score")) for _, r in sweep]
    ax.errorbar([rad for rad, _ in sweep], [m for m, _ in stats], yerr=[e for _, e in stats], fmt="o-", capsize=3,
                label="diffplan (mean ± std over seeds)")
    paper = [(rad, r.paper[0]) for rad, r in sweep if r.paper is not None]
    ax.plot([p[0] for p in paper], [p[1] for p in paper], "s--", color="grey", label="paper (nuPlan Hard20)")
    ax.set(xlabel="screening radius r (m)", ylabel="score (CLS-R)", title="M1: score vs screening radius")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def generalization_heatmap(rows: Sequence[RowValues], path: Path, title: str) -> Path:
    """Training group (rows) x test group (columns): the mean score over seeds, written in each
    cell; one panel per closed-loop mode."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    modes = list(dict.fromkeys(r.mode for r in rows))
    fig, axes = plt.subplots(1, len(modes), figsize=(5.5 * len(modes), 4.2), squeeze=False)
    for ax, mode in zip(axes[0], modes, strict=True):
        mine = [r for r in rows if r.mode == mode and not r.absent]
        groups = [g for g, _ in test_groups(mine)]
        grid = np.full((len(mine), len(groups)), np.nan)
        for i, r in enumerate(mine):
            for j, g in enumerate(groups):
                kept = [v for v in group_seed_scores(r, g) if v is not None]
                if kept:
                    grid[i, j] = float(np.mean(kept))
        image = ax.imshow(grid, vmin=0, vmax=100, cmap="viridis", aspect="auto")
        for (i, j), v in np.ndenumerate(grid):
            if np.isfinite(v):
                ax.text(j, i, f"{v:.1f}", ha="center", va="center", color="white" if v < 60 else "black", fontsize=9)
        ax.set_xticks(range(len(groups)), groups)
        ax.set_yticks(range(len(mine)), [r.variant for r in mine])
        ax.set(xlabel="test scenarios from", ylabel="trained on", title=MODE_TITLE.get(mode, mode))
        fig.colorbar(image, ax=ax, label="score")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_plots(table: TableDef, outcomes: Sequence[Outcome], out: Path,
                absent: Mapping[str, str] | None = None) -> list[Path]:
    rows = collect(table, outcomes, absent)
    if table.columns == "groups":
        return [generalization_heatmap(rows, out / f"{table.name}_heatmap.png", table.title)]
    if table.columns == "runtime":
        return [score_vs_runtime(rows, out / f"{table.name}_score_vs_runtime.png", table.title)]
    if table.name == "augmentation":
        return [score_vs_radius(rows, out / f"{table.name}_score_vs_radius.png")]
    return []
