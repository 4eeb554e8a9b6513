"""Checkpoints that never unpickle: tensors in safetensors, everything else in JSON.

``SafetensorsCheckpointIO`` is a Lightning ``CheckpointIO``: a checkpoint ``NAME.ckpt`` is a
directory holding ``tensors.safetensors`` (every tensor of Lightning's checkpoint dict: weights,
optimizer moments, step counters) and ``state.json`` (the rest: loop state, counters,
hyper-parameters, with references to the tensors, the sha256 of the tensor file and the sha256 of
the state itself). It is written into a temporary sibling directory, fsynced and renamed into
place (the directory fsynced too), so a kill -9 leaves either the previous checkpoint or the new
one, never half of one. Loading checks both checksums first; a missing, truncated, altered or
malformed checkpoint raises ``CheckpointError``.

Final weights are a plain ``model.safetensors`` whose metadata carries the model config JSON.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
import uuid
from pathlib import Path
from typing import Any

import numpy as np
import torch
from lightning.pytorch.plugins.io import CheckpointIO
from safetensors import SafetensorError, safe_open
from safetensors.torch import load_file, save_file

from diffplan.checksum import sha256_file
from diffplan.errors import CheckpointError, DataError
from diffplan.model.config import PlannerModelConfig

FORMAT = "diffplan-checkpoint/2"  #: /2 adds ``state_sha256``
_OLD_FORMATS = ("diffplan-checkpoint/1",)  #: still read (their state has no checksum of its own)
WEIGHTS_FORMAT = "diffplan-planner-weights/1"
STATE_FILE = "state.json"
TENSOR_FILE = "tensors.safetensors"
WEIGHTS_FILE = "model.safetensors"
CONFIG_FILE = "config.json"


# ----------------------------------------------------------------------------- JSON encoding
class _Encoder:
    """Checkpoint dict -> JSON-able tree + flat tensor dict. Markers are one-key dicts
    (``__tensor__``, ``__tuple__``, ``__dict__``, ``__path__``); a real dict whose keys are not all
    plain strings (or look like markers) is stored as ``{"__dict__": [[k, v], ...]}``."""

    def __init__(self) -> None:
        self.tensors: dict[str, torch.Tensor] = {}

    def encode(self, obj: Any, where: str) -> Any:
        if obj is None or isinstance(obj, bool | int | float | str):
            return obj
        if isinstance(obj, torch.Tensor):
            key = f"t{len(self.tensors)}"
            self.tensors[key] = obj.detach().to("cpu").contiguous().clone()
            return {"__tensor__": key}
        if isinstance(obj, np.generic):
            return obj.item()
        if isinstance(obj, Path):
            return {"__path__": str(obj)}
        if isinstance(obj, tuple):
            return {"__tuple__": [self.encode(v, f"{where}[{i}]") for i, v in enumerate(obj)]}
        if isinstance(obj, list):
            return [self.encode(v, f"{where}[{i}]") for i, v in enumerate(obj)]
        if isinstance(obj, dict):
            if all(isinstance(k, str) and not k.startswith("__") for k in obj):
                return {k: self.encode(v, f"{where}.{k}") for k, v in obj.items()}
            return {"__dict__": [[self.encode(k, where), self.encode(v, f"{where}.{k}")] for k, v in obj.items()]}
        raise CheckpointError(f"cannot store {type(obj).__name__} at {where} in a safetensors+JSON checkpoint")


def _decode(obj: Any, tensors: dict[str, torch.Tensor], where: str) -> Any:
    try:
        return _decode_tree(obj, tensors, where)
    except (TypeError, ValueError, RecursionError) as exc:  # malformed markers, e.g. {"__tuple__": 5}
        raise CheckpointError(f"{where}: malformed checkpoint state ({type(exc).__name__}: {exc})"[:400]) from None


def _decode_tree(obj: Any, tensors: dict[str, torch.Tensor], where: str) -> Any:
    if isinstance(obj, list):
        return [_decode_tree(v, tensors, where) for v in obj]
    if not isinstance(obj, dict):
        return obj
    if len(obj) == 1:
        (key, val), = obj.items()
        if key == "__tensor__":
            if not isinstance(val, str) or val not in tensors:
                raise CheckpointError(f"{where}: tensor {val!r} is missing from {TENSOR_FILE}")
            return tensors[val]
        if key == "__tuple__":
            if not isinstance(val, list):
                raise TypeError(f"__tuple__ holds a {type(val).__name__}, not a list")
            return tuple(_decode_tree(v, tensors, where) for v in val)
        if key == "__path__":
            if not isinstance(val, str):
                raise TypeError(f"__path__ holds a {type(val).__name__}, not a string")
            return Path(val)
        if key == "__dict__":
            if not isinstance(val, list):
                raise TypeError(f"__dict__ holds a {type(val).__name__}, not a list of pairs")
            return {_decode_tree(k, tensors, where): _decode_tree(v, tensors, where) for k, v in val}
    return {k: _decode_tree(v, tensors, where) for k, v in obj.items()}


def _tensor_digest(tensors: dict[str, torch.Tensor]) -> str:
    """sha256 over names, dtypes, shapes and bytes of the tensors (order-independent)."""
    h = hashlib.sha256()
    for key in sorted(tensors):
        t = tensors[key].detach().to("cpu").contiguous()
        h.update(f"{key}|{t.dtype}|{tuple(t.shape)}|".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


def _state_digest(state: dict[str, Any]) -> str:
    """sha256 of a state's content (everything but the digest itself), canonically serialised: JSON
    floats round-trip exactly, so the digest of the parsed state equals that of the written one."""
    body = {k: v for k, v in state.items() if k != "state_sha256"}
    return hashlib.sha256(json.dumps(body, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def _fsync(path: Path) -> None:
    """fsync a file, or a directory (so that a rename into it survives a crash)."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


