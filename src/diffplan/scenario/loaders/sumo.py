"""Format ``sumo``: traffic logs written by :func:`diffplan.scenario.sumo_gen.generate`.

A recording is a folder holding ``sumo_log.npz`` (the native Scenario archive) and
``generation.json``; the archive is read without unpickling and must come from SUMO.
"""

from __future__ import annotations

from pathlib import Path

from diffplan.errors import DataError
from diffplan.scenario.datatypes import Scenario
from diffplan.scenario.io import load_scenario

LOG_NAME = "sumo_log.npz"


def find_recordings(path: Path) -> list[Path]:
    """Every ``sumo_log.npz`` under ``path``; for a file, the log it is (or the one next to it)."""
    path = Path(path)
    if not path.exists():
        raise DataError(path, "path", str(path), "does not exist")
    if path.is_file():
        log = path if path.name == LOG_NAME else path.parent / LOG_NAME
        return [log] if log.is_file() else []
    # hidden folders are a generator's unfinished staging area, never a recording
    return sorted(log for log in path.rglob(LOG_NAME)
                  if not any(part.startswith(".") for part in log.relative_to(path).parts))


def load_recording(path: Path) -> Scenario:
    """The whole log of one recording (its ``sumo_log.npz`` or the folder holding it)."""
    path = Path(path)
    if path.is_dir():
        path = path / LOG_NAME
    if not path.is_file():
        raise DataError(path, "file", path.name, "SUMO log not found")
    scenario = load_scenario(path)
    if scenario.metadata.source != "sumo":
        raise DataError(path, "metadata.source", scenario.metadata.source, "not a SUMO log")
    return scenario
