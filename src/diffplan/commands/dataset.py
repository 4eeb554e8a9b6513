"""``diffplan dataset build``: the cached training dataset, with a progress bar and a report."""

from __future__ import annotations

import argparse

from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from diffplan.evaluation.report import wide_console
from diffplan.features.dataset import SPLITS, Manifest, build_dataset
from diffplan.scenario.augmentation import BEHAVIOURS
from diffplan.scenario.datatypes import DT


def _tables(manifest: Manifest, console: Console) -> None:
    data = manifest.data
    by_split = data.get("per_split_source", {})
    report = data.get("augmentation_report", {})
    aug = manifest.options.get("augmentation", {})
    src = Table(title=f"{manifest.num_samples} samples in {manifest.path.parent} "
                      f"(augment={manifest.options['augment']}, radius={manifest.options['radius_m']:g} m, "
                      f"subjects={aug.get('subjects', 'designated')})")
    kinds = ("original", "augmented", "every-vehicle")
    for col in ("source", "samples", *kinds, *SPLITS):
        src.add_column(col, justify="left" if col == "source" else "right")
    rule = data.get("per_source_rule_split", {})

    def kind_count(source: str, kind: str) -> int:
        return sum(rule.get(source, {}).get(kind, {}).values())

    for source, n in manifest.per_source.items():
        src.add_row(source, str(n), *(str(kind_count(source, k)) for k in kinds),
                    *(str(by_split.get(sp, {}).get(source, 0)) for sp in SPLITS))
    src.add_row("[b]total[/b]", f"[b]{manifest.num_samples}[/b]",
                *(str(sum(kind_count(s, k) for s in manifest.per_source)) for k in kinds),
                *(str(manifest.per_split[sp]) for sp in SPLITS))
    console.print(src)
    beh = Table(title="augmented samples per behaviour (a sample counts for each behaviour it shows)")
    beh.add_column("behaviour")
    beh.add_column("samples", justify="right")
    for b in BEHAVIOURS:
        beh.add_row(b, str(manifest.per_behaviour.get(b, 0)))
    console.print(beh)
    rejected = ", ".join(f"{k} {v}" for k, v in report.get("rejected", {}).items())
    console.print(f"augmentation candidates screened: {report.get('candidates', 0)}; rejected by filter: {rejected}")
    split = manifest.split
    for sp in SPLITS:
        console.print(f"{sp} recordings: {', '.join(split['recordings'][sp]) or '-'}")
    for note in split.get("notes", []):
        console.print(f"note: {note}")
    for bad in data.get("skipped", []):
        console.print(f"[yellow]skipped[/yellow] {escape(bad['error'])}")


def build_cmd(args: argparse.Namespace) -> int:
    console = wide_console()
    columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn())
    with Progress(*columns, console=console, transient=True) as bar:
        task = bar.add_task("recordings", total=None)

        def on_progress(done: int, total: int, recording: str) -> None:
            bar.update(task, completed=done, total=total, description=f"built {recording}")

        min_future = None if args.min_future is None else round(args.min_future / DT)
        manifest = build_dataset(args.data, args.output, augment=args.augment, radius=args.radius, fmt=args.fmt,
                                 seed=args.seed, sample_every=args.sample_every, progress=on_progress,
                                 log=console.print, subjects=args.subjects, min_future_steps=min_future,
                                 workers=args.workers, skip_bad=args.skip_bad)
    _tables(manifest, console)
    console.print(f"manifest: {manifest.path}")
    return 0


__all__ = ["build_cmd"]