# ----------------------------------------------------------------------------- checkpoints
def save_checkpoint_dir(checkpoint: dict[str, Any], path: str | Path) -> Path:
    """Write a checkpoint dict as ``path/`` (state.json + tensors.safetensors), atomically."""
    final = Path(path)
    final.parent.mkdir(parents=True, exist_ok=True)
    enc = _Encoder()
    tree = enc.encode(checkpoint, "checkpoint")
    tmp = final.parent / f".{final.name}.tmp-{uuid.uuid4().hex[:8]}"
    tmp.mkdir()
    try:
        save_file(enc.tensors, str(tmp / TENSOR_FILE))
        state = {"format": FORMAT, "tensors_sha256": sha256_file(tmp / TENSOR_FILE), "num_tensors": len(enc.tensors),
                 "checkpoint": tree}
        state["state_sha256"] = _state_digest(state)
        (tmp / STATE_FILE).write_text(json.dumps(state))
        for name in (TENSOR_FILE, STATE_FILE):
            _fsync(tmp / name)
        _fsync(tmp)
        old = None
        if final.exists():
            old = final.parent / f".{final.name}.old-{uuid.uuid4().hex[:8]}"
            final.rename(old)
        tmp.rename(final)
        _fsync(final.parent)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return final


def read_checkpoint_state(path: str | Path) -> dict[str, Any]:
    """The JSON part of a checkpoint (no tensors loaded); CheckpointError if unreadable."""
    p = Path(path)
    if not (p / STATE_FILE).is_file() or not (p / TENSOR_FILE).is_file():
        raise CheckpointError(f"{p}: not a checkpoint (needs {STATE_FILE} and {TENSOR_FILE}); "
                              "it is missing or was not written completely")
    try:
        state = json.loads((p / STATE_FILE).read_text())
    except (ValueError, UnicodeDecodeError, RecursionError, OSError) as exc:  # JSONDecodeError is a ValueError
        raise CheckpointError(f"{p / STATE_FILE}: corrupted checkpoint state ({type(exc).__name__}: "
                              f"{' '.join(str(exc).split())[:200]})") from None
    if (not isinstance(state, dict) or state.get("format") not in (FORMAT, *_OLD_FORMATS)
            or not isinstance(state.get("checkpoint"), dict)):
        raise CheckpointError(f"{p / STATE_FILE}: not a {FORMAT} checkpoint (its JSON is not a checkpoint state)")
    if state["format"] == FORMAT and state.get("state_sha256") != _state_digest(state):
        raise CheckpointError(f"{p / STATE_FILE}: checksum mismatch, the checkpoint state was altered or corrupted "
                              "(delete the checkpoint to resume from an earlier one)")
    return state


