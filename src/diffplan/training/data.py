"""The Lightning data module: train/val splits of a feature cache (or any two datasets)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import lightning as L
import torch
from torch.utils.data import DataLoader, Dataset

from diffplan.errors import DataError
from diffplan.features.batch import PlanningFeatures, collate


class PlanningDataModule(L.LightningDataModule):
    """Batches of ``PlanningFeatures`` collated into ``PlanningBatch``.

    Either ``data_dir`` (a cache written by ``diffplan dataset build``; its ``train`` and ``val``
    splits) or explicit ``train_set`` / ``val_set``. An empty validation split disables validation;
    an empty training split is an error. Shuffling is seeded. ``semantic``: each sample also carries
    its cached F_sem (``diffplan llm cache``), batches are ``SemanticBatch`` (planner M3 / M3*).
    """

    def __init__(self, data_dir: Path | None = None, batch_size: int = 32, num_workers: int = 0, seed: int = 0,
                 train_set: Dataset[PlanningFeatures] | None = None,
                 val_set: Dataset[PlanningFeatures] | None = None, semantic: bool = False) -> None:
        super().__init__()
        if data_dir is None and train_set is None:
            raise ValueError("PlanningDataModule needs data_dir or train_set")
        self.data_dir = data_dir
        self.batch_size, self.num_workers, self.seed = batch_size, num_workers, seed
        self.train_set: Dataset[Any] | None = train_set
        self.val_set: Dataset[Any] | None = val_set
        self.semantic = semantic

    def setup(self, stage: str | None = None) -> None:
        if self.train_set is None and self.data_dir is not None:
            from diffplan.features.dataset import CachedDataset

            self.train_set = CachedDataset(self.data_dir, "train")
            self.val_set = CachedDataset(self.data_dir, "val")
            if self.semantic:
                from diffplan.model.semantics.cache import SemanticDataset

                self.train_set, self.val_set = SemanticDataset(self.train_set), SemanticDataset(self.val_set)
        if self.train_set is None or len(self.train_set) == 0:  # type: ignore[arg-type]
            raise DataError(self.data_dir or "<train_set>", "split", "train", "no training samples")

    def _loader(self, ds: Dataset[Any], shuffle: bool) -> DataLoader[Any]:
        from diffplan.features.dataset import CachedDataset, ChunkShuffleSampler
        from diffplan.model.semantics.cache import SemanticDataset, collate_semantic

        gen = torch.Generator().manual_seed(self.seed)
        base = ds.base if isinstance(ds, SemanticDataset) else ds
        # a cache decodes whole chunks: shuffle chunk by chunk so each is decoded once per epoch
        sampler = ChunkShuffleSampler(base, self.seed) if shuffle and isinstance(base, CachedDataset) else None
        return DataLoader(ds, batch_size=self.batch_size, shuffle=shuffle and sampler is None, sampler=sampler,
                          generator=gen, collate_fn=collate_semantic if isinstance(ds, SemanticDataset) else collate,
                          num_workers=self.num_workers,
                          persistent_workers=self.num_workers > 0)

    def train_dataloader(self) -> DataLoader[Any]:
        assert self.train_set is not None, "setup() first"
        return self._loader(self.train_set, shuffle=True)

    def val_dataloader(self) -> DataLoader[Any] | list[Any]:
        if self.val_set is None or len(self.val_set) == 0:  # type: ignore[arg-type]
            return []
        return self._loader(self.val_set, shuffle=False)
