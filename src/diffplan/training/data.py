"""The Lightning data module: train/val splits of a feature cache (or any two datasets)."""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import lightning as L
import numpy as np
import torch
from lightning.pytorch.utilities import rank_zero_info
from numpy.typing import NDArray
from torch.utils.data import DataLoader, Dataset, Sampler, SequentialSampler

from diffplan.errors import DataError
from diffplan.features.batch import PlanningFeatures, collate
from diffplan.features.perturb import PerturbConfig, perturb_sample


class PerturbedDataset(Dataset[Any]):
    """``base`` with each sample seen from a perturbed current state with probability ``cfg.prob``
    (``features.perturb``; PlanTF's state perturbation). Item ``(epoch, i)`` (from ``EpochSampler``)
    draws from a generator seeded by (seed, epoch, i): the same perturbation whatever the number
    of workers, a new one each epoch; a plain index i counts as epoch 0. A tuple item (features,
    F_sem) keeps its extra parts."""

    def __init__(self, base: Dataset[Any], cfg: PerturbConfig, seed: int = 0) -> None:
        self.base, self.cfg, self.seed = base, cfg, seed % 2**32

    def __len__(self) -> int:
        return len(self.base)  # type: ignore[arg-type]

    def __getitem__(self, key: int | tuple[int, int]) -> Any:
        epoch, i = key if isinstance(key, tuple) else (0, key)
        rng = np.random.default_rng([self.seed, int(epoch), int(i)])
        item = self.base[i]
        if isinstance(item, tuple):
            return (perturb_sample(item[0], rng, self.cfg), *item[1:])
        return perturb_sample(item, rng, self.cfg)


class EpochSampler(Sampler[tuple[int, int]]):
    """The indices of ``inner`` tagged with the epoch: set by Lightning's ``set_epoch`` before each
    epoch (so a resumed run goes on with its own epoch number), else counted per pass."""

    def __init__(self, inner: Sampler[int]) -> None:
        self.inner, self.epoch = inner, 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch
        if callable(getattr(self.inner, "set_epoch", None)):
            self.inner.set_epoch(epoch)  # type: ignore[attr-defined]

    def __len__(self) -> int:
        return len(self.inner)  # type: ignore[arg-type]

    def __iter__(self) -> Iterator[tuple[int, int]]:
        epoch, self.epoch = self.epoch, self.epoch + 1
        return ((epoch, i) for i in self.inner)


class Shuffled(Sampler[int]):
    """A random order of ``range(n)`` drawn from (seed, epoch): Lightning's ``set_epoch`` picks the
    epoch (so a resumed run draws the orders an uninterrupted one would), else each pass counts on."""

    def __init__(self, n: int, seed: int = 0) -> None:
        self.n, self.seed, self.epoch = n, seed % 2**32, 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return self.n

    def __iter__(self) -> Iterator[int]:
        epoch, self.epoch = self.epoch, self.epoch + 1
        return (int(i) for i in np.random.default_rng([self.seed, epoch]).permutation(self.n))


class ResumeSampler(Sampler[Any]):
    """``inner`` whose pass starts part-way when ``drawn()`` (asked as each pass starts) says how many
    of the epoch's items were already trained on: a run resumed from a checkpoint written in the
    middle of an epoch goes on with the batches that epoch had not drawn yet instead of drawing its
    first ones again."""

    def __init__(self, inner: Sampler[Any], drawn: Callable[[], int]) -> None:
        self.inner, self.drawn = inner, drawn

    def set_epoch(self, epoch: int) -> None:
        if callable(getattr(self.inner, "set_epoch", None)):
            self.inner.set_epoch(epoch)  # type: ignore[attr-defined]

    def __len__(self) -> int:
        return len(self.inner)  # type: ignore[arg-type]

    def __iter__(self) -> Iterator[Any]:
        return itertools.islice(iter(self.inner), max(0, int(self.drawn())), None)


#: a start sample: the subject stands now (below this speed) and its expert future travels at
#: least ``START_MIN_TRAVEL_M`` (the scenario extraction's parked-car rule, ``min_travel_m``)
START_MAX_SPEED_MPS = 0.5
START_MIN_TRAVEL_M = 5.0


def start_samples(dataset: Any) -> NDArray[np.bool_]:
    """(N,) the cache split's start samples: standing now, driving off within the horizon. Most
    standing samples stay standing for all 8 s (queues, parked cars: 1-17 % of the standing
    samples of the full real cache move 5 m), which teaches a planner to stay put at a green light."""
    cols = dataset.fields(("ego_state", "ego_future", "ego_future_valid"))
    state, future, valid = cols["ego_state"], cols["ego_future"], cols["ego_future_valid"]
    travel = np.where(valid, np.hypot(future[..., 0], future[..., 1]), 0.0).max(axis=1)
    return np.asarray((state[:, 3] < START_MAX_SPEED_MPS) & (travel >= START_MIN_TRAVEL_M))