def load_checkpoint_dir(path: str | Path, device: str | torch.device = "cpu") -> dict[str, Any]:
    """Read a checkpoint written by ``save_checkpoint_dir``; verifies the tensor file's sha256."""
    p = Path(path)
    state = read_checkpoint_state(p)
    digest = sha256_file(p / TENSOR_FILE)
    if digest != state.get("tensors_sha256"):
        raise CheckpointError(f"{p / TENSOR_FILE}: checksum mismatch, the checkpoint is corrupted or truncated "
                              "(delete it to resume from an earlier one)")
    try:
        tensors = load_file(str(p / TENSOR_FILE), device=str(device))
    except (SafetensorError, OSError, ValueError) as exc:
        raise CheckpointError(f"{p / TENSOR_FILE}: unreadable tensors ({exc})") from exc
    result: dict[str, Any] = _decode(state["checkpoint"], tensors, str(p))
    return result


def checkpoint_step(path: str | Path) -> int:
    step = read_checkpoint_state(path)["checkpoint"].get("global_step", -1)
    if not isinstance(step, int) or isinstance(step, bool):
        raise CheckpointError(f"{Path(path) / STATE_FILE}: global_step={step!r} is not an integer")
    return step


def latest_checkpoint(directory: str | Path) -> Path | None:
    """The checkpoint with the highest global step under ``directory`` (temporary dirs ignored)."""
    d = Path(directory)
    if not d.is_dir():
        return None
    found = [(checkpoint_step(c), c) for c in sorted(d.glob("*.ckpt")) if c.is_dir() and not c.name.startswith(".")]
    return max(found)[1] if found else None


def remove_stale_temporaries(directory: str | Path) -> int:
    """Clean up after a save that was killed: a ``.NAME.old-*`` whose NAME is gone (killed between
    the two renames of an overwrite) is moved back to NAME; other ``.NAME.tmp-*`` / ``.NAME.old-*``
    leftovers are deleted. Returns how many leftovers there were."""
    d = Path(directory)
    stale = sorted(p for p in d.glob(".*.ckpt.*-*") if p.is_dir()) if d.is_dir() else []
    for p in stale:
        name, _, kind = p.name[1:].rpartition(".")
        if kind.startswith("old-") and not (d / name).exists():
            p.rename(d / name)
        else:
            shutil.rmtree(p, ignore_errors=True)
    return len(stale)


class SafetensorsCheckpointIO(CheckpointIO):
    """Lightning's checkpoint I/O through ``save_checkpoint_dir`` / ``load_checkpoint_dir``."""

    def save_checkpoint(self, checkpoint: dict[str, Any], path: str | Path, storage_options: Any | None = None) -> None:
        if storage_options is not None:
            raise TypeError("SafetensorsCheckpointIO takes no storage_options")
        save_checkpoint_dir(checkpoint, path)

    def load_checkpoint(self, path: str | Path, map_location: Any | None = None,
                        weights_only: bool | None = None) -> dict[str, Any]:
        device = map_location if isinstance(map_location, str | torch.device) else "cpu"
        return load_checkpoint_dir(path, device)

    def remove_checkpoint(self, path: str | Path) -> None:
        p = Path(path)
        if p.is_dir():
            shutil.rmtree(p)
        elif p.exists():
            p.unlink()


# ----------------------------------------------------------------------------- final weights
def save_weights(path: str | Path, state_dict: dict[str, torch.Tensor], cfg: PlannerModelConfig) -> Path:
    """``model.safetensors`` with the model config JSON in its metadata, atomically."""
    final = Path(path)
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = final.parent / f".{final.name}.tmp-{uuid.uuid4().hex[:8]}"
    tensors = {k: v.detach().to("cpu").contiguous().clone() for k, v in state_dict.items()}
    try:
        save_file(tensors, str(tmp), metadata={"format": WEIGHTS_FORMAT, "model_config": cfg.to_json(),
                                               "tensors_sha256": _tensor_digest(tensors)})
        _fsync(tmp)
        os.replace(tmp, final)
        _fsync(final.parent)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return final


def _config_from(meta: dict[str, str] | None, sibling: Path, source: Path) -> PlannerModelConfig:
    try:
        if meta and "model_config" in meta:
            return PlannerModelConfig.from_json(meta["model_config"], str(source))
        if sibling.is_file():
            run = json.loads(sibling.read_text())
            if not isinstance(run, dict):
                raise DataError(sibling, "<root>", type(run).__name__, "a run config must be a JSON object")
            return PlannerModelConfig.from_dict(run.get("model", run), str(sibling))
    except (DataError, ValueError, UnicodeDecodeError, RecursionError, OSError) as exc:
        raise CheckpointError(f"{source}: its model config is invalid ({' '.join(str(exc).split())[:300]})") from None
    raise CheckpointError(f"{source}: no model config (neither in the file's metadata nor in {sibling})")


