"""Training: optimiser set-up, safetensors+JSON checkpoints, the CLI end to end on a SUMO feature
cache, and resume after a real kill -9."""

from __future__ import annotations

import copy
import csv
import json
import os
import pickle
import subprocess
import sys
import textwrap
from dataclasses import replace
from pathlib import Path
from typing import Any

import lightning as L
import numpy as np
import pytest
import torch
from lightning.pytorch.callbacks import Callback

from diffplan.cli import main
from diffplan.errors import CheckpointError, DataError, DiffplanError
from diffplan.features.batch import FeatureConfig
from diffplan.model.config import PlannerModelConfig, preset
from diffplan.model.planner_model import PlannerModel
from diffplan.training.checkpoint import (
    latest_checkpoint,
    load_checkpoint_dir,
    load_weights,
    remove_stale_temporaries,
    save_checkpoint_dir,
    save_weights,
)
from diffplan.training.module import TRAIN_PRESETS, TrainConfig, WarmupCosine, apply_overrides, parameter_groups
from diffplan.training.train import train

REPO = Path(__file__).resolve().parents[2]
# small enough for two shared CPU cores; the feature config differs from the default on purpose
SMALL = {"dim": 32, "fourier_bands": 8, "num_modes": 4, "batch_size": 8}
FEATURES = FeatureConfig(num_agents=8, num_lanes=16, num_ref_lines=3, num_crosswalks=2)


