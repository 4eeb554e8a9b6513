"""The on-disk training cache and the PyTorch Dataset that streams it.

Layout of a cache directory ``DIR``:

- ``DIR/chunks/NNNN_KKK.npz``: up to ``chunk_size`` samples of one recording, one stacked array per
  ``PlanningFeatures`` field (read with ``allow_pickle=False``);
- ``DIR/samples.json``: per-sample metadata (id, source, recording, subject, step, time, augmented,
  behaviours, split, chunk, row);
- ``DIR/manifest.json``: schema version, ``num_samples``, counts per source / behaviour / split, the
  options used (including a fingerprint of the input files), the split rule and its result, the
  augmentation report, and the sha256 of every chunk and of ``samples.json``.

A cache is *usable* only if its schema version and options match and every checksum verifies.
``build_dataset`` reuses a usable cache and rebuilds anything else; it writes into a temporary
directory beside ``DIR`` and renames it into place, so a crash never leaves a half-written cache.
``CachedDataset`` refuses (DataError) a cache that is corrupted or of another schema.

Train/val split, by recording so that no log is on both sides: per source, recordings sorted by
name, every 4th (index 3, 7, ...) goes to val; a source with 2 or 3 recordings sends its last one
to val; a source with a single recording (e.g. one SUMO seed) stays in train, and the manifest
says so in ``split.notes``.
"""

from __future__ import annotations

import json
import os
import shutil
import uuid
from collections import Counter, OrderedDict
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any, cast

import numpy as np
from numpy.typing import NDArray
from torch.utils.data import DataLoader, Dataset, Sampler

from diffplan.checksum import sha256_file
from diffplan.errors import NPY_READ_ERRORS, DataError
from diffplan.features.batch import FeatureConfig, PlanningBatch, PlanningFeatures, collate
from diffplan.features.builder import features_from_scenario
from diffplan.scenario.augmentation import (
    BEHAVIOURS,
    AugmentationReport,
    AugmentConfig,
    Mode,
    SubjectRule,
    combine,
    plan_samples,
    recenter,
)
from diffplan.scenario.datatypes import FUTURE_STEPS
from diffplan.scenario.loaders import find_recordings, get_loader
from diffplan.scenario.sources import resolve_sources

SCHEMA_VERSION = 2  #: 2: the ego steering feature follows the simulator's logged-state rule
MANIFEST = "manifest.json"
INDEX = "samples.json"
CHUNK_DIR = "chunks"
SPLITS = ("train", "val")
VAL_EVERY = 4
SPLIT_RULE = ("per source, recordings sorted by name; every 4th (index 3, 7, ...) to val; a source with 2-3 "
              "recordings sends its last to val; a source with one recording stays in train")
REBUILD = "rebuild it with `diffplan dataset build`"
_FIELDS = tuple(f.name for f in fields(PlanningFeatures))

Progress = Callable[[int, int, str], None]


@dataclass(frozen=True)
class Manifest:
    """The parsed ``manifest.json`` (``data`` is the whole document; the fields are shortcuts)."""

    path: Path
    schema_version: int
    num_samples: int
    per_source: dict[str, int]
    per_behaviour: dict[str, int]
    per_split: dict[str, int]
    options: dict[str, Any]
    data: dict[str, Any]

    @property
    def chunks(self) -> list[dict[str, Any]]:
        return list(self.data["chunks"])

    @property
    def split(self) -> dict[str, Any]:
        return dict(self.data["split"])


# ------------------------------------------------------------------ split

def split_recordings(recordings: Sequence[tuple[str, str]]) -> tuple[dict[tuple[str, str], str], list[str]]:
    """(source, recording) -> "train" | "val" by SPLIT_RULE, and notes on single-recording sources."""
    out: dict[tuple[str, str], str] = {}
    notes: list[str] = []
    by_source: dict[str, list[str]] = {}
    for source, rec in recordings:
        by_source.setdefault(source, [])
        if rec not in by_source[source]:
            by_source[source].append(rec)
    for source, recs in sorted(by_source.items()):
        names = sorted(recs)
        val = {names[i] for i in range(len(names)) if i % VAL_EVERY == VAL_EVERY - 1}
        if len(names) >= 2 and not val:
            val = {names[-1]}
        if len(names) == 1:
            notes.append(f"source {source} has a single recording ({names[0]}): train only, no val data")
        out.update({(source, n): "val" if n in val else "train" for n in names})
    return out, notes


