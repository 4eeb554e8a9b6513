"""``train``: one function from a preset and a feature cache to a run directory.

    RUN/config.json          preset, model and training config, data location, result summary
    RUN/model.safetensors    final weights (model config in the file's metadata); with closed-loop
                             selection (``select_scenarios`` > 0) the weights it kept (the newest
                             unless earlier ones drove significantly better, ``selection``)
    RUN/last.safetensors     with selection: the last weights, when they are not the selected ones
    RUN/checkpoints/*.ckpt   resumable training checkpoints (safetensors + JSON, never pickled)
    RUN/logs/version_N/      Lightning CSV logs (TensorBoard too when it is installed)

A checkpoint is written every ``checkpoint_every`` optimizer steps, so a run killed at any moment
(kill -9 included) resumes with ``resume=True`` from the last one and repeats at most one interval.
A run directory holding a config but neither a checkpoint nor final weights never got going (it
failed on its data, or was killed before its first checkpoint): it counts as not started, so the
same command simply runs again.
"""

from __future__ import annotations

import importlib.util
import json
import os
import uuid
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import lightning as L
import torch
from lightning.fabric.utilities.rank_zero import rank_zero_only
from lightning.pytorch.callbacks import Callback, ModelCheckpoint
from lightning.pytorch.loggers import CSVLogger, Logger

from diffplan.errors import CheckpointError, DataError, DiffplanError
from diffplan.model.config import PlannerModelConfig
from diffplan.model.config import preset as model_preset
from diffplan.scenario.sources import parse_names
from diffplan.training.checkpoint import (
    CONFIG_FILE,
    WEIGHTS_FILE,
    SafetensorsCheckpointIO,
    latest_checkpoint,
    load_weights,
    remove_stale_temporaries,
    save_weights,
)
from diffplan.training.data import PlanningDataModule
from diffplan.training.module import TRAIN_PRESETS, PlannerModule, TrainConfig, apply_overrides
from diffplan.training.selection import BEST_FILE, LAST_FILE, ClosedLoopSelection, selection_scenarios

# Lightning warnings that say nothing about this setup (a dataclass batch moved by the module,
# an empty validation split on purpose, a torch deprecation inside Lightning)
_NOISE = (".*overridden `transfer_batch_to_device`.*", ".*Total length of .* across ranks is zero.*",
          ".*isinstance\\(treespec, LeafSpec\\).*", ".*smaller than the logging interval.*")


@dataclass(frozen=True)
class TrainResult:
    run_dir: Path
    weights: Path
    global_step: int
    epochs_done: int
    resumed_from: Path | None
    metrics: dict[str, float]
    is_global_zero: bool = True  # False in the other DDP processes


def write_json_atomic(path: Path, data: dict[str, Any]) -> None:
    """Temp file, fsync, rename, fsync of the folder: after a crash the old or the new file, whole."""
    tmp = path.parent / f".{path.name}.tmp-{uuid.uuid4().hex[:8]}"
    try:
        with tmp.open("w") as f:
            f.write(json.dumps(data, indent=2, sort_keys=True))
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def read_json_object(path: Path, what: str) -> dict[str, Any]:
    """A JSON file that must hold an object; anything else (truncated, a list, binary) is a DataError."""
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise DataError(path, what, str(path), f"cannot read: {exc.strerror or exc}") from None
    except (ValueError, UnicodeDecodeError, RecursionError) as exc:  # JSONDecodeError is a ValueError
        raise DataError(path, what, type(exc).__name__, f"not valid JSON: {' '.join(str(exc).split())[:160]}") from None
    if not isinstance(data, dict):
        raise DataError(path, what, type(data).__name__, "must be a JSON object")
    return data


def _feature_config_of_cache(data_dir: Path) -> dict[str, Any] | None:
    """The FeatureConfig a feature cache was built with (its manifest's options), if recorded."""
    manifest = data_dir / "manifest.json"
    if not manifest.is_file():
        return None
    options = read_json_object(manifest, "manifest").get("options", {})
    feat = options.get("features") if isinstance(options, dict) else None
    return feat if isinstance(feat, dict) else None


