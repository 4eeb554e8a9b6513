"""Closed-loop scenarios from data paths (every recording under each path, cut and tagged)."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

from tqdm import tqdm

from diffplan.errors import DataError
from diffplan.scenario.datatypes import Scenario
from diffplan.scenario.extraction import ExtractionConfig, extract_scenarios
from diffplan.scenario.loaders import find_recordings, get_loader


def load_scenarios(paths: Sequence[Path], fmt: str | None = None, cfg: ExtractionConfig = ExtractionConfig(),
                   ids: Sequence[str] | None = None, progress: bool = True,
                   skipped: list[str] | None = None) -> list[Scenario]:
    """Every closed-loop scenario of the recordings under ``paths`` (only ``ids`` when given, in
    which case every id must be found). With a ``skipped`` list, a recording that does not load is
    left out and its one-line error appended there; without one, the error is raised."""
    recordings = [rec for p in paths for rec in find_recordings(Path(p), fmt)]
    out: list[Scenario] = []
    for name, rec in tqdm(recordings, desc="loading", disable=not progress, unit="rec"):
        try:
            log = get_loader(name).load_recording(rec)
        except DataError as exc:
            if skipped is None:
                raise
            skipped.append(str(exc))
            continue
        out += extract_scenarios(log, cfg)
    if ids is not None:
        wanted = set(ids)
        found = {s.id for s in out}
        missing = sorted(wanted - found)
        if missing:
            raise DataError(", ".join(str(p) for p in paths), "scenario_ids", missing[0],
                            f"{len(missing)} scenario(s) of the split are not in the data")
        out = [s for s in out if s.id in wanted]
    return out


def per_source(scenarios: Sequence[Scenario], limit: int) -> list[Scenario]:
    """Up to ``limit`` scenarios of each source, each source's spread over types (``round_robin``)."""
    by_source: dict[str, list[Scenario]] = {}
    for s in scenarios:
        by_source.setdefault(s.metadata.source, []).append(s)
    return [s for src in sorted(by_source) for s in round_robin(by_source[src], limit)]


def round_robin(scenarios: Sequence[Scenario], limit: int, first_type: int = 0) -> list[Scenario]:
    """Up to ``limit`` scenarios spread over types: one of each type in turn (types in sorted
    order, starting from the ``first_type``-th, cyclically), ids in order."""
    by_type: dict[str, list[Scenario]] = {}
    for s in sorted(scenarios, key=lambda s: s.id):
        by_type.setdefault(s.metadata.scenario_type, []).append(s)
    types = sorted(by_type)
    if types:
        k = first_type % len(types)
        types = types[k:] + types[:k]
    picked: list[Scenario] = []
    while len(picked) < min(limit, len(scenarios)):
        for t in types:
            if by_type[t] and len(picked) < limit:
                picked.append(by_type[t].pop(0))
    return picked


def validation_recordings(dataset: Path) -> list[tuple[str, Path]]:
    """(format, path) of the recordings a feature cache sent to validation and drew samples from,
    read from its manifest (each chunk file is named after its input's index), so that only those
    recordings need loading."""
    from diffplan.features.dataset import open_manifest

    manifest = open_manifest(dataset, verify=False)
    val = set(manifest.split["recordings"].get("val", []))
    inputs = manifest.options.get("inputs", [])
    wanted: dict[int, tuple[str, Path]] = {}
    for chunk in manifest.chunks:
        if f"{chunk.get('source')}:{chunk.get('recording')}" not in val:
            continue
        index = int(Path(str(chunk["file"])).name.split("_", 1)[0])
        if 0 <= index < len(inputs):
            wanted[index] = (str(inputs[index]["format"]), Path(inputs[index]["path"]))
    return [wanted[i] for i in sorted(wanted)]


def validation_scenarios(data: Sequence[Path], dataset: Path) -> list[Scenario]:
    """The closed-loop scenarios of a feature cache's validation recordings (its split is by
    recording, so none of them was seen in training), sorted by id. Only the validation recordings
    are loaded when the cache names them (a cache built by this version); ``data`` otherwise."""
    from diffplan.errors import DiffplanError
    from diffplan.features.dataset import open_manifest

    split = open_manifest(dataset, verify=False).split
    val = {tuple(r.split(":", 1)) for r in split["recordings"].get("val", [])}
    recordings = validation_recordings(dataset)
    scenarios: list[Scenario] = []
    if recordings:
        for fmt, rec in recordings:
            scenarios += extract_scenarios(get_loader(fmt).load_recording(rec), ExtractionConfig())
    else:
        scenarios = load_scenarios(list(data), progress=False)
    found = [s for s in scenarios if (s.metadata.source, s.metadata.recording) in val]
    if not found:
        raise DiffplanError("no closed-loop scenario (17 s) in the validation recordings "
                            f"({', '.join(sorted(split['recordings'].get('val', []))) or 'none'}); give more data")
    return sorted(found, key=lambda s: s.id)


def spread(scenarios: Sequence[Scenario], limit: int,
           key: Callable[[Scenario], str] = lambda s: s.metadata.source, stagger: bool = False) -> list[Scenario]:
    """Up to ``limit`` scenarios taken from each group (by default each source) in turn, each
    group's spread over types (``round_robin``): a small fixed subset that no single group or type
    fills. ``by_recording`` groups by recording instead. ``stagger``: the i-th group's round robin
    starts at its i-th type, so that a few scenarios per group still cover the types between them
    (without it every group starts at the alphabetically first)."""
    groups: dict[str, list[Scenario]] = {}
    for s in scenarios:
        groups.setdefault(key(s), []).append(s)
    by_group = {g: round_robin(groups[g], limit, i if stagger else 0) for i, g in enumerate(sorted(groups))}
    picked: list[Scenario] = []
    while len(picked) < min(limit, len(scenarios)):
        for g in by_group:
            if by_group[g] and len(picked) < limit:
                picked.append(by_group[g].pop(0))
    return picked


def by_recording(scenario: Scenario) -> str:
    """``spread``'s key for one group per recording (a SUMO network and seed, a log)."""
    return f"{scenario.metadata.source}:{scenario.metadata.recording}"