# ------------------------------------------------------------------ checksums and options

def _fingerprint(recordings: Sequence[tuple[str, Path]]) -> list[dict[str, Any]]:
    """Path, size and sha256 of each recording's files: a changed input makes the cache stale; the
    same data provisioned anew at the same place (new modification times) does not."""
    out = []
    for fmt, rec in recordings:
        files = sorted(p for p in rec.iterdir() if p.is_file()) if rec.is_dir() else [rec]
        out.append({"format": fmt, "path": str(rec.resolve()),
                    "files": [[p.name, p.stat().st_size, sha256_file(p)] for p in files]})
    return out


def dataset_options(paths: Sequence[Path], aug: AugmentConfig, cfg: FeatureConfig, fmt: str | None,
                    chunk_size: int) -> dict[str, Any]:
    """Everything that determines a cache's content (compared as JSON to decide reuse)."""
    recordings = [r for p in paths for r in find_recordings(Path(p), fmt)]
    if not recordings:
        raise DataError(", ".join(map(str, paths)), "--data", [str(p) for p in paths], "no recordings found")
    opts = {"data": [str(Path(p).resolve()) for p in paths], "format": fmt, "augment": aug.mode,
            "radius_m": aug.radius_m, "seed": aug.seed, "sample_every": aug.sample_every, "chunk_size": chunk_size,
            "augmentation": asdict(aug), "features": asdict(cfg), "inputs": _fingerprint(recordings)}
    return json.loads(json.dumps(opts))


def _read_manifest(root: Path) -> dict[str, Any]:
    path = root / MANIFEST
    if not path.is_file():
        raise DataError(path, "manifest", None, f"no dataset cache here; {REBUILD}")
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DataError(path, "manifest", None, f"unreadable ({exc}); {REBUILD}") from exc
    keys = ("schema_version", "num_samples", "options", "chunks", "index_sha256", "per_source", "per_behaviour",
            "per_split", "split")
    missing = [k for k in keys if not isinstance(data, dict) or k not in data]
    if missing:
        raise DataError(path, missing[0], None, f"missing from the manifest; {REBUILD}")
    if data["schema_version"] != SCHEMA_VERSION:
        raise DataError(path, "schema_version", data["schema_version"],
                        f"this diffplan reads schema {SCHEMA_VERSION}: the cache is stale; {REBUILD}")
    return dict(data)


def _verify(root: Path, data: dict[str, Any], split: str | None = None) -> None:
    """Every checksum (of the index and of the split's chunks, all chunks when split is None)."""
    index = root / INDEX
    if not index.is_file() or sha256_file(index) != data["index_sha256"]:
        raise DataError(index, "index_sha256", data["index_sha256"], f"sample index missing or corrupted; {REBUILD}")
    for chunk in data["chunks"]:
        if split is not None and chunk["split"] != split:
            continue
        path = root / chunk["file"]
        if not path.is_file():
            raise DataError(path, "chunk", chunk["file"], f"chunk missing; {REBUILD}")
        if sha256_file(path) != chunk["sha256"]:
            raise DataError(path, "sha256", chunk["sha256"], f"chunk checksum mismatch (corrupted); {REBUILD}")


def _manifest(root: Path, data: dict[str, Any]) -> Manifest:
    return Manifest(path=root / MANIFEST, schema_version=int(data["schema_version"]),
                    num_samples=int(data["num_samples"]), per_source=dict(data["per_source"]),
                    per_behaviour=dict(data["per_behaviour"]), per_split=dict(data["per_split"]),
                    options=dict(data["options"]), data=data)


