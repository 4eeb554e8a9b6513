"""Planner weights that ship with the package, named ``pretrained:NAME`` wherever a checkpoint goes.

``diffplan evaluate --checkpoint pretrained:sumo-tiny`` drives them, ``--set
init_from=pretrained:sumo-tiny`` fine-tunes from them, and ``diffplan demo`` starts from them. Each
is one ``.safetensors`` file in ``diffplan/assets`` (the model config and a digest of the tensors in
its metadata, as every run's weights) beside a provenance record ``<file>.json``: the command and
the data that trained it, the commit, its training figures and the file's sha256, which is checked
before the weights are read.

Only weights trained on data the project generates itself (SUMO traffic on SUMO's own and
``netgenerate``'s networks) may ship: the shared real-driving data is for research use and is never
redistributed, nor is anything trained on it.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

from diffplan.checksum import sha256_file
from diffplan.errors import CheckpointError

PREFIX = "pretrained:"
#: name -> weights file in diffplan/assets
SHIPPED = {"sumo-tiny": "planner-sumo-tiny.safetensors"}


@dataclass(frozen=True)
class Pretrained:
    """A shipped planner: its weights file and what trained it."""

    name: str
    weights: Path
    provenance: dict[str, Any]

    @property
    def record(self) -> Path:
        """The provenance record beside the weights."""
        return record_of(self.weights)


def record_of(weights: Path) -> Path:
    return weights.with_name(weights.name + ".json")


def _assets() -> Path:
    return Path(str(resources.files("diffplan") / "assets"))


def load(name: str) -> Pretrained:
    """The shipped planner ``name``, its file verified against its provenance record."""
    if name not in SHIPPED:
        raise CheckpointError(f"{PREFIX}{name}: no such shipped planner (shipped: {', '.join(sorted(SHIPPED))})")
    weights = _assets() / SHIPPED[name]
    record = record_of(weights)
    if not weights.is_file() or not record.is_file():
        raise CheckpointError(f"{PREFIX}{name}: {weights} or its record {record.name} is missing from the "
                              "installed package")
    try:
        provenance = json.loads(record.read_text())
    except (ValueError, UnicodeDecodeError) as exc:
        raise CheckpointError(f"{record}: not a JSON record ({exc})") from None
    if not isinstance(provenance, dict) or not isinstance(provenance.get("sha256"), str):
        raise CheckpointError(f"{record}: field sha256 missing (the record must be a JSON object holding it)")
    digest = sha256_file(weights)
    if digest != provenance["sha256"]:
        raise CheckpointError(f"{weights}: sha256 {digest} does not match its record's {provenance['sha256']}: "
                              "the file is corrupted")
    return Pretrained(name, weights, provenance)


def resolve(path: str | Path) -> Path:
    """``pretrained:NAME`` -> the verified weights file of that shipped planner; any other path as it is."""
    text = str(path)
    if text.startswith(PREFIX):
        return load(text.removeprefix(PREFIX)).weights
    return Path(path)
