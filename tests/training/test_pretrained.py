"""The planner that ships with the package: verified before use, trained only on SUMO traffic the
demo never sees, and able to drive a road it has never seen where untrained weights cannot."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from diffplan.commands.demo import DEFAULT_SUMO, PRETRAINED
from diffplan.errors import CheckpointError
from diffplan.evaluation.planners import PlannerSpec
from diffplan.evaluation.runner import evaluate_scenario
from diffplan.model.config import preset
from diffplan.scenario.sumo_corpus import split_of
from diffplan.sim.simulator import SimConfig
from diffplan.training import pretrained
from diffplan.training.checkpoint import load_weights
from tests.learned_run import untrained_run
from tests.scenes import road_scenario

NAME = PRETRAINED.removeprefix(pretrained.PREFIX)


def _copy_assets(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """The shipped files copied to ``tmp_path``, which the module then reads as its assets."""
    shipped = pretrained.load(NAME)
    for f in (shipped.weights, shipped.record):
        shutil.copy(f, tmp_path / f.name)
    monkeypatch.setattr(pretrained, "_assets", lambda: tmp_path)
    return tmp_path / shipped.weights.name


def test_the_shipped_planner_loads_through_every_checkpoint_path() -> None:
    shipped = pretrained.load(NAME)
    assert pretrained.resolve(PRETRAINED) == shipped.weights
    state, cfg = load_weights(PRETRAINED)
    assert cfg is not None and cfg.dim == 64 and cfg.plan_heading == "motion"
    assert sum(v.numel() for v in state.values()) == shipped.provenance["parameters"]
    assert pretrained.resolve("runs/x/model.safetensors") == Path("runs/x/model.safetensors")


def test_it_was_trained_on_sumo_training_traffic_none_of_it_the_demos() -> None:
    record = pretrained.load(NAME).provenance
    trained_on = {tuple(r.rsplit("_s", 1)) for r in record["recordings"]}
    assert len(trained_on) == len(record["recordings"]) >= 30
    assert all(split_of(net, int(seed)) == "train" for net, seed in trained_on)  # no SUMO test traffic
    demo = {(net, str(seed)) for net, seed in DEFAULT_SUMO}
    assert not trained_on & demo


def test_a_corrupted_file_is_refused_before_it_is_read(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    weights = _copy_assets(tmp_path, monkeypatch)
    data = bytearray(weights.read_bytes())
    data[len(data) // 2] ^= 0xFF
    weights.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match=r"planner-sumo-tiny\.safetensors: sha256 .* corrupted"):
        load_weights(PRETRAINED)


@pytest.mark.parametrize("record, message", [
    ("not json {", "not a JSON record"),
    ('["a list"]', "field sha256 missing"),
    ('{"name": "sumo-tiny"}', "field sha256 missing"),
])
def test_a_bad_provenance_record_is_named(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, record: str,
                                          message: str) -> None:
    weights = _copy_assets(tmp_path, monkeypatch)
    pretrained.record_of(weights).write_text(record)
    with pytest.raises(CheckpointError, match=message):
        pretrained.load(NAME)


def test_missing_files_and_unknown_names_are_one_clear_error(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    with pytest.raises(CheckpointError, match=r"pretrained:imagenet: no such shipped planner \(shipped: sumo-tiny\)"):
        load_weights("pretrained:imagenet")
    weights = _copy_assets(tmp_path, monkeypatch)
    weights.unlink()
    with pytest.raises(CheckpointError, match="missing from the installed package"):
        pretrained.load(NAME)


def test_the_shipped_planner_follows_a_lead_car_on_a_road_it_never_saw(tmp_path: Path) -> None:
    """A straight two-lane road (not a SUMO network) with a slower car 30 m ahead: the shipped
    planner drives it cleanly for 15 s; the same network with random weights does not."""
    scenario = road_scenario([(0.0, 0.0, 0.0, 8.0), (30.0, 0.0, 0.0, 6.0), (10.0, 3.5, 0.0, 9.0)])
    cfg = SimConfig(mode="reactive")
    shipped, _ = evaluate_scenario(scenario, PlannerSpec("learned", PRETRAINED, (("threads", "1"),)), cfg)
    random_run = untrained_run(tmp_path / "random", preset("standard"))
    untrained, _ = evaluate_scenario(scenario, PlannerSpec("learned", str(random_run), (("threads", "1"),)), cfg)
    assert shipped.failure == "", shipped.reasons
    assert shipped.score > 0.7, shipped.metrics
    assert untrained.score < shipped.score - 0.3, (untrained.score, untrained.failure)


def test_the_record_holds_what_reproduces_it() -> None:
    record = pretrained.load(NAME).provenance
    for key in ("summary", "commit", "commands", "steps", "val", "parameters", "license_note"):
        assert key in record, key
    assert any("diffplan train" in c for c in record["commands"])