def open_manifest(root: Path | str, verify: bool = True) -> Manifest:
    """The manifest of a usable cache; DataError when it is missing, stale or corrupted."""
    root = Path(root)
    data = _read_manifest(root)
    if verify:
        _verify(root, data)
    return _manifest(root, data)


def cache_problem(root: Path, options: dict[str, Any]) -> str | None:
    """Why the cache at ``root`` cannot be reused for ``options`` (None: it can)."""
    try:
        data = _read_manifest(root)
    except DataError as exc:
        return exc.reason
    if data["options"] != options:
        diff = sorted(k for k in set(data["options"]) | set(options) if data["options"].get(k) != options.get(k))
        return f"built with other options ({', '.join(diff)})"
    try:
        _verify(root, data)
    except DataError as exc:
        return f"{exc.path}: {exc.reason}"
    return None


# ------------------------------------------------------------------ building

class _ChunkWriter:
    """Buffers the samples of one recording and writes them as chunks of ``size``."""

    def __init__(self, root: Path, rec_index: int, size: int) -> None:
        self.root, self.rec_index, self.size = root, rec_index, size
        self.buffer: list[PlanningFeatures] = []
        self.chunks: list[dict[str, Any]] = []

    def add(self, features: PlanningFeatures) -> tuple[int, int]:
        """(chunk number within this recording, row) the sample will have."""
        self.buffer.append(features)
        where = (len(self.chunks), len(self.buffer) - 1)
        if len(self.buffer) >= self.size:
            self.flush()
        return where

    def flush(self) -> None:
        if not self.buffer:
            return
        rel = f"{CHUNK_DIR}/{self.rec_index:04d}_{len(self.chunks):03d}.npz"
        arrays = {name: np.stack([getattr(f, name) for f in self.buffer]) for name in _FIELDS}
        np.savez_compressed(self.root / rel, allow_pickle=False, **arrays)
        self.chunks.append({"file": rel, "num_samples": len(self.buffer), "sha256": sha256_file(self.root / rel)})
        self.buffer = []


_Built = tuple[list[dict[str, Any]], list[dict[str, Any]], AugmentationReport | None, str | None]


def _build_recording(tmp: Path, i: int, rec: dict[str, Any], chunk_size: int, aug: AugmentConfig,
                     cfg: FeatureConfig, skip_bad: bool = False) -> _Built:
    """One recording's samples into chunk files ``tmp/chunks/{i:04d}_*.npz``: (sample rows with
    chunk numbers local to this recording, its chunks, its augmentation report, None), or with
    ``skip_bad`` for a recording that does not load: ([], [], None, its one-line error)."""
    try:
        log = get_loader(rec["format"]).load_recording(Path(rec["path"]))
    except DataError as exc:
        if not skip_bad:
            raise
        return [], [], None, str(exc)
    specs, report = plan_samples(log, aug)
    writer = _ChunkWriter(tmp, i, chunk_size)
    source, name = log.metadata.source, log.metadata.recording
    samples: list[dict[str, Any]] = []
    for spec in specs:
        scn = recenter(log, spec, aug)
        k, row = writer.add(features_from_scenario(scn, spec.subject_id, spec.step, scn.route, cfg))
        # the log id, not only the recording: a recording may come as several logs (CommonRoad's
        # joined windows), and a vehicle seen in two of them must give two sample ids
        samples.append({"id": f"{source}:{log.id}:{spec.subject_id}:{spec.step}", "source": source,
                        "recording": name, "log": log.id, "subject_id": spec.subject_id, "step": spec.step,
                        "time_s": round(float(log.timestamps[spec.step]), 3), "augmented": spec.augmented,
                        "rule": spec.rule, "behaviours": list(spec.behaviours),
                        "distance_m": round(spec.distance_m, 3), "chunk": k, "row": row})
    writer.flush()
    return samples, [{**c, "source": source, "recording": name} for c in writer.chunks], report, None


def _build_job(job: tuple[Path, int, dict[str, Any], int, AugmentConfig, FeatureConfig, bool]) -> _Built:
    return _build_recording(*job)