def min_parameters(cfg: PlannerModelConfig) -> int:
    """A lower bound on the parameter count of ``PlannerModel(cfg)`` (attention and MLP matrices of
    every layer, the Fourier embeddings and the semantic projection; the real count is 2-9x this).
    PlanTF (``architecture`` plantf) has no decoder: its ``decoder_layers`` build nothing. Diffusion
    Planner's decoder layers are DiT blocks and it has no Fourier embedding. UrbanDriver's encoder layers
    are PointNet layers (3·D² each), its one attention layer holds 4·D² and its head's middle layer
    (r·D)², with no Fourier embedding."""
    if cfg.architecture == "urbandriver":
        return (3 * cfg.encoder_layers + 4) * cfg.dim**2 + (cfg.mlp_ratio * cfg.dim) ** 2
    layers = cfg.encoder_layers + (cfg.decoder_layers if cfg.architecture != "plantf" else 0)
    fourier = 12 * cfg.fourier_bands * cfg.dim if cfg.architecture != "diffusion" else 0
    return layers * (4 + 2 * cfg.mlp_ratio) * cfg.dim**2 + fourier + cfg.semantic_dim * cfg.dim


def check_weights_fit(cfg: PlannerModelConfig, numel: int, source: str | Path) -> None:
    """Refuse a config that declares a model larger than the weights present, before any module is
    built from it (the config is read from the file, so it could ask for gigabytes)."""
    need = min_parameters(cfg)
    if need > numel:
        raise CheckpointError(f"{source}: the model config declares at least {need} parameters (dim={cfg.dim}, "
                              f"{cfg.encoder_layers}+{cfg.decoder_layers} layers), the weights hold only {numel}")


def load_weights(path: str | Path) -> tuple[dict[str, torch.Tensor], PlannerModelConfig]:
    """Model weights and config from a RUN directory, a ``.safetensors`` file or a training
    checkpoint directory (``*.ckpt``), or ``pretrained:NAME``, a planner shipped with the package
    (``diffplan.training.pretrained``). The config is validated and checked against the size of the
    weights before anything is built from it (``check_weights_fit``)."""
    from diffplan.training.pretrained import resolve

    p = resolve(path)
    if p.is_dir() and (p / STATE_FILE).exists():
        ckpt = load_checkpoint_dir(p)
        hparams = ckpt.get("hyper_parameters", {})
        if not isinstance(hparams, dict) or not isinstance(hparams.get("model"), dict):
            raise CheckpointError(f"{p}: the checkpoint's hyper-parameters hold no model config")
        try:
            cfg = PlannerModelConfig.from_dict(hparams["model"], str(p))
        except DataError as exc:
            raise CheckpointError(f"{p}: its model config is invalid ({exc})") from exc
        state = ckpt.get("state_dict")
        if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
            raise CheckpointError(f"{p}: the checkpoint holds no state_dict of tensors")
        weights = {k.removeprefix("model."): v for k, v in state.items()
                   if isinstance(k, str) and k.startswith("model.")}
        check_weights_fit(cfg, sum(v.numel() for v in weights.values()), p)
        return weights, cfg
    if p.is_dir():
        p = p / WEIGHTS_FILE
    if not p.is_file():
        raise CheckpointError(f"{p}: no such weights file (expected a RUN directory, a .safetensors file "
                              "or a *.ckpt checkpoint directory)")
    try:
        with safe_open(str(p), "pt") as f:
            meta = f.metadata()
            numel = sum(math.prod(f.get_slice(k).get_shape()) for k in f.keys())  # noqa: SIM118  (the header only)
        cfg = _config_from(meta, p.parent / CONFIG_FILE, p)
        check_weights_fit(cfg, numel, p)
        weights = load_file(str(p))
    except (SafetensorError, OSError, ValueError) as exc:
        raise CheckpointError(f"{p}: corrupted or truncated weights file ({exc})") from exc
    expected = (meta or {}).get("tensors_sha256")
    if expected is not None and _tensor_digest(weights) != expected:
        raise CheckpointError(f"{p}: checksum mismatch, the weights file is corrupted")
    return weights, cfg