@pytest.fixture(scope="module")
def cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two short SUMO recordings (one goes to val) built into a feature cache."""
    from diffplan.features.dataset import build_dataset
    from diffplan.scenario import sumo_gen

    logs = tmp_path_factory.mktemp("sumo")
    for seed in (0, 1):
        sumo_gen.generate("cross", logs / f"cross_s{seed}", minutes=0.6, seed=seed)
    out = tmp_path_factory.mktemp("cache") / "ds"
    manifest = build_dataset([logs], out, augment="none", sample_every=10, cfg=FEATURES)
    assert manifest.num_samples >= 16
    return out


# ----------------------------------------------------------------------------- optimiser
def test_weight_decay_only_on_weight_matrices() -> None:
    model = PlannerModel(preset("tiny"))
    groups = parameter_groups(model, 1e-4)
    decay, no_decay = ({id(p) for p in g["params"]} for g in groups)
    assert groups[0]["weight_decay"] == 1e-4 and groups[1]["weight_decay"] == 0.0
    assert not decay & no_decay and len(decay | no_decay) == len(list(model.parameters()))
    owner = {id(p): (type(mod), name) for mod in model.modules() for name, p in mod.named_parameters(recurse=False)}
    for pid in decay:
        kind, name = owner[pid]
        assert (issubclass(kind, torch.nn.Linear) and name == "weight") or name == "in_proj_weight", (kind, name)
    for pid in no_decay:
        kind, name = owner[pid]
        assert name == "bias" or kind in (torch.nn.LayerNorm, torch.nn.Embedding) or not name.endswith("weight"), (
            kind, name)
    assert id(model.decoder.m_emb) in no_decay and id(model.type_emb.weight) in no_decay
    assert id(model.encoder[0].attn.in_proj_weight) in decay and id(model.encoder[0].norm1.weight) in no_decay


def test_warmup_then_cosine_by_hand() -> None:
    f = WarmupCosine(warmup=4, total=14, floor=0.1)
    assert [f(s) for s in range(4)] == pytest.approx([0.2, 0.4, 0.6, 0.8])
    assert f(4) == pytest.approx(1.0)
    assert f(9) == pytest.approx(0.1 + 0.9 * 0.5)  # half way through the cosine
    assert f(14) == pytest.approx(0.1) and f(100) == pytest.approx(0.1)


def test_overrides_reach_the_right_config_and_reject_unknown_keys() -> None:
    m, t = apply_overrides(preset("tiny"), TRAIN_PRESETS["tiny"], {"dim": 32, "lr": 5e-4, "train.epochs": 3,
                                                                     "features.num_ref_lines": 4})
    assert (m.dim, t.lr, t.epochs, m.features.num_ref_lines) == (32, 5e-4, 3, 4)
    with pytest.raises(DataError, match="unknown setting"):
        apply_overrides(preset("tiny"), TRAIN_PRESETS["tiny"], {"colour": 1})
    for bad in (2.5, True, "3"):
        with pytest.raises(DataError, match="must be an integer"):
            apply_overrides(preset("tiny"), TRAIN_PRESETS["tiny"], {"epochs": bad})
    with pytest.raises(DataError, match="must be a number"):
        apply_overrides(preset("tiny"), TRAIN_PRESETS["tiny"], {"lr": "fast"})
    assert apply_overrides(preset("tiny"), TRAIN_PRESETS["tiny"], {"epochs": 2.0})[1].epochs == 2
    overrides = {"loss_velocity": 1, "loss_velocity_form": "relative"}
    _, t = apply_overrides(preset("tiny"), TRAIN_PRESETS["tiny"], overrides)
    assert t.loss_weights.velocity == 1.0 and t.loss_weights.velocity_form == "relative"
    with pytest.raises(DataError, match="must be a string"):
        apply_overrides(preset("tiny"), TRAIN_PRESETS["tiny"], {"loss_velocity_form": 2})
    with pytest.raises(DataError, match=r"loss_velocity_form.*percent.*one of absolute, relative"):
        apply_overrides(preset("tiny"), TRAIN_PRESETS["tiny"], {"loss_velocity_form": "percent"})


def test_the_standard_profile_is_a_budget_for_the_tiny_network() -> None:
    """``standard`` = the tiny network with PlanTF's state dropout 0.75 and headings from the plan's
    motion at inference, PlanTF's perturbation, the start samples repeated, the relative velocity
    loss, and thousands of optimizer steps on the full real training split (38,065 samples with
    ``--subjects all``); the last weights are the run's (closed-loop selection on a dozen scenarios
    measured worse, docs/results.md)."""
    assert preset("standard") == replace(preset("tiny"), ego_state_dropout=0.75, plan_heading="motion")
    std = TRAIN_PRESETS["standard"]
    assert 0.0 < std.perturb_prob < 1.0 and std.select_scenarios == 0 and std.start_repeats == 4
    assert std.loss_weights.velocity == 1.0 and std.loss_weights.velocity_form == "relative"
    steps = std.epochs * (38_065 // std.batch_size)
    assert 2_000 <= steps <= 10_000 and std.checkpoint_every < steps // std.epochs


# ----------------------------------------------------------------------------- checkpoint files
def _sample_checkpoint() -> dict[str, Any]:
    return {"epoch": 2, "global_step": 7, "state_dict": {"w": torch.randn(3, 4), "n": torch.tensor(5)},
            "optimizer_states": [{"state": {0: {"step": torch.tensor(7.0), "exp_avg": torch.ones(2)}},
                                  "param_groups": [{"lr": 1e-3, "betas": (0.9, 0.999), "params": [0]}]}],
            "loops": {"fit_loop": {"nested": [1, 2.5, None, True, "x"]}}, "odd": {"__tensor__": "not a marker"},
            "path": Path("/tmp/x"), "inf": float("inf")}


def test_checkpoint_round_trip_keeps_types(tmp_path: Path) -> None:
    ckpt = _sample_checkpoint()
    save_checkpoint_dir(ckpt, tmp_path / "a.ckpt")
    back = load_checkpoint_dir(tmp_path / "a.ckpt")
    assert torch.equal(back["state_dict"]["w"], ckpt["state_dict"]["w"])
    assert back["state_dict"]["n"].dtype == torch.int64
    state = back["optimizer_states"][0]
    assert list(state["state"]) == [0] and torch.equal(state["state"][0]["exp_avg"], torch.ones(2))
    assert state["param_groups"][0]["betas"] == (0.9, 0.999)
    assert back["loops"] == ckpt["loops"] and back["odd"] == {"__tensor__": "not a marker"}
    assert back["path"] == Path("/tmp/x") and back["inf"] == float("inf")
    # overwriting in place is atomic too and leaves no temporaries
    save_checkpoint_dir({**ckpt, "global_step": 8}, tmp_path / "a.ckpt")
    assert load_checkpoint_dir(tmp_path / "a.ckpt")["global_step"] == 8
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.ckpt"]
    with pytest.raises(CheckpointError, match="cannot store"):
        save_checkpoint_dir({"fn": object()}, tmp_path / "b.ckpt")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.ckpt"]


def test_corrupted_truncated_or_missing_checkpoints_raise(tmp_path: Path) -> None:
    save_checkpoint_dir(_sample_checkpoint(), tmp_path / "c.ckpt")
    tensors = tmp_path / "c.ckpt" / "tensors.safetensors"
    data = bytearray(tensors.read_bytes())
    data[-3] ^= 0xFF
    tensors.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="checksum mismatch"):
        load_checkpoint_dir(tmp_path / "c.ckpt")
    tensors.write_bytes(bytes(data[: len(data) // 2]))
    with pytest.raises(CheckpointError, match="corrupted or truncated"):
        load_checkpoint_dir(tmp_path / "c.ckpt")
    (tmp_path / "c.ckpt" / "state.json").write_text('{"format": "diffplan-checkpoint/1", "checkp')
    with pytest.raises(CheckpointError, match="corrupted checkpoint state"):
        load_checkpoint_dir(tmp_path / "c.ckpt")
    with pytest.raises(CheckpointError, match="not a checkpoint"):
        load_checkpoint_dir(tmp_path / "missing.ckpt")

    cfg = PlannerModelConfig(dim=32, heads=4, encoder_layers=1, decoder_layers=1, num_modes=2, fourier_bands=4)
    weights = save_weights(tmp_path / "model.safetensors", PlannerModel(cfg).state_dict(), cfg)
    good = weights.read_bytes()
    weights.write_bytes(good[: len(good) - 100])
    with pytest.raises(CheckpointError, match="corrupted or truncated"):
        load_weights(weights)
    flipped = bytearray(good)
    flipped[-1] ^= 0x01
    weights.write_bytes(bytes(flipped))
    with pytest.raises(CheckpointError, match="checksum mismatch"):
        load_weights(weights)
    with pytest.raises(CheckpointError, match="no such weights file"):
        load_weights(tmp_path / "nothing")


def test_loading_never_unpickles(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    cfg = PlannerModelConfig(dim=32, heads=4, encoder_layers=1, decoder_layers=1, num_modes=2, fourier_bands=4)
    save_checkpoint_dir(_sample_checkpoint(), tmp_path / "d.ckpt")
    save_weights(tmp_path / "model.safetensors", PlannerModel(cfg).state_dict(), cfg)

    def refuse(*args: object, **kw: object) -> None:
        raise AssertionError("unpickling attempted")

    for mod, name in ((pickle, "load"), (pickle, "loads"), (pickle, "Unpickler"), (torch, "load")):
        monkeypatch.setattr(mod, name, refuse)
    assert load_checkpoint_dir(tmp_path / "d.ckpt")["global_step"] == 7
    weights, back = load_weights(tmp_path / "model.safetensors")
    assert back == cfg and set(weights) == set(PlannerModel(cfg).state_dict())


def test_latest_checkpoint_ignores_leftovers_of_a_killed_save(tmp_path: Path) -> None:
    for step in (4, 12, 8):
        save_checkpoint_dir({"global_step": step}, tmp_path / f"step={step:08d}.ckpt")
    (tmp_path / ".step=00000016.ckpt.tmp-1234abcd").mkdir()  # what a kill during a save leaves
    assert latest_checkpoint(tmp_path) == tmp_path / "step=00000012.ckpt"
    # a kill between the two renames of an overwrite leaves the previous version as .old: restored
    (tmp_path / "step=00000012.ckpt").rename(tmp_path / ".step=00000012.ckpt.old-9f9f9f9f")
    assert remove_stale_temporaries(tmp_path) == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["step=00000004.ckpt", "step=00000008.ckpt",
                                                          "step=00000012.ckpt"]
    assert latest_checkpoint(tmp_path / "nope") is None


# ----------------------------------------------------------------------------- training end to end
def test_cli_trains_end_to_end_and_writes_safetensors_and_json(cache: Path, tmp_path: Path,
                                                               capsys: pytest.CaptureFixture[str]) -> None:
    run = tmp_path / "run"
    args = ["train", "--preset", "tiny", "--data", str(cache), "-o", str(run), "--epochs", "1", "--max-steps", "3",
            "--batch-size", "8", "--checkpoint-every", "2", "--no-progress", "--set", "dim=32",
            "--set", "fourier_bands=8"]
    assert main(args) == 0
    assert "trained 3 steps" in capsys.readouterr().out
    config = json.loads((run / "config.json").read_text())
    manifest = json.loads((cache / "manifest.json").read_text())
    assert config["model"]["features"] == manifest["options"]["features"]  # the planner rebuilds these
    assert config["model"]["dim"] == 32 and config["result"]["global_step"] == 3
    weights, cfg = load_weights(run)
    assert cfg.features == FEATURES and cfg.dim == 32
    PlannerModel(cfg).load_state_dict(weights, strict=True)
    ckpt = latest_checkpoint(run / "checkpoints")
    assert ckpt is not None and ckpt.name == "step=00000002.ckpt"
    assert sorted(p.name for p in ckpt.iterdir()) == ["state.json", "tensors.safetensors"]
    weights_ckpt, cfg_ckpt = load_weights(ckpt)  # a training checkpoint serves the planner as well
    assert cfg_ckpt == cfg and set(weights_ckpt) == set(weights)
    header = (next((run / "logs").glob("version_*")) / "metrics.csv").read_text().splitlines()[0]
    assert "train/total_epoch" in header
    # the run exists: without --resume it is refused with one clear line
    assert main(args) == 2
    assert "already holds a run" in capsys.readouterr().err
    assert main(["train", "--data", str(tmp_path / "none"), "-o", str(tmp_path / "r2")]) == 2
    assert "no such feature cache" in capsys.readouterr().err


KILL_SCRIPT = textwrap.dedent("""
    import os, signal, sys
    from pathlib import Path
    from lightning.pytorch.callbacks import Callback
    from diffplan.training.train import train

    class KillAtStep(Callback):
        def on_train_batch_end(self, trainer, *args):
            if trainer.global_step == {kill_at}:
                os.kill(os.getpid(), signal.SIGKILL)  # no clean-up of any kind

    overrides = {overrides}
    train("tiny", Path(sys.argv[1]), Path(sys.argv[2]), overrides, progress=False, callbacks=[KillAtStep()])