def _recording_results(tmp: Path, options: dict[str, Any], aug: AugmentConfig, cfg: FeatureConfig,
                       workers: int, skip_bad: bool) -> Iterator[_Built]:
    """Each recording's result in input order, built in ``workers`` processes (1: in this one).
    Every worker writes its own chunk files and holds one recording at a time, so memory is bounded
    by the largest recording, not by the dataset."""
    inputs = options["inputs"]
    jobs = [(tmp, i, rec, int(options["chunk_size"]), aug, cfg, skip_bad) for i, rec in enumerate(inputs)]
    if workers <= 1 or len(jobs) <= 1:
        yield from map(_build_job, jobs)
        return
    from diffplan.parallel import forkserver_context, worker_init

    # clean one-thread workers (diffplan.parallel); results come back in input order
    with forkserver_context().Pool(min(workers, len(jobs)), initializer=worker_init, maxtasksperchild=8) as pool:
        yield from pool.imap(_build_job, jobs, chunksize=1)


def _build_into(tmp: Path, options: dict[str, Any], aug: AugmentConfig, cfg: FeatureConfig,
                progress: Progress | None, workers: int = 1, skip_bad: bool = False) -> dict[str, Any]:
    (tmp / CHUNK_DIR).mkdir(parents=True)
    samples: list[dict[str, Any]] = []
    chunks: list[dict[str, Any]] = []
    reports: list[AugmentationReport] = []
    skipped: list[dict[str, str]] = []
    inputs = options["inputs"]
    for i, (rec_samples, rec_chunks, report, error) in enumerate(
            _recording_results(tmp, options, aug, cfg, workers, skip_bad)):
        for smp in rec_samples:
            smp["chunk"] += len(chunks)
        samples += rec_samples
        chunks += rec_chunks
        if report is not None:
            reports.append(report)
        if error is not None:
            skipped.append({"path": inputs[i]["path"], "error": error})
        if progress is not None:
            progress(i + 1, len(inputs), f"{rec_chunks[0]['source']}:{rec_chunks[0]['recording']}" if rec_chunks
                     else Path(inputs[i]["path"]).name)
    splits, notes = split_recordings(sorted({(c["source"], c["recording"]) for c in chunks}))
    for c in chunks:
        c["split"] = splits[(c["source"], c["recording"])]
    for smp in samples:
        smp["split"] = splits[(smp["source"], smp["recording"])]
    (tmp / INDEX).write_text(json.dumps(samples))
    report = combine(reports, aug.mode, aug.radius_m)
    return {
        "schema_version": SCHEMA_VERSION, "num_samples": len(samples),
        "per_source": dict(sorted(Counter(s["source"] for s in samples).items())),
        "per_behaviour": {b: sum(b in s["behaviours"] for s in samples if s["augmented"]) for b in BEHAVIOURS},
        "per_split": {sp: sum(s["split"] == sp for s in samples) for sp in SPLITS},
        "per_split_source": {sp: dict(sorted(Counter(s["source"] for s in samples if s["split"] == sp).items()))
                             for sp in SPLITS},
        "per_source_rule_split": _per_source_rule_split(samples),
        "original": report.original, "augmented": report.added,
        "split": {"rule": SPLIT_RULE, "notes": notes,
                  "recordings": {sp: sorted(f"{a}:{b}" for (a, b), v in splits.items() if v == sp) for sp in SPLITS}},
        "augmentation_report": asdict(report), "options": options, "chunks": chunks, "skipped": skipped,
        "index_sha256": sha256_file(tmp / INDEX),
    }


def _per_source_rule_split(samples: Sequence[dict[str, Any]]) -> dict[str, dict[str, dict[str, int]]]:
    """source -> sample kind (original / augmented / every-vehicle) -> split -> count."""
    out: dict[str, dict[str, dict[str, int]]] = {}
    for smp in samples:
        kind = "every-vehicle" if smp.get("rule") == "all" else "augmented" if smp["augmented"] else "original"
        by_split = out.setdefault(smp["source"], {}).setdefault(kind, dict.fromkeys(SPLITS, 0))
        by_split[smp["split"]] += 1
    return {k: out[k] for k in sorted(out)}