def resolve_configs(preset: str, overrides: dict[str, Any],
                    data_dir: Path | None) -> tuple[PlannerModelConfig, TrainConfig]:
    """The preset's configs with the overrides applied and the cache's feature config adopted."""
    if preset not in TRAIN_PRESETS:
        raise DiffplanError(f"unknown preset {preset!r}; known: {', '.join(TRAIN_PRESETS)}")
    model_cfg, train_cfg = apply_overrides(model_preset(preset), TRAIN_PRESETS[preset], overrides)
    feat = _feature_config_of_cache(data_dir) if data_dir is not None else None
    if feat is not None:  # the planner must rebuild the features its weights were trained on
        model_cfg = model_cfg.with_overrides({f"features.{k}": v for k, v in feat.items()}, str(data_dir))
    return model_cfg, train_cfg


def started(run: Path) -> bool:
    """Whether a run directory holds a run that got going: a checkpoint or final weights."""
    ckpts = run / "checkpoints"
    has_ckpt = ckpts.is_dir() and any(c.is_dir() and not c.name.startswith(".") for c in ckpts.glob("*.ckpt"))
    return has_ckpt or (run / WEIGHTS_FILE).exists()


def _prepare_run_dir(run: Path, record: dict[str, Any], resume: bool) -> None:
    cfg_path = run / CONFIG_FILE
    if cfg_path.exists() and started(run):
        if not resume:
            raise DiffplanError(f"{run} already holds a run; pass --resume to continue it or choose another -o")
        stored = read_json_object(cfg_path, "config")
        diff = [k for k in ("model", "train") if stored.get(k) != record[k]]
        if diff:
            raise DiffplanError(f"{run}: --resume with a different {' and '.join(diff)} config than the stored run "
                                f"({cfg_path}); use the same preset and overrides")
        record = {**stored, **{k: record[k] for k in ("model", "train", "preset")}}
    run.mkdir(parents=True, exist_ok=True)
    write_json_atomic(cfg_path, record)
    remove_stale_temporaries(run / "checkpoints")


def _loggers(run: Path) -> list[Logger]:
    loggers: list[Logger] = [CSVLogger(str(run), name="logs")]
    if importlib.util.find_spec("tensorboard") is not None:
        from lightning.pytorch.loggers import TensorBoardLogger

        loggers.append(TensorBoardLogger(str(run), name="tensorboard"))
    return loggers


def _selection(cfg: TrainConfig, data_dir: Path | None, run: Path) -> ClosedLoopSelection | None:
    """The closed-loop model selection of ``select_scenarios`` validation scenarios, if asked for."""
    if cfg.select_scenarios <= 0:
        return None
    if data_dir is None:
        raise DiffplanError("select_scenarios > 0 needs a feature cache (its validation recordings give the "
                            "closed-loop scenarios)")
    scenarios = selection_scenarios(data_dir, cfg.select_scenarios)

    def log(message: str) -> None:  # also with --no-progress: a log line, flushed (stdout may be a file)
        print(message, flush=True)

    log(f"closed-loop model selection on {len(scenarios)} validation scenarios every {cfg.select_every} epoch(s)")
    return ClosedLoopSelection(scenarios, run, cfg.select_every, log=log)


#: the only weights a model may lack in the run it starts from (``init_from``): M2's cost-weight network
INIT_OPTIONAL_PREFIXES = ("refinement.",)


def init_weights(model: torch.nn.Module, source: str | Path) -> None:
    """Load the weights of ``source`` (``load_weights``) into ``model``: every tensor of the model
    except ``INIT_OPTIONAL_PREFIXES`` must be there with its shape, and nothing else may be."""
    state, _ = load_weights(source)
    own = model.state_dict()
    unknown = sorted(set(state) - set(own))
    missing = sorted(k for k in set(own) - set(state) if not k.startswith(INIT_OPTIONAL_PREFIXES))
    shapes = sorted(k for k in set(state) & set(own) if state[k].shape != own[k].shape)
    if unknown or missing or shapes:
        first = (unknown or missing or shapes)[0]
        what = "unknown to this model" if unknown else "missing there" if missing else "of another shape"
        raise CheckpointError(f"init_from={source}: not the same network ({len(unknown)} tensors unknown to this "
                              f"model, {len(missing)} missing, {len(shapes)} of another shape; e.g. {first!r} "
                              f"{what})")
    model.load_state_dict(state, strict=False)


