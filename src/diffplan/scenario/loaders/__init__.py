"""Loader registry: one adapter per data format behind a narrow interface.

A loader module exposes two functions and imports its format-specific libraries lazily:

- ``find_recordings(path: Path) -> list[Path]``: the recordings under a dataset root, or the one
  recording that ``path`` is (a folder or a file inside it);
- ``load_recording(path: Path) -> Scenario``: one whole recording as a Scenario (a "log").

Detection looks only at file names, never parses content, so it is cheap and safe.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol, cast

from diffplan.errors import DataError
from diffplan.scenario.datatypes import Scenario


class LoaderModule(Protocol):
    def find_recordings(self, path: Path) -> list[Path]: ...

    def load_recording(self, path: Path) -> Scenario: ...


@dataclass(frozen=True)
class LoaderSpec:
    name: str
    module: str
    detect: Callable[[Path], bool]
    description: str


def _has(path: Path, pattern: str, depth: int = 3) -> bool:
    """A file named like ``pattern`` is ``path``, beside it, or up to ``depth`` folders below it."""
    if path.is_file():
        return path.match(pattern) or any(True for _ in path.parent.glob(pattern))
    return any(any(True for _ in path.glob("*/" * d + pattern)) for d in range(depth + 1))


def _detect_tafbw(p: Path) -> bool:
    return _has(p, "vehicle_tracks_*.csv")


def _detect_scenarionet(p: Path) -> bool:
    return _has(p, "sd_*.pkl")


def _detect_av2_forecasting(p: Path) -> bool:
    return _has(p, "scenario_*.parquet")


def _detect_av2_sensor(p: Path) -> bool:
    return _has(p, "city_SE3_egovehicle.feather")


def _detect_sumo(p: Path) -> bool:
    return _has(p, "sumo_log.npz")


def _detect_commonroad(p: Path) -> bool:
    return _has(p, "*.cr.xml.gz") or _has(p, "*.cr.xml")


_REGISTRY: dict[str, LoaderSpec] = {}


def register(spec: LoaderSpec) -> None:
    _REGISTRY[spec.name] = spec


for _spec in (
    LoaderSpec("tafbw", "diffplan.scenario.loaders.tafbw", _detect_tafbw,
               "TAF-BW / INTERACTION CSV tracks + Lanelet2 .osm map (+ signal phases and KML)"),
    LoaderSpec("scenarionet", "diffplan.scenario.loaders.scenarionet", _detect_scenarionet,
               "ScenarioNet pickles (nuScenes, Waymo, ...), read through a restricted unpickler"),
    LoaderSpec("av2-forecasting", "diffplan.scenario.loaders.av2", _detect_av2_forecasting,
               "Argoverse 2 motion-forecasting parquet + map JSON"),
    LoaderSpec("av2-sensor", "diffplan.scenario.loaders.av2_sensor", _detect_av2_sensor,
               "Argoverse 2 sensor-log annotations + ego poses + map JSON"),
    LoaderSpec("sumo", "diffplan.scenario.loaders.sumo", _detect_sumo,
               "SUMO traffic logged by `diffplan data generate-sumo`"),
    LoaderSpec("commonroad", "diffplan.scenario.loaders.commonroad", _detect_commonroad,
               "CommonRoad 2020a scenario windows (SinD, highD, exiD) + solutions, via commonroad-io"),
):
    register(_spec)


ALIASES = {"nuscenes": "scenarionet"}  #: older format names still accepted by --format


def loader_names() -> list[str]:
    return list(_REGISTRY)


def canonical_format(name: str) -> str:
    """The registry name of a format name or alias (unknown names pass through unchanged)."""
    return ALIASES.get(name, name)


def get_loader(name: str) -> LoaderModule:
    name = canonical_format(name)
    if name not in _REGISTRY:
        raise DataError("<format>", "format", name, f"unknown format; known: {', '.join(_REGISTRY)}")
    return cast(LoaderModule, importlib.import_module(_REGISTRY[name].module))


def detect_formats(path: Path) -> list[str]:
    """Every format found under ``path`` (a dataset root may hold several)."""
    path = Path(path)
    if not path.exists():
        raise DataError(path, "path", str(path), "does not exist")
    return [name for name, spec in _REGISTRY.items() if spec.detect(path)]


def find_recordings(path: Path, fmt: str | None = None) -> list[tuple[str, Path]]:
    """(format, recording path) for every recording under ``path``, in a stable order."""
    path = Path(path)
    formats = [canonical_format(fmt)] if fmt else detect_formats(path)
    if not formats:
        raise DataError(path, "format", "?", "no known data format found; pass --format "
                        f"({', '.join(_REGISTRY)})")
    found: list[tuple[str, Path]] = []
    for name in formats:
        found += [(name, rec) for rec in sorted(_find(name, path, depth=2))]
    if fmt and not found:  # an explicit format that finds nothing is a mistake, not an empty dataset
        raise DataError(path, "--format", fmt, "no recording of this format here" if path.exists()
                        else "the path does not exist")
    return found


def _find(name: str, path: Path, depth: int) -> list[Path]:
    """The loader's own search, or, on a mixed root where it finds nothing, its search in the
    sub-folders that hold its format."""
    recs = get_loader(name).find_recordings(path)
    if recs or depth == 0 or not path.is_dir():
        return recs
    spec = _REGISTRY[name]
    return [r for sub in sorted(p for p in path.iterdir() if p.is_dir() and spec.detect(p))
            for r in _find(name, sub, depth - 1)]


def iter_logs(paths: list[Path], fmt: str | None = None) -> Iterator[Scenario]:
    """Load every recording under the given paths, one validated Scenario per recording."""
    for p in paths:
        for name, rec in find_recordings(Path(p), fmt):
            yield get_loader(name).load_recording(rec)


def load_logs(paths: list[Path], fmt: str | None = None) -> list[Scenario]:
    return list(iter_logs(paths, fmt))