def _remove_stale_staging(out: Path) -> None:
    """Staging folders ``.NAME.tmp-PID-*`` and ``.NAME.old-*`` of builds that were killed (kill -9
    leaves them behind): removed when their process is gone. A live build's folder is kept."""
    for stale in out.parent.glob(f".{out.name}.tmp-*-*"):
        pid = stale.name.removeprefix(f".{out.name}.tmp-").split("-", 1)[0]
        if pid.isascii() and pid.isdigit() and not _alive(int(pid)):
            shutil.rmtree(stale, ignore_errors=True)
    for old in out.parent.glob(f".{out.name}.old-*"):
        shutil.rmtree(old, ignore_errors=True)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _replace_dir(tmp: Path, out: Path) -> None:
    """Move the finished ``tmp`` into place as ``out`` (the old cache is removed only after)."""
    if out.exists():
        old = out.parent / f".{out.name}.old-{uuid.uuid4().hex[:8]}"
        out.rename(old)
        tmp.rename(out)
        shutil.rmtree(old, ignore_errors=True)
    else:
        tmp.rename(out)


def build_dataset(paths: Sequence[Path | str], out_dir: Path | str, augment: str = "none", radius: float = 50.0,
                  fmt: str | None = None, seed: int = 0, sample_every: int = 10, cfg: FeatureConfig = FeatureConfig(),
                  chunk_size: int = 256, progress: Progress | None = None,
                  log: Callable[[str], None] | None = None, subjects: str = "designated",
                  min_future_steps: int | None = None, workers: int = 1, skip_bad: bool = False) -> Manifest:
    """Build (or reuse, when usable) the cache of every planning sample under ``paths``.

    ``augment`` is the mode (none / interaction / random), ``radius`` the screening radius in metres,
    ``sample_every`` the steps between sample times, ``subjects`` the subject rule (designated / all)
    and ``min_future_steps`` the shortest observed future a subject may have (None: the full
    horizon; shorter futures are masked). ``workers`` processes build recordings in parallel (the
    result does not depend on it). ``skip_bad``: a recording that does not load is left out and
    listed in the manifest's ``skipped`` (with its error) instead of failing the build; a cache
    with skipped recordings is never reused as complete (the next build tries them again).
    ``progress(done, total, recording)`` is called after each recording; ``log`` receives one line
    on reuse or on why a cache is rebuilt.
    """
    out = Path(out_dir)
    if workers < 1:
        raise DataError(out, "workers", workers, "must be >= 1")
    aug = AugmentConfig(mode=cast(Mode, augment), radius_m=float(radius), seed=seed, sample_every=sample_every,
                        subjects=cast(SubjectRule, subjects),
                        min_future_steps=FUTURE_STEPS if min_future_steps is None else int(min_future_steps)).check()
    if chunk_size < 1:
        raise DataError(out, "chunk_size", chunk_size, "must be >= 1")
    options = dataset_options([Path(p) for p in paths], aug, cfg, fmt, chunk_size)
    if out.exists() and not (out / MANIFEST).exists() and (not out.is_dir() or any(out.iterdir())):
        raise DataError(out, "-o", str(out), "exists and is not a dataset cache; refusing to replace it")
    problem = cache_problem(out, options) if out.exists() else "no cache yet"
    if problem is None:
        if log is not None:
            log(f"reusing the cache in {out} (options and checksums match)")
        return open_manifest(out, verify=False)
    if log is not None and out.exists():
        log(f"rebuilding {out}: {problem}")
    out.parent.mkdir(parents=True, exist_ok=True)
    _remove_stale_staging(out)
    tmp = out.parent / f".{out.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    try:
        data = _build_into(tmp, options, aug, cfg, progress, workers, skip_bad)
        if data["skipped"]:  # never reused as it is: the next build tries the skipped recordings again
            data["options"] = {**data["options"], "skipped": [s["path"] for s in data["skipped"]]}
        (tmp / MANIFEST).write_text(json.dumps(data, indent=1))
        _replace_dir(tmp, out)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return _manifest(out, data)