class PlanningDataModule(L.LightningDataModule):
    """Batches of ``PlanningFeatures`` collated into ``PlanningBatch``.

    Either ``data_dir`` (a cache written by ``diffplan dataset build``; its ``train`` and ``val``
    splits) or explicit ``train_set`` / ``val_set``. An empty validation split disables validation;
    an empty training split is an error. Shuffling is seeded by (seed, epoch), and a run resumed
    from a checkpoint written mid-epoch goes on with that epoch's remaining batches
    (``ResumeSampler``). ``semantic``: each sample also carries its cached F_sem (``diffplan llm
    cache``), batches are ``SemanticBatch`` (planner M3 / M3*).
    ``perturb``: a probability (PlanTF's other settings) or a ``PerturbConfig``; the training split's
    samples are then perturbed (``PerturbedDataset``, seeded from ``seed``), validation never.
    ``start_repeats`` > 1: every start sample (``start_samples``) of a cache's training split comes
    that many times per epoch (in its chunk's shuffled window), the others once.
    ``sources``: a cache's samples of these source or group names only (``scenario.sources``), in
    both splits; None: every source.
    """

    def __init__(self, data_dir: Path | None = None, batch_size: int = 32, num_workers: int = 0, seed: int = 0,
                 train_set: Dataset[PlanningFeatures] | None = None,
                 val_set: Dataset[PlanningFeatures] | None = None, semantic: bool = False,
                 perturb: float | PerturbConfig = 0.0, start_repeats: int = 1,
                 sources: Sequence[str] | None = None) -> None:
        super().__init__()
        if data_dir is None and train_set is None:
            raise ValueError("PlanningDataModule needs data_dir or train_set")
        self.data_dir = data_dir
        self.batch_size, self.num_workers, self.seed = batch_size, num_workers, seed
        self.train_set: Dataset[Any] | None = train_set
        self.val_set: Dataset[Any] | None = val_set
        self.semantic = semantic
        self.perturb = perturb if isinstance(perturb, PerturbConfig) else PerturbConfig(prob=float(perturb))
        self.start_repeats = start_repeats
        self.sources = None if sources is None else tuple(sources)
        self.num_start_samples: int | None = None

    def setup(self, stage: str | None = None) -> None:
        if self.train_set is None and self.data_dir is not None:
            from diffplan.features.dataset import CachedDataset

            train = self.train_set = CachedDataset(self.data_dir, "train", sources=self.sources)
            val = self.val_set = CachedDataset(self.data_dir, "val", sources=self.sources)
            if train.sources is not None:
                rank_zero_info(f"training sources {', '.join(sorted(train.sources))}: {len(train)} of "
                               f"{train.split_size} training samples, {len(val)} of {val.split_size} "
                               "validation samples")
            if self.semantic:
                from diffplan.model.semantics.cache import SemanticDataset

                self.train_set, self.val_set = SemanticDataset(self.train_set), SemanticDataset(self.val_set)
        if self.train_set is None or len(self.train_set) == 0:  # type: ignore[arg-type]
            raise DataError(self.data_dir or "<train_set>", "split", "train", "no training samples")
        if self.perturb.prob > 0 and not isinstance(self.train_set, PerturbedDataset):
            self.train_set = PerturbedDataset(self.train_set, self.perturb, self.seed)

    def _loader(self, ds: Dataset[Any], shuffle: bool) -> DataLoader[Any]:
        from diffplan.features.dataset import CachedDataset, ChunkShuffleSampler
        from diffplan.model.semantics.cache import SemanticDataset, collate_semantic

        gen = torch.Generator().manual_seed(self.seed)
        inner = ds.base if isinstance(ds, PerturbedDataset) else ds
        base = inner.base if isinstance(inner, SemanticDataset) else inner
        # a cache decodes whole chunks: shuffle chunk by chunk so each is decoded once per epoch
        sampler: Sampler[Any] | None = None
        if shuffle and isinstance(base, CachedDataset):
            repeats = None
            if self.start_repeats > 1:
                starts = start_samples(base)
                self.num_start_samples = int(starts.sum())
                repeats = np.where(starts, self.start_repeats, 1)
                rank_zero_info(f"start samples (standing, then driving off): {self.num_start_samples} of "
                               f"{len(base)}, each {self.start_repeats} times per epoch")
            sampler = ChunkShuffleSampler(base, self.seed, repeats=repeats)
        sized: Any = inner
        if shuffle and sampler is None:
            sampler = Shuffled(len(sized), self.seed)
        if isinstance(ds, PerturbedDataset):  # its samples need the epoch: the same order, tagged
            sampler = EpochSampler(sampler or SequentialSampler(sized))
        if shuffle and sampler is not None:
            per_epoch = math.ceil(len(sampler) / self.batch_size)  # type: ignore[arg-type]
            sampler = ResumeSampler(sampler, lambda: self._resumed_batches(per_epoch) * self.batch_size)
        return DataLoader(ds, batch_size=self.batch_size, sampler=sampler,
                          generator=gen, collate_fn=collate_semantic if isinstance(inner, SemanticDataset) else collate,
                          num_workers=self.num_workers,
                          persistent_workers=self.num_workers > 0)

    def _resumed_batches(self, per_epoch: int) -> int:
        """Batches of the current epoch the trainer has trained on as the epoch's pass starts: 0 on a
        fresh start and at every epoch's start, k after a restore from a checkpoint written k batches
        into an epoch (Lightning has restored its loops by then). Under DDP Lightning's distributed
        sampler wraps ours, and a mid-epoch resume draws the epoch from its start (Lightning warns)."""
        trainer = self.trainer
        if trainer is None or trainer.world_size != 1:
            return 0
        done = int(trainer.fit_loop.epoch_loop.batch_progress.current.completed)
        return done if 0 < done < per_epoch else 0

    def train_dataloader(self) -> DataLoader[Any]:
        assert self.train_set is not None, "setup() first"
        return self._loader(self.train_set, shuffle=True)

    def val_dataloader(self) -> DataLoader[Any] | list[Any]:
        if self.val_set is None or len(self.val_set) == 0:  # type: ignore[arg-type]
            return []
        return self._loader(self.val_set, shuffle=False)