def train(preset: str, data_dir: Path | None, out_dir: Path, overrides: dict[str, Any] | None = None,
          resume: bool = False, devices: int = 1, accelerator: str = "auto", progress: bool = True,
          datamodule: L.LightningDataModule | None = None, callbacks: list[Callback] | None = None) -> TrainResult:
    """Train the planner; ``datamodule`` replaces the cache at ``data_dir`` (tests, custom data)."""
    overrides = dict(overrides or {})
    model_cfg, train_cfg = resolve_configs(preset, overrides, data_dir)
    run = Path(out_dir)
    record = {"preset": preset, "model": model_cfg.to_dict(), "train": train_cfg.to_dict(),
              "data": str(data_dir) if data_dir is not None else None}
    selection = _selection(train_cfg, data_dir, run)
    ckpt_cb = ModelCheckpoint(dirpath=str(run / "checkpoints"), filename="{step:08d}",
                              every_n_train_steps=train_cfg.checkpoint_every, save_top_k=1, save_last=False)
    try:
        trainer = L.Trainer(
            accelerator=accelerator, devices=devices, strategy="ddp" if devices > 1 else "auto",
            max_epochs=train_cfg.epochs, max_steps=train_cfg.max_steps, gradient_clip_val=train_cfg.grad_clip,
            gradient_clip_algorithm="norm", logger=_loggers(run),
            callbacks=[ckpt_cb, *([selection] if selection else []), *(callbacks or [])],
            plugins=[SafetensorsCheckpointIO()], enable_progress_bar=progress, enable_model_summary=progress,
            default_root_dir=str(run), log_every_n_steps=10, num_sanity_val_steps=0,
            check_val_every_n_epoch=train_cfg.val_every_epochs)
    except Exception as exc:  # Lightning's misconfiguration errors (e.g. no GPU) as one clear line
        raise DiffplanError(f"cannot set up training on accelerator={accelerator!r} devices={devices}: {exc}") from exc
    if getattr(rank_zero_only, "rank", 0) == 0:  # DDP children re-enter here after rank 0 set the run up
        _prepare_run_dir(run, record, resume)
    L.seed_everything(train_cfg.seed, workers=True, verbose=False)
    dm = datamodule or PlanningDataModule(data_dir, train_cfg.batch_size, train_cfg.num_workers, train_cfg.seed,
                                          semantic=model_cfg.semantic_dim > 0,  # M3 / M3*: cached F_sem
                                          perturb=train_cfg.perturb_prob,  # training split only
                                          start_repeats=train_cfg.start_repeats,
                                          sources=parse_names(train_cfg.train_sources) or None)
    module = PlannerModule(model_cfg.to_dict(), train_cfg.to_dict())
    ckpt = latest_checkpoint(run / "checkpoints") if resume else None
    if train_cfg.init_from and ckpt is None:  # a resumed run has these weights, trained on, in its checkpoint
        init_weights(module.model, train_cfg.init_from)
    with warnings.catch_warnings():
        # on one device the data module resumes mid-epoch itself (``PlanningDataModule._resumed_batches``)
        own = devices == 1 and isinstance(dm, PlanningDataModule)
        resumed = (".*Checkpoint directory .* exists and is not empty.*",
                   *((".*resuming from a checkpoint that ended before the epoch ended.*",) if own else ()))
        for noise in _NOISE + (resumed if resume else ()):
            warnings.filterwarnings("ignore", message=noise)
        trainer.fit(module, datamodule=dm, ckpt_path=str(ckpt) if ckpt else None)
    metrics = {k: float(v) for k, v in trainer.callback_metrics.items() if v.numel() == 1}
    weights = run / WEIGHTS_FILE
    if trainer.is_global_zero:
        chosen = selection.summary() if selection else None
        if chosen is not None and (run / BEST_FILE).is_file():
            # the run's weights are the ones the selection kept; the last ones are kept beside them
            save_weights(run / LAST_FILE, module.model.state_dict(), model_cfg)
            os.replace(run / BEST_FILE, weights)
        else:
            save_weights(weights, module.model.state_dict(), model_cfg)
        stored = read_json_object(run / CONFIG_FILE, "config")
        stored["result"] = {"global_step": trainer.global_step, "epochs_done": trainer.current_epoch,
                            "resumed_from": str(ckpt) if ckpt else None, "metrics": metrics,
                            "selection": chosen}
        write_json_atomic(run / CONFIG_FILE, stored)
    return TrainResult(run_dir=run, weights=weights, global_step=trainer.global_step,
                       epochs_done=trainer.current_epoch, resumed_from=ckpt, metrics=metrics,
                       is_global_zero=trainer.is_global_zero)