# ------------------------------------------------------------------ reading

class CachedDataset(Dataset[PlanningFeatures]):
    """One split of a cache as a Dataset of ``PlanningFeatures`` (use ``collate`` as collate_fn).

    Opening checks the schema version, the feature config (when ``cfg`` is given) and the sha256
    of the index and of the split's chunks; any mismatch raises DataError asking for a rebuild.
    Chunks are decoded whole and kept in an LRU of ``cache_chunks`` entries. ``sources`` (source
    or group names of ``scenario.sources``; None: all) keeps only those sources' samples;
    ``positions[i]`` is then sample i's index in the whole split (for per-split side files such as
    the cached F_sem).
    """

    def __init__(self, root: Path | str, split: str = "train", cfg: FeatureConfig | None = None,
                 cache_chunks: int = 8, sources: Sequence[str] | None = None) -> None:
        if split not in SPLITS:
            raise DataError(root, "split", split, f"use one of {', '.join(SPLITS)}")
        self.root = Path(root)
        data = _read_manifest(self.root)
        if cfg is not None and data["options"].get("features") != json.loads(json.dumps(asdict(cfg))):
            raise DataError(self.root / MANIFEST, "options.features", data["options"].get("features"),
                            f"the cache was built with another feature config (stale); {REBUILD}")
        try:
            self.cfg = FeatureConfig(**data["options"]["features"])
        except (TypeError, DataError) as exc:  # unknown keys, or values FeatureConfig refuses
            raise DataError(self.root / MANIFEST, "options.features", data["options"].get("features"),
                            f"not a valid feature config ({exc}); {REBUILD}") from None
        _verify(self.root, data, split)
        self.manifest = _manifest(self.root, data)
        self._chunk_info: list[dict[str, Any]] = list(data["chunks"])
        self.samples = [s for s in json.loads((self.root / INDEX).read_text()) if s["split"] == split]
        self.split_size = len(self.samples)
        self.positions = np.arange(len(self.samples))
        self.sources: frozenset[str] | None = None
        if sources is not None:
            self.sources = resolve_sources(sources, data["per_source"], self.root / MANIFEST, "sources")
            keep = [i for i, smp in enumerate(self.samples) if smp["source"] in self.sources]
            self.positions = np.asarray(keep, dtype=np.intp)
            self.samples = [self.samples[i] for i in keep]
        self.split = split
        self._chunks: OrderedDict[int, dict[str, NDArray[Any]]] = OrderedDict()
        self.cache_chunks = max(1, cache_chunks)

    def __len__(self) -> int:
        return len(self.samples)

    def _chunk(self, k: int) -> dict[str, NDArray[Any]]:
        if k in self._chunks:
            self._chunks.move_to_end(k)
            return self._chunks[k]
        info = self._chunk_info[k]
        path = self.root / info["file"]
        try:
            with np.load(path, allow_pickle=False) as z:
                arrays = {name: z[name] for name in _FIELDS}
        except NPY_READ_ERRORS as exc:
            raise DataError(path, "chunk", info["file"], f"unreadable ({exc}); {REBUILD}") from exc
        if any(len(a) != info["num_samples"] for a in arrays.values()):
            raise DataError(path, "num_samples", info["num_samples"], f"chunk length mismatch; {REBUILD}")
        PlanningFeatures(**{k2: v[0] for k2, v in arrays.items()}).validate(self.cfg)
        for a in arrays.values():  # samples are views into the cached chunk: keep them immutable
            a.flags.writeable = False
        self._chunks[k] = arrays
        if len(self._chunks) > self.cache_chunks:
            self._chunks.popitem(last=False)
        return arrays

    def __getitem__(self, i: int) -> PlanningFeatures:
        s = self.samples[i]
        arrays = self._chunk(int(s["chunk"]))
        row = int(s["row"])
        return PlanningFeatures(**{name: arrays[name][row, ...] for name in _FIELDS})

    def chunk_of(self, i: int) -> int:
        return int(self.samples[i]["chunk"])

    def field(self, name: str) -> NDArray[Any]:
        """One feature of every sample of the split, stacked (N, ...), each chunk decoded once."""
        return self.fields((name,))[name]

    def fields(self, names: Sequence[str]) -> dict[str, NDArray[Any]]:
        """The named features of every sample of the split, each stacked (N, ...), in one pass over
        the chunks (each decoded once)."""
        for name in names:
            if name not in _FIELDS:
                raise DataError(self.root, "field", name, f"not a feature; known: {', '.join(_FIELDS)}")
        rows: dict[int, list[tuple[int, int]]] = {}
        for i, s in enumerate(self.samples):
            rows.setdefault(int(s["chunk"]), []).append((i, int(s["row"])))
        out: dict[str, NDArray[Any]] = {}
        for k, members in rows.items():
            chunk = self._chunk(k)
            idx = np.array(members)
            for name in names:
                column = chunk[name]
                if name not in out:
                    out[name] = np.empty((len(self.samples), *column.shape[1:]), dtype=column.dtype)
                out[name][idx[:, 0]] = column[idx[:, 1]]
        return {name: out.get(name, np.empty((0,))) for name in names}


