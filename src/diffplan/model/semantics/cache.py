"""Stage 2's input: F_sem of every dataset sample, computed once by the frozen LLM.

After alignment the semantic encoder is frozen, so F_sem of a sample never changes: it is computed
once (with the training-time instruction from the expert future) and stored next to the dataset
cache; planner training (M3 / M3*) reads it and never runs the LLM.

    DATA_DIR/semantic/manifest.json   format, the LLM run's digest and path, F_sem width, the
                                      dataset's index sha256, per split: rows and file sha256
    DATA_DIR/semantic/{train,val}.npy (N_split, 128) float32, rows in ``CachedDataset(split)`` order

The directory is written beside and renamed into place. Reading checks the format, that the dataset
is the one it was computed for, the row count and every checksum; anything else raises DataError
asking for ``diffplan llm cache``. ``SemanticDataset`` yields (features, F_sem) pairs that
``collate_semantic`` stacks into a ``SemanticBatch``; the training module unpacks it with ``unpack``.
"""

from __future__ import annotations

import json
import os
import shutil
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor
from torch.utils.data import Dataset

from diffplan.checksum import sha256_file
from diffplan.errors import DataError
from diffplan.features.batch import PlanningBatch, PlanningFeatures, collate

if TYPE_CHECKING:
    from diffplan.features.dataset import CachedDataset

SEMANTIC_DIR = "semantic"
MANIFEST = "manifest.json"
FORMAT = "diffplan-semantic-cache/1"
INSTRUCTIONS = "expert future (training-time rule)"
PROGRESS_EVERY_S = 60.0  #: a progress line at most this often (a pretrained LLM takes minutes per split)
REBUILD = "recompute it with `diffplan llm cache --data DATA_DIR --llm LLM_RUN`"
SPLITS = ("train", "val")


@dataclass(frozen=True)
class SemanticCacheInfo:
    path: Path
    llm_digest: str
    feature_dim: int
    rows: dict[str, int]
    llm_calls: int  # encoder forward calls made to build it (0 when reused)
    reused: bool


def _dataset_index_sha(data_dir: Path) -> str:
    from diffplan.features.dataset import open_manifest

    return str(open_manifest(data_dir, verify=False).data["index_sha256"])


def read_manifest(data_dir: Path | str) -> dict[str, Any]:
    path = Path(data_dir) / SEMANTIC_DIR / MANIFEST
    if not path.is_file():
        raise DataError(path, "manifest", None, f"no semantic feature cache for this dataset; {REBUILD}")
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DataError(path, "manifest", None, f"unreadable ({exc}); {REBUILD}") from exc
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise DataError(path, "format", data.get("format") if isinstance(data, dict) else None,
                        f"not a {FORMAT} manifest; {REBUILD}")
    for key in ("llm_digest", "feature_dim", "dataset_index_sha256", "splits"):
        if key not in data:
            raise DataError(path, key, None, f"missing from the manifest; {REBUILD}")
    return data


def read_semantic(data_dir: Path | str, split: str, rows: int | None = None) -> NDArray[np.float32]:
    """The verified (N_split, D) features of one split."""
    root = Path(data_dir)
    data = read_manifest(root)
    where = root / SEMANTIC_DIR / MANIFEST
    if data["dataset_index_sha256"] != _dataset_index_sha(root):
        raise DataError(where, "dataset_index_sha256", data["dataset_index_sha256"],
                        f"computed for another version of the dataset (stale); {REBUILD}")
    info = data["splits"].get(split)
    if info is None:
        raise DataError(where, f"splits.{split}", None, f"no features for this split; {REBUILD}")
    path = root / SEMANTIC_DIR / f"{split}.npy"
    if not path.is_file() or sha256_file(path) != info["sha256"]:
        raise DataError(path, "sha256", info["sha256"], f"missing or corrupted; {REBUILD}")
    arr = np.load(path, allow_pickle=False)
    if arr.dtype != np.float32 or arr.shape != (info["rows"], data["feature_dim"]):
        raise DataError(path, "shape", list(arr.shape), f"expected ({info['rows']}, {data['feature_dim']}); {REBUILD}")
    if rows is not None and rows != info["rows"]:
        raise DataError(path, "rows", info["rows"], f"the {split} split has {rows} samples; {REBUILD}")
    if not np.isfinite(arr).all():
        raise DataError(path, "values", "non-finite", f"F_sem holds NaN/inf; {REBUILD}")
    return arr


def _usable(root: Path, digest: str) -> bool:
    try:
        data = read_manifest(root)
        if data["llm_digest"] != digest:
            return False
        for split in SPLITS:
            read_semantic(root, split)
    except DataError:
        return False
    return True