""")


class _Capture(Callback):
    """What the resumed run starts from."""

    def __init__(self) -> None:
        self.step = -1
        self.optimizer: dict[str, Any] = {}
        self.weights: dict[str, torch.Tensor] = {}

    def on_train_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self.step = trainer.global_step
        self.optimizer = copy.deepcopy(trainer.optimizers[0].state_dict())  # live tensors change later
        self.weights = {k: v.clone() for k, v in pl_module.state_dict().items()}


@pytest.fixture(scope="module")
def killed_run(cache: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any]]:
    run = tmp_path_factory.mktemp("killed") / "run"
    overrides = {**SMALL, "epochs": 3, "max_steps": 8, "checkpoint_every": 2}
    _kill_9_at(cache, run, overrides, 5)
    return run, overrides


def _kill_9_at(cache: Path, run: Path, overrides: dict[str, Any], step: int) -> None:
    """Train in a child process that SIGKILLs itself once ``step`` optimizer steps are done."""
    script = run.parent / f"kill_{run.name}.py"
    script.write_text(KILL_SCRIPT.replace("{overrides}", repr(overrides)).replace("{kill_at}", str(step)))
    env = {**os.environ, "PYTHONPATH": str(REPO / "src")}
    proc = subprocess.run([sys.executable, str(script), str(cache), str(run)], env=env, capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == -9, proc.stderr[-2000:]


def test_resume_after_kill_continues_from_the_last_checkpoint(cache: Path,
                                                              killed_run: tuple[Path, dict[str, Any]]) -> None:
    run, overrides = killed_run
    assert not (run / "model.safetensors").exists()  # the killed run never finished
    last = latest_checkpoint(run / "checkpoints")
    assert last is not None and last.name == "step=00000004.ckpt"
    saved = load_checkpoint_dir(last)
    with pytest.raises(DiffplanError, match="different train config"):
        train("tiny", cache, run, {**overrides, "lr": 1e-4}, resume=True, progress=False)
    cap = _Capture()
    result = train("tiny", cache, run, overrides, resume=True, progress=False, callbacks=[cap])
    assert result.resumed_from == last
    # same step counter, same optimizer state, same weights as the checkpoint
    assert cap.step == saved["global_step"] == 4
    opt_saved = saved["optimizer_states"][0]
    assert set(cap.optimizer["state"]) == set(opt_saved["state"])
    for k, st in opt_saved["state"].items():
        for name in ("step", "exp_avg", "exp_avg_sq"):
            assert torch.equal(cap.optimizer["state"][k][name], st[name]), (k, name)
    assert cap.optimizer["param_groups"][0]["lr"] == pytest.approx(opt_saved["param_groups"][0]["lr"])
    for k, v in saved["state_dict"].items():
        assert torch.equal(cap.weights[k], v), k
    assert result.global_step == 8 and (run / "model.safetensors").is_file()


class _Batches(Callback):
    """Each training batch's ego states and futures, by the optimizer steps done before it."""

    def __init__(self) -> None:
        self.seen: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}

    def on_train_batch_start(self, trainer: L.Trainer, pl_module: L.LightningModule, batch: Any,
                             batch_idx: int) -> None:
        self.seen[trainer.global_step] = (batch.ego_state.clone(), batch.ego_future.clone())


