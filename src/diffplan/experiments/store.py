"""Results per cell and mode as JSON files keyed by a hash of everything that determines them.

    STORE/<key[:2]>/<key>.json   {"format", "key", "spec", "labels", "payload", "payload_sha256"}

``key`` = sha256 of the canonical JSON of the cell's spec in one mode (``Cell.spec(mode)``), the
benchmark (data fingerprint, scenario ids, sim settings) and the code-relevant versions
(``versions()``). A finished entry is never recomputed; a changed spec, benchmark or version
gives another key and so is computed anew. An entry that does not parse, names another key or
whose payload does not match its checksum is reported and treated as absent (recomputed), never
trusted. Writes go to a temporary file renamed into place, so an interrupted run leaves only
whole entries and resumes where it stopped.
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

FORMAT = "diffplan-experiment-result/1"
#: bump when the meaning of a stored result changes without any spec or version changing
STORE_VERSION = 1


def canonical(data: Any) -> str:
    return json.dumps(data, sort_keys=True, separators=(",", ":"), allow_nan=False)


def digest(data: Any) -> str:
    return hashlib.sha256(canonical(data).encode()).hexdigest()


def versions() -> dict[str, str]:
    """The versions a result depends on: diffplan, torch, numpy, Python, the store itself and the
    feature cache's schema (a feature change retrains every planner)."""
    import numpy
    import torch

    import diffplan
    from diffplan.features.dataset import SCHEMA_VERSION

    return {"diffplan": diffplan.__version__, "torch": torch.__version__, "numpy": numpy.__version__,
            "python": ".".join(platform.python_version_tuple()[:2]), "store": str(STORE_VERSION),
            "features": str(SCHEMA_VERSION)}


def result_key(spec: dict[str, Any], benchmark: dict[str, Any], vers: dict[str, str] | None = None) -> str:
    return digest({"spec": spec, "benchmark": benchmark, "versions": vers if vers is not None else versions()})


@dataclass(frozen=True)
class Entry:
    key: str
    spec: dict[str, Any]
    labels: list[str]
    payload: dict[str, Any]


class ResultStore:
    """The folder of results; ``warn`` receives one line per entry found broken."""

    def __init__(self, root: Path | str, warn: Callable[[str], None] | None = None) -> None:
        self.root = Path(root)
        self.warn = warn

    def path(self, key: str) -> Path:
        return self.root / key[:2] / f"{key}.json"

    def _broken(self, path: Path, why: str) -> None:
        if self.warn is not None:
            self.warn(f"{path}: {why}; recomputing it")

    def get(self, key: str) -> Entry | None:
        """The finished entry of ``key``, or None when absent or not trustworthy."""
        path = self.path(key)
        if not path.is_file():
            return None
        try:
            raw = json.loads(path.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            self._broken(path, f"unreadable ({exc})")
            return None
        fields = ("format", "key", "spec", "labels", "payload", "payload_sha256")
        if not isinstance(raw, dict) or any(f not in raw for f in fields) or raw["format"] != FORMAT:
            self._broken(path, "not a result entry of this format")
            return None
        if raw["key"] != key:
            self._broken(path, f"holds key {str(raw['key'])[:12]}, not its file name's")
            return None
        if not isinstance(raw["payload"], dict) or digest(raw["payload"]) != raw["payload_sha256"]:
            self._broken(path, "payload checksum mismatch (corrupted or edited)")
            return None
        return Entry(key, raw["spec"], list(raw["labels"]), raw["payload"])

    def put(self, key: str, spec: dict[str, Any], labels: list[str], payload: dict[str, Any]) -> Path:
        path = self.path(key)
        path.parent.mkdir(parents=True, exist_ok=True)
        doc = {"format": FORMAT, "key": key, "spec": spec, "labels": sorted(set(labels)), "payload": payload,
               "payload_sha256": digest(payload)}
        tmp = path.parent / f".{path.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}"
        try:
            tmp.write_text(json.dumps(doc, indent=1, sort_keys=True, allow_nan=False))
            os.replace(tmp, path)
        finally:
            if tmp.exists():
                tmp.unlink()
        return path