def build_semantic_cache(data_dir: Path | str, llm_run: Path | str, batch_size: int = 16, device: str = "cpu",
                         log: Callable[[str], None] | None = None) -> SemanticCacheInfo:
    """F_sem of every sample of both splits by the frozen LLM of ``llm_run`` (reused when the
    cache already holds this LLM's features for this dataset)."""
    from diffplan.features.dataset import CachedDataset, make_loader
    from diffplan.model.semantics.encoder import training_instructions
    from diffplan.model.semantics.run import load_run, run_digest

    root = Path(data_dir)
    digest = run_digest(llm_run)
    out = root / SEMANTIC_DIR
    if _usable(root, digest):
        data = read_manifest(root)
        if log is not None:
            log(f"reusing {out} (same LLM {digest[:12]}, checksums verified)")
        return SemanticCacheInfo(out, digest, int(data["feature_dim"]),
                                 {k: int(v["rows"]) for k, v in data["splits"].items()}, 0, True)
    run = load_run(llm_run, device)
    encoder = run.encoder
    tmp = root / f".{SEMANTIC_DIR}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    tmp.mkdir()
    splits: dict[str, dict[str, Any]] = {}
    calls = 0
    try:
        for split in SPLITS:
            ds = CachedDataset(root, split)
            if ds.cfg != encoder.features_config:
                raise DataError(root, "options.features", str(ds.cfg), "the LLM run was trained on another feature "
                                "config than this dataset's; train it on this dataset")
            rows: list[NDArray[np.float32]] = []
            t0 = shown = time.perf_counter()
            done = 0
            for batch in make_loader(ds, batch_size=batch_size, shuffle=False):
                rows.append(encoder.features(batch.to(device), training_instructions(batch)).cpu().numpy())
                calls += 1
                done += batch.batch_size
                if log is not None and time.perf_counter() - shown >= PROGRESS_EVERY_S:
                    shown = time.perf_counter()
                    log(f"{split}: {done:,} of {len(ds):,} samples, {(shown - t0) / done * 1e3:.0f} ms per sample")
            arr = np.concatenate(rows).astype(np.float32) if rows else np.zeros((0, encoder.feature_dim), np.float32)
            np.save(tmp / f"{split}.npy", arr, allow_pickle=False)
            splits[split] = {"rows": len(arr), "sha256": sha256_file(tmp / f"{split}.npy")}
            if log is not None:
                log(f"{split}: {len(arr)} samples")
        manifest = {"format": FORMAT, "llm_digest": digest, "llm_run": str(Path(llm_run).resolve()),
                    "feature_dim": encoder.feature_dim, "dataset_index_sha256": _dataset_index_sha(root),
                    "instructions": INSTRUCTIONS, "splits": splits}
        (tmp / MANIFEST).write_text(json.dumps(manifest, indent=1))
        old = root / f".{SEMANTIC_DIR}.old-{uuid.uuid4().hex[:8]}"
        if out.exists():
            out.rename(old)
        tmp.rename(out)
        shutil.rmtree(old, ignore_errors=True)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return SemanticCacheInfo(out, digest, encoder.feature_dim, {k: v["rows"] for k, v in splits.items()}, calls,
                             False)


# ----------------------------------------------------------------------------- training-time reading
@dataclass(frozen=True, eq=False)
class SemanticBatch:
    """A ``PlanningBatch`` and the cached F_sem of its samples, semantic (B, 1, D) (one token each)."""

    batch: PlanningBatch
    semantic: Tensor

    @property
    def batch_size(self) -> int:
        return self.batch.batch_size

    def to(self, device: torch.device | str) -> SemanticBatch:
        return SemanticBatch(self.batch.to(device), self.semantic.to(device))


class SemanticDataset(Dataset[tuple[PlanningFeatures, NDArray[np.float32]]]):
    """A ``CachedDataset`` split with its cached F_sem rows (verified on opening)."""

    def __init__(self, base: CachedDataset) -> None:
        self.base = base
        self.features = read_semantic(base.root, base.split, rows=base.split_size)

    def __len__(self) -> int:
        return len(self.base)

    def __getitem__(self, i: int) -> tuple[PlanningFeatures, NDArray[np.float32]]:
        return self.base[i], self.features[int(self.base.positions[i])]


def collate_semantic(samples: list[tuple[PlanningFeatures, NDArray[np.float32]]]) -> SemanticBatch:
    batch = collate([s[0] for s in samples])
    return SemanticBatch(batch, torch.from_numpy(np.stack([s[1] for s in samples]))[:, None, :])


def unpack(batch: PlanningBatch | SemanticBatch) -> tuple[PlanningBatch, Tensor | None]:
    """(planning batch, F_sem (B, 1, D) or None)."""
    if isinstance(batch, SemanticBatch):
        return batch.batch, batch.semantic
    return batch, None