def test_a_run_resumed_mid_epoch_trains_on_the_batches_of_an_uninterrupted_one(cache: Path,
                                                                                 tmp_path: Path) -> None:
    """Killed one batch into its second epoch, the resumed run goes on with that epoch's own order
    (not the first epoch's) and with the batches the epoch had not drawn yet (not its first ones
    again), perturbations included: from the checkpoint on it sees what an uninterrupted run sees."""
    from diffplan.features.dataset import CachedDataset

    per_epoch = -(-len(CachedDataset(cache, "train")) // SMALL["batch_size"])
    assert per_epoch >= 3, "the test cache needs a few batches per epoch"
    overrides = {**SMALL, "epochs": 3, "max_steps": per_epoch + 4, "checkpoint_every": 1, "perturb_prob": 0.5}
    whole = _Batches()
    train("tiny", cache, tmp_path / "whole", overrides, progress=False, callbacks=[whole])
    run = tmp_path / "killed"
    _kill_9_at(cache, run, overrides, per_epoch + 2)  # its last whole checkpoint: one batch into epoch 1
    last = latest_checkpoint(run / "checkpoints")
    assert last is not None and load_checkpoint_dir(last)["global_step"] in (per_epoch + 1, per_epoch + 2)
    resumed = _Batches()
    result = train("tiny", cache, run, overrides, resume=True, progress=False, callbacks=[resumed])
    assert result.global_step == per_epoch + 4
    assert min(resumed.seen) > per_epoch and sorted(resumed.seen) == [s for s in sorted(whole.seen)
                                                                      if s >= min(resumed.seen)]
    for step, (state, future) in resumed.seen.items():
        assert torch.equal(state, whole.seen[step][0]) and torch.equal(future, whole.seen[step][1]), step


def test_a_corrupted_checkpoint_stops_resume_with_a_clear_error(cache: Path,
                                                                killed_run: tuple[Path, dict[str, Any]],
                                                                tmp_path: Path) -> None:
    run, overrides = killed_run
    last = latest_checkpoint(run / "checkpoints")
    assert last is not None
    tensors = last / "tensors.safetensors"
    tensors.write_bytes(tensors.read_bytes()[:1000])
    with pytest.raises(CheckpointError, match="checksum mismatch"):
        train("tiny", cache, run, overrides, resume=True, progress=False)


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without a GPU")
def test_asking_for_a_missing_gpu_is_one_clear_error_and_leaves_no_run(cache: Path, tmp_path: Path) -> None:
    with pytest.raises(DiffplanError, match="cannot set up training on accelerator='gpu'"):
        train("tiny", cache, tmp_path / "run", SMALL, accelerator="gpu", progress=False)
    assert not (tmp_path / "run").exists()


def test_module_plug_points_for_the_llm_and_the_optimizer() -> None:
    """``semantic`` feeds F_sem from the scene encoding; ``refine`` replaces the target trajectory."""
    import numpy as np

    from diffplan.features.batch import collate
    from diffplan.model.losses import Refinement
    from diffplan.training.module import PlannerModule
    from tests.model.synthetic import random_features

    model_cfg, train_cfg = apply_overrides(preset("tiny"), TRAIN_PRESETS["tiny"], {**SMALL, "semantic_dim": 128})
    module = PlannerModule(model_cfg.to_dict(), train_cfg.to_dict()).eval()
    batch = collate([random_features(np.random.default_rng(i)) for i in range(2)])
    seen: dict[str, Any] = {}

    def semantic(b: Any, scene: Any) -> tuple[torch.Tensor, torch.Tensor]:
        seen["tokens"] = scene.tokens.shape
        return torch.ones(2, 1, 128), torch.ones(2, 1, dtype=torch.bool)

    def refine(traj: torch.Tensor, out: Any, b: Any) -> Refinement:
        seen["init"] = traj
        return Refinement(b.ego_future.clone(), torch.tensor(2.0))

    module.semantic, module.refine = semantic, refine
    with torch.no_grad():
        out, loss = module.losses(batch)
        direct = module.model(batch, semantic=torch.ones(2, 1, 128))
    assert seen["tokens"][0] == 2 and seen["init"].shape == (2, 80, 4)
    assert torch.equal(out.best, direct.best)
    assert float(loss.plan) == 0.0 and float(loss.cost) == 2.0


# ----------------------------------------------------------------------------- hostile input
def test_config_validation_order_and_bounds() -> None:
    """heads=0 used to raise ZeroDivisionError from ``dim % heads``; sizes read from a file are bounded."""
    for bad in ({"heads": 0}, {"dim": 4096}, {"dim": 30}, {"dropout": float("nan")}, {"dim": 64.0},
                {"features": {"num_agents": 10**7}}, {"features": {"query_radius": float("nan")}},
                {"features": {"lane_points": True}}, {"refine_lm": {"max_iterations": 10**9}},
                {"position_scale": 10**400}):
        with pytest.raises(DataError) as info:
            PlannerModelConfig.from_dict(bad, "cfg.json")
        assert "\n" not in str(info.value)
    with pytest.raises(DataError, match="query_radius"):
        FeatureConfig(query_radius=float("inf"))


def _state(path: Path) -> dict[str, Any]:
    data: dict[str, Any] = json.loads((path / "state.json").read_text())
    return data


@pytest.mark.parametrize("text", ["[1, 2]", '"text"', '{"format": "diffplan-checkpoint/2", "checkpoint": [1]}',
                                  "{" * 5000, '{"format": "diffplan-checkpoint/2", "chec', "\udcff"])
def test_malformed_checkpoint_state_is_a_checkpoint_error(tmp_path: Path, text: str) -> None:
    save_checkpoint_dir(_sample_checkpoint(), tmp_path / "c.ckpt")
    (tmp_path / "c.ckpt" / "state.json").write_text(text, errors="surrogateescape")
    with pytest.raises(CheckpointError) as info:
        load_checkpoint_dir(tmp_path / "c.ckpt")
    assert "\n" not in str(info.value)
    with pytest.raises(CheckpointError):
        latest_checkpoint(tmp_path)


def test_checkpoint_state_is_checksummed(tmp_path: Path) -> None:
    save_checkpoint_dir(_sample_checkpoint(), tmp_path / "c.ckpt")
    state = _state(tmp_path / "c.ckpt")
    assert len(state["state_sha256"]) == 64
    state["checkpoint"]["global_step"] = 1000  # an edit that keeps the JSON valid
    (tmp_path / "c.ckpt" / "state.json").write_text(json.dumps(state))
    with pytest.raises(CheckpointError, match="state was altered or corrupted"):
        load_checkpoint_dir(tmp_path / "c.ckpt")
    # malformed markers behind a valid checksum (as a buggy writer could leave) are still one clear error
    for tree in ({"x": {"__tuple__": 5}}, {"x": {"__dict__": [[1]]}}, {"x": {"__tensor__": [1]}},
                 {"global_step": "7"}):
        state = {"format": "diffplan-checkpoint/2", "tensors_sha256": state["tensors_sha256"], "num_tensors": 3,
                 "checkpoint": tree}
        from diffplan.training.checkpoint import _state_digest

        state["state_sha256"] = _state_digest(state)
        (tmp_path / "c.ckpt" / "state.json").write_text(json.dumps(state))
        with pytest.raises(CheckpointError):
            load_checkpoint_dir(tmp_path / "c.ckpt") if "global_step" not in tree else latest_checkpoint(tmp_path)


def test_weights_config_larger_than_the_weights_is_refused(tmp_path: Path) -> None:
    cfg = PlannerModelConfig(dim=32, heads=4, encoder_layers=1, decoder_layers=1, num_modes=2, fourier_bands=4)
    big = PlannerModelConfig(dim=2048, heads=4, encoder_layers=48, decoder_layers=48, num_modes=2, fourier_bands=4)
    path = save_weights(tmp_path / "model.safetensors", PlannerModel(cfg).state_dict(), big)
    with pytest.raises(CheckpointError, match="declares at least"):
        load_weights(path)
    (tmp_path / "config.json").write_text("[1, 2]")
    from safetensors.torch import save_file

    save_file(PlannerModel(cfg).state_dict(), str(path))  # no config in the metadata: the sibling is read
    with pytest.raises(CheckpointError, match="invalid"):
        load_weights(path)


def test_resume_with_a_malformed_run_config_is_one_line(cache: Path, tmp_path: Path,
                                                        capsys: pytest.CaptureFixture[str]) -> None:
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    save_checkpoint_dir({"global_step": 2}, run / "checkpoints" / "step=00000002.ckpt")
    for text in ("[1, 2]", '"text"', '{"model": ', "\x00\xff"):
        (run / "config.json").write_text(text, errors="surrogateescape")
        assert main(["train", "--data", str(cache), "-o", str(run), "--resume", "--no-progress"]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "config.json" in err, err


def test_train_threads_sets_torchs_threads_for_the_run(cache: Path, tmp_path: Path,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    args = ["train", "--data", str(cache), "--no-progress", "--max-steps", "1", "--batch-size", "8",
            "--set", "dim=32", "--set", "fourier_bands=8", "--set", "num_modes=4"]
    assert main([*args, "-o", str(tmp_path / "bad"), "--threads", "-1"]) == 2
    assert "--threads -1" in capsys.readouterr().err and not (tmp_path / "bad").exists()
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        assert main([*args, "-o", str(tmp_path / "one"), "--threads", "1"]) == 0
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)


def test_a_run_that_failed_on_its_data_can_simply_be_rerun(cache: Path, tmp_path: Path,
                                                           capsys: pytest.CaptureFixture[str]) -> None:
    """A train that fails on bad data leaves RUN/config.json but no checkpoint: not a started run."""
    bad = tmp_path / "bad-cache"
    bad.mkdir()
    (bad / "manifest.json").write_text("[]")
    run = tmp_path / "run"
    args = ["train", "-o", str(run), "--no-progress", "--max-steps", "1", "--batch-size", "8",
            "--set", "dim=32", "--set", "fourier_bands=8", "--set", "num_modes=4"]
    assert main([*args, "--data", str(bad)]) == 2
    assert "manifest" in capsys.readouterr().err
    (run).mkdir(exist_ok=True)
    (run / "config.json").write_text(json.dumps({"preset": "tiny", "model": {}, "train": {}}))  # left behind
    assert main([*args, "--data", str(cache)]) == 0
    assert "trained 1 steps" in capsys.readouterr().out


def test_kill_9_of_the_cli_then_resume_continues_from_the_last_checkpoint(cache: Path, tmp_path: Path) -> None:
    """SIGKILL of a real ``diffplan train`` process once its first checkpoint exists; --resume then starts
    from that checkpoint's step (at most one interval lost) and finishes the run."""
    import signal
    import time

    run = tmp_path / "run"
    overrides = {**SMALL, "epochs": 5, "max_steps": 10, "checkpoint_every": 2}
    cli = [sys.executable, "-m", "diffplan.cli", "train", "--preset", "tiny", "--data", str(cache), "-o", str(run),
           "--no-progress", "--epochs", "5", "--max-steps", "10", "--checkpoint-every", "2", "--batch-size", "8",
           *(a for k in ("dim", "fourier_bands", "num_modes") for a in ("--set", f"{k}={SMALL[k]}"))]
    env = {**os.environ, "PYTHONPATH": str(REPO / "src")}
    proc = subprocess.Popen(cli, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 120
        while latest_checkpoint(run / "checkpoints") is None:
            assert proc.poll() is None, proc.stderr.read().decode()[-2000:] if proc.stderr else ""
            assert time.monotonic() < deadline, "no checkpoint within 120 s"
            time.sleep(0.05)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == -signal.SIGKILL
    assert not (run / "model.safetensors").exists()
    last = latest_checkpoint(run / "checkpoints")
    assert last is not None
    step = load_checkpoint_dir(last)["global_step"]  # whole and verified: nothing half-written
    assert step >= 2 and step % 2 == 0
    with pytest.raises(DiffplanError, match="already holds a run"):  # a started run is never overwritten
        train("tiny", cache, run, overrides, progress=False)
    cap = _Capture()
    result = train("tiny", cache, run, overrides, resume=True, progress=False, callbacks=[cap])
    assert cap.step == step and result.resumed_from == last
    assert result.global_step == 10 and (run / "model.safetensors").is_file()


# ----------------------------------------------------------------------------- model selection
def test_keeps_newer_unless_the_kept_weights_drove_significantly_better() -> None:
    from diffplan.training.selection import SelectionPoint, keeps_newer

    def point(epoch: int, scores: list[float]) -> SelectionPoint:
        return SelectionPoint(epoch, 100 * epoch, 100 * sum(scores) / len(scores), len(scores), 1.0, tuple(scores))

    kept = point(1, [0.9, 0.8, 1.0, 0.7, 0.9, 0.8, 1.0, 0.6, 0.9, 0.8, 0.7, 0.9])
    # one scenario worse by 0.8, the rest equal: a lower mean (-6.7 points), not a significant one
    one_worse = point(2, [0.1, *kept.scores[1:]])
    assert one_worse.score < kept.score and keeps_newer(kept, one_worse)
    # every scenario worse: significant, the kept weights stay
    all_worse = point(2, [v - 0.3 for v in kept.scores])
    assert not keeps_newer(kept, all_worse)
    assert keeps_newer(kept, point(2, [min(1.0, v + 0.1) for v in kept.scores]))
    # too few scenarios to tell: always the newest
    assert keeps_newer(point(1, list(kept.scores[:5])), point(2, [v - 0.3 for v in kept.scores[:5]]))
    # a point from a checkpoint written before per-scenario scores were kept: the mean decides
    legacy = SelectionPoint(1, 100, kept.score, 12, 1.0)
    assert not keeps_newer(legacy, one_worse) and keeps_newer(legacy, point(2, [1.0] * 12))


def test_closed_loop_selection_keeps_the_newest_weights_unless_significantly_worse(cache: Path,
                                                                                  tmp_path: Path) -> None:
    from diffplan.evaluation.planners import PlannerSpec
    from diffplan.evaluation.runner import evaluate_scenario
    from diffplan.evaluation.scenarios import validation_recordings, validation_scenarios
    from diffplan.sim.simulator import SimConfig

    # only the validation recording is loaded, and its scenarios are from it alone
    manifest = json.loads((cache / "manifest.json").read_text())
    val = manifest["split"]["recordings"]["val"]
    assert [p.parent.name for _, p in validation_recordings(cache)] == [v.split(":", 1)[1] for v in val]
    scenarios = validation_scenarios([], cache)
    assert scenarios and {f"{s.metadata.source}:{s.metadata.recording}" for s in scenarios} <= set(val)

    run = tmp_path / "run"
    result = train("tiny", cache, run, {**SMALL, "epochs": 2, "warmup_epochs": 0.0, "select_scenarios": 2,
                                        "select_every": 1}, progress=False)
    chosen = json.loads((run / "config.json").read_text())["result"]["selection"]
    history = chosen["history"]
    assert [p["epoch"] for p in history] == [1, 2] and chosen["num_scenarios"] == 2
    assert all(len(p["scores"]) == 2 and p["score"] == pytest.approx(50 * sum(p["scores"])) for p in history)
    # two scenarios are too few for a paired difference: the newest weights are kept
    best = history[-1]
    assert chosen["best"]["score"] == best["score"] and chosen["best"]["step"] == best["step"]
    assert (run / "last.safetensors").is_file() and not (run / "best.safetensors").exists()
    # the run's weights are the selected ones: driven again through the public evaluation path they
    # score what the selection logged (same scenarios, same process, deterministic simulation)
    picked = [s for s in scenarios if s.id in set(chosen["scenario_ids"])]
    again = [evaluate_scenario(s, PlannerSpec("learned", str(run / "model.safetensors")), SimConfig())[0].score
             for s in picked]
    assert 100 * sum(again) / len(again) == pytest.approx(best["score"], abs=1e-6)
    weights, _ = load_weights(run / "model.safetensors")
    last, _ = load_weights(run / "last.safetensors")
    same = all(torch.equal(weights[k], last[k]) for k in weights)
    assert same == (best["epoch"] == 2)
    metrics = (next((run / "logs").glob("version_*")) / "metrics.csv").read_text().splitlines()[0]
    header = metrics.split(",")
    assert "val/closed_loop" in header and "val/ade" in header and "val/cls" in header  # no key shared
    rows = list(csv.DictReader((next((run / "logs").glob("version_*")) / "metrics.csv").open()))
    logged = [float(r["val/closed_loop"]) for r in rows if r["val/closed_loop"]]
    assert logged == pytest.approx([p["score"] for p in history])  # the closed-loop score, not a loss
    assert result.global_step > 0


def test_split_test_leaves_out_the_selection_scenarios_and_evaluate_finds_its_data(
        cache: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from diffplan.evaluation.scenarios import spread, validation_scenarios
    from diffplan.training.selection import selection_scenarios

    val = validation_scenarios([], cache)
    assert len(val) >= 2
    split = tmp_path / "test.json"
    assert main(["split", "test", "--dataset", str(cache), "--exclude-selection", "1", "-o", str(split)]) == 0
    written = json.loads(split.read_text())
    held = {s.id for s in selection_scenarios(cache, 1)}
    assert held == {s.id for s in spread(val, 1)} and len(held) == 1
    assert set(written["scenario_ids"]) == {s.id for s in val} - held  # disjoint from what selection drove
    assert written["data"] and all(Path(d).exists() for d in written["data"])
    out = tmp_path / "eval"
    assert main(["evaluate", "--planner", "idm", "--split", str(split), "--max-scenarios", "1", "--animate", "0",
                 "-o", str(out)]) == 0  # no --data: the split names its recordings
    ran = json.loads((out / "summary.json").read_text())["per_scenario"]
    assert len(ran) == 1 and ran[0]["id"] in written["scenario_ids"]  # which one: spread (test_evaluation)
    capsys.readouterr()
    assert main(["evaluate", "--planner", "idm", "-o", str(out)]) == 2
    assert "give --data" in capsys.readouterr().err


def test_samplers_draw_the_order_of_the_epoch_they_are_set_to() -> None:
    """``set_epoch(e)`` gives the order a sampler that counted its passes gives on pass e, so a
    resumed run (Lightning sets the epoch) draws what an uninterrupted one drew; ``ResumeSampler``
    leaves out what ``drawn`` says the epoch already gave."""
    from diffplan.training.data import ResumeSampler, Shuffled

    counted = Shuffled(10, seed=3)
    passes = [list(counted) for _ in range(3)]
    assert all(sorted(p) == list(range(10)) for p in passes) and passes[0] != passes[1] != passes[2]
    fresh = Shuffled(10, seed=3)
    fresh.set_epoch(2)
    assert list(fresh) == passes[2] and passes[0] != list(Shuffled(10, seed=4))
    drawn = [4]
    resumed = ResumeSampler(Shuffled(10, seed=3), lambda: drawn[0])
    resumed.set_epoch(1)
    assert len(resumed) == 10 and list(resumed) == passes[1][4:]  # mid-epoch: the rest of epoch 1
    drawn[0] = 0
    assert list(resumed) == passes[2]  # the next epoch whole


# ----------------------------------------------------------------------------- start samples
def test_start_samples_are_standing_subjects_that_drive_off_and_repeat_per_epoch(cache: Path) -> None:
    from collections import Counter

    from diffplan.features.dataset import CachedDataset, ChunkShuffleSampler
    from diffplan.training.data import START_MAX_SPEED_MPS, START_MIN_TRAVEL_M, PlanningDataModule, start_samples

    ds = CachedDataset(cache, "train")
    starts = start_samples(ds)
    expected = []
    for i in range(len(ds)):  # the rule written out sample by sample
        f = ds[i]
        moved = [np.hypot(*f.ego_future[t, :2]) for t in range(len(f.ego_future)) if f.ego_future_valid[t]]
        expected.append(bool(f.ego_state[3] < START_MAX_SPEED_MPS and max(moved, default=0.0) >= START_MIN_TRAVEL_M))
    assert starts.tolist() == expected
    assert np.array_equal(ds.field("ego_state"), np.stack([ds[i].ego_state for i in range(len(ds))]))
    both = ds.fields(("ego_future", "ego_future_valid"))
    assert np.array_equal(both["ego_future"], np.stack([ds[i].ego_future for i in range(len(ds))]))
    assert np.array_equal(both["ego_future_valid"], np.stack([ds[i].ego_future_valid for i in range(len(ds))]))
    with pytest.raises(DataError, match="not a feature"):
        ds.fields(("ego_state", "no_such_feature"))
    # SUMO queues at lights: some samples start, most do not
    repeats = np.where(starts, 3, 1)
    sampler = ChunkShuffleSampler(ds, seed=0, repeats=repeats)
    drawn = Counter(iter(sampler))
    assert len(sampler) == sum(drawn.values()) == len(ds) + 2 * int(starts.sum())
    assert all(drawn[i] == repeats[i] for i in range(len(ds)))
    dm = PlanningDataModule(cache, batch_size=4, start_repeats=3)
    dm.setup()
    loader = dm.train_dataloader()
    assert dm.num_start_samples == int(starts.sum()) and len(loader.sampler) == len(sampler)  # type: ignore[arg-type]
    with pytest.raises(DataError, match="start_repeats"):
        TrainConfig(start_repeats=0)


class _StartWeights(Callback):
    """The model's weights when training starts (after any ``init_from``)."""

    def on_train_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self.state = {k: v.detach().clone() for k, v in pl_module.model.state_dict().items()}


def test_init_from_starts_m2_from_a_trained_m1_and_refuses_another_network(cache: Path, tmp_path: Path) -> None:
    overrides = {**SMALL, "epochs": 1, "max_steps": 2, "warmup_epochs": 0.0}
    train("tiny", cache, tmp_path / "m1", overrides, progress=False)
    m1, _ = load_weights(tmp_path / "m1")
    start = _StartWeights()
    train("tiny", cache, tmp_path / "m2", {**overrides, "max_steps": 1, "refine": True,
                                           "init_from": str(tmp_path / "m1")}, progress=False, callbacks=[start])
    fresh = [k for k in start.state if k not in m1]
    assert fresh and all(k.startswith("refinement.") for k in fresh)  # only M2's weight network is new
    for k, v in m1.items():
        assert torch.equal(start.state[k], v), k
    assert json.loads((tmp_path / "m2" / "config.json").read_text())["train"]["init_from"] == str(tmp_path / "m1")
    with pytest.raises(CheckpointError, match=r"not the same network.*of another shape"):
        train("tiny", cache, tmp_path / "wide", {**overrides, "dim": 48, "init_from": str(tmp_path / "m1")},
              progress=False)


def test_fine_tuning_starts_from_the_shipped_planner(cache: Path, tmp_path: Path) -> None:
    """``init_from=pretrained:sumo-tiny``, as ``diffplan demo`` trains: the standard network starts
    with the shipped weights, every tensor of them."""
    start = _StartWeights()
    train("standard", cache, tmp_path / "ft", {"epochs": 1, "max_steps": 1, "batch_size": 4, "warmup_epochs": 0.0,
                                               "init_from": "pretrained:sumo-tiny"}, progress=False, callbacks=[start])
    shipped, _ = load_weights("pretrained:sumo-tiny")
    assert set(shipped) <= set(start.state)
    for k, v in shipped.items():
        assert torch.equal(start.state[k], v), k
    assert (tmp_path / "ft" / "model.safetensors").is_file()


def test_train_sources_selects_the_caches_samples_and_a_bad_name_is_one_clear_error(
        cache: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    args = ["train", "--data", str(cache), "--no-progress", "--max-steps", "1", "--batch-size", "8",
            "--set", "dim=32", "--set", "fourier_bands=8", "--set", "num_modes=4"]
    assert main([*args, "-o", str(tmp_path / "bad"), "--set", "train_sources=motorway"]) == 2
    err = capsys.readouterr().err
    assert "sources" in err and "motorway" in err and "selects none of the data's sources (sumo)" in err
    assert "Traceback" not in err
    assert main([*args, "-o", str(tmp_path / "bad2"), "--set", "train_sources=mars"]) == 2
    assert "'mars'" in capsys.readouterr().err
    assert main([*args, "-o", str(tmp_path / "ok"), "--set", "train_sources=sumo"]) == 0  # the group of SUMO data
    assert json.loads((tmp_path / "ok" / "config.json").read_text())["train"]["train_sources"] == "sumo"