class ChunkShuffleSampler(Sampler[int]):
    """Shuffled order that decodes every chunk once per epoch yet mixes recordings in a batch.

    A chunk holds up to 256 samples of one recording, often a few sample times of one scene, so
    shuffling chunk by chunk would fill each batch from one place. Instead the chunks are put in a
    random order and taken ``window`` at a time (by default the dataset's chunk LRU, so a window
    stays decoded while it is read); the samples of a window are shuffled together.
    """

    def __init__(self, dataset: CachedDataset, seed: int = 0, window: int | None = None,
                 repeats: NDArray[np.integer[Any]] | None = None) -> None:
        """``repeats`` (N,) >= 0: how many times each sample comes per epoch (default once)."""
        self.dataset, self.seed, self.epoch = dataset, seed, 0
        self.window = max(1, window if window is not None else dataset.cache_chunks)
        self.repeats = None if repeats is None else np.asarray(repeats, dtype=np.intp)
        if self.repeats is not None and (self.repeats.shape != (len(dataset),) or (self.repeats < 0).any()):
            raise ValueError(f"repeats must be {len(dataset)} counts >= 0, got shape {self.repeats.shape}")
        groups: dict[int, list[int]] = {}
        for i in range(len(dataset)):
            groups.setdefault(dataset.chunk_of(i), []).append(i)
        self.groups = [np.repeat(g, self.repeats[g]) if self.repeats is not None else np.array(g, dtype=np.intp)
                       for g in groups.values()]

    def __len__(self) -> int:
        return len(self.dataset) if self.repeats is None else int(self.repeats.sum())

    def set_epoch(self, epoch: int) -> None:
        """The next pass is epoch ``epoch``'s order (Lightning sets it before each epoch, so a
        resumed run draws its own epochs' orders); without it each pass counts one on."""
        self.epoch = epoch

    def __iter__(self) -> Iterator[int]:
        rng = np.random.default_rng([self.seed, self.epoch])
        self.epoch += 1
        order = rng.permutation(len(self.groups))
        for start in range(0, len(order), self.window):
            members = np.concatenate([self.groups[int(g)] for g in order[start:start + self.window]])
            yield from (int(i) for i in members[rng.permutation(len(members))])


def make_loader(dataset: CachedDataset, batch_size: int = 32, shuffle: bool = True, seed: int = 0,
                num_workers: int = 0) -> DataLoader[PlanningFeatures]:
    """A DataLoader yielding ``PlanningBatch`` (chunk-wise shuffling when ``shuffle``)."""
    sampler = ChunkShuffleSampler(dataset, seed) if shuffle else None
    return DataLoader(dataset, batch_size=batch_size, sampler=sampler, collate_fn=collate, num_workers=num_workers)


__all__ = ["CachedDataset", "ChunkShuffleSampler", "Manifest", "PlanningBatch", "build_dataset", "cache_problem",
           "make_loader", "open_manifest", "split_recordings"]
