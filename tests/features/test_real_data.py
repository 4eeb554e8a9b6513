"""Features and augmentation on the real logs in ../shared/data (skipped when it is absent)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from diffplan.errors import DataError
from diffplan.features.builder import features_from_scenario, features_from_sim
from diffplan.features.dataset import CachedDataset, build_dataset
from diffplan.geometry import to_local, wrap_angle
from diffplan.scenario.augmentation import AugmentConfig, plan_samples, recenter
from diffplan.scenario.datatypes import Scenario
from diffplan.scenario.loaders import find_recordings, get_loader
from tests.features.test_builder import assert_same_features, sim_input_from_log

NUSCENES = "nuscenes-mini/sd_nuscenes_v1.0-mini_scene-0061.pkl"
TAFBW = "tafbw/recorded_trackfiles/k733_2020-09-15"


def load(data_root: Path, rel: str) -> Scenario:
    (fmt, rec), *_ = find_recordings(data_root / rel)
    return get_loader(fmt).load_recording(rec)


@pytest.fixture(scope="module")
def nuscenes(data_root: Path) -> Scenario:
    return load(data_root, NUSCENES)


@pytest.fixture(scope="module")
def tafbw(data_root: Path) -> Scenario:
    return load(data_root, TAFBW)


def test_entry_points_agree_on_a_real_ego(nuscenes: Scenario) -> None:
    specs, _ = plan_samples(nuscenes, AugmentConfig(mode="none"))
    for spec in specs[::3]:
        scn = recenter(nuscenes, spec)
        init, inp = sim_input_from_log(scn, spec.subject_id, spec.step)
        assert_same_features(features_from_scenario(scn, spec.subject_id, spec.step, scn.route),
                             features_from_sim(init, inp))


def test_entry_points_agree_on_a_noisy_roadside_track(tafbw: Scenario) -> None:
    specs, _ = plan_samples(tafbw, AugmentConfig(mode="interaction", radius_m=30.0))
    for spec in [s for s in specs if s.augmented][:3]:
        scn = recenter(tafbw, spec)
        init, inp = sim_input_from_log(scn, spec.subject_id, spec.step)
        assert_same_features(features_from_scenario(scn, spec.subject_id, spec.step, scn.route),
                             features_from_sim(init, inp))


def test_targets_match_the_raw_track(nuscenes: Scenario) -> None:
    """The expert future in the features equals the logged ego poses put through Eq. 1 by hand."""
    tr, row, c = nuscenes.tracks, nuscenes.ego_index, 60
    f = features_from_scenario(recenter(nuscenes, plan_samples(nuscenes, AugmentConfig(mode="none"))[0][4]),
                               "ego", c)
    origin, th = np.array([tr.x[row, c], tr.y[row, c]]), float(tr.heading[row, c])
    want = to_local(np.stack([tr.x[row, c + 1:c + 81], tr.y[row, c + 1:c + 81]], -1), origin, th)
    np.testing.assert_allclose(f.ego_future[:, :2], want, atol=1e-3)
    np.testing.assert_allclose(f.ego_future[:, 2], wrap_angle(tr.heading[row, c + 1:c + 81] - th), atol=1e-4)
    np.testing.assert_allclose(f.ego_future[:, 3], np.hypot(tr.vx[row, c + 1:c + 81], tr.vy[row, c + 1:c + 81]),
                               atol=1e-4)
    assert f.ref_valid.any() and f.lane_valid.sum() > 10
    # every selected lane is within the query radius of the subject
    near = np.linalg.norm(f.lane_points[f.lane_valid].reshape(int(f.lane_valid.sum()), -1, 2), axis=-1).min(axis=1)
    assert (near <= 60.0 + 5.0).all()


@pytest.mark.parametrize("rel", ["tafbw/recorded_trackfiles/k733_2018-05-02", NUSCENES,
                                 "av2/forecasting_0a1e6f0a", "av2/sensor_7fab2350"])
def test_every_source_yields_valid_samples(data_root: Path, rel: str) -> None:
    log = load(data_root, rel)
    specs, rep = plan_samples(log, AugmentConfig(mode="interaction"))
    steps = [s.step for s in specs if not s.augmented]
    assert len(steps) == len(set(steps)) > 0  # at most one original sample per sample time
    assert rep.original == len(steps) and rep.added == len(specs) - len(steps)
    for spec in specs[:: max(1, len(specs) // 6)]:
        scn = recenter(log, spec)
        f = features_from_scenario(scn, spec.subject_id, spec.step, scn.route)
        assert f.ego_future_valid.all() and f.ego_history_valid.all()  # the filters guarantee the window


def test_roadside_log_modes(tafbw: Scenario) -> None:
    none, _ = plan_samples(tafbw, AugmentConfig(mode="none"))
    inter, rep = plan_samples(tafbw, AugmentConfig(mode="interaction"))
    rand, _ = plan_samples(tafbw, AugmentConfig(mode="random", seed=1))
    assert [s for s in inter if not s.augmented] == none == [s for s in rand if not s.augmented]
    assert sum(s.augmented for s in inter) == sum(s.augmented for s in rand) == rep.added > 0
    assert rep.added_per_behaviour["intersection"] > 0  # a signalised junction


def test_real_cache_build_and_split(data_root: Path, tmp_path: Path) -> None:
    paths = [data_root / "av2/forecasting_0a1e6f0a", data_root / NUSCENES,
             data_root / "nuscenes-mini/sd_nuscenes_v1.0-mini_scene-0103.pkl"]
    m = build_dataset(paths, tmp_path / "ds", augment="none")
    index = json.loads((tmp_path / "ds" / "samples.json").read_text())
    assert m.num_samples == len(index) == sum(m.per_source.values())
    assert m.split["recordings"]["val"] == ["nuscenes:scene-0103"]  # 2 recordings: the last to val
    assert any("single recording" in n for n in m.split["notes"])  # av2-forecasting: train only
    val = CachedDataset(tmp_path / "ds", "val")
    assert len(val) == sum(s["recording"] == "scene-0103" for s in index) > 0
    assert {s["recording"] for s in CachedDataset(tmp_path / "ds", "train").samples}.isdisjoint({"scene-0103"})


def test_a_cache_read_by_source_or_group(data_root: Path, tmp_path: Path) -> None:
    """``sources`` keeps one source's (or group's) samples of a split, in the split's order, with
    their positions in the whole split; a name that is neither, or one that keeps nothing, is a
    clear error naming it."""
    paths = [data_root / "av2/forecasting_0a1e6f0a", data_root / NUSCENES,
             data_root / "nuscenes-mini/sd_nuscenes_v1.0-mini_scene-0103.pkl"]
    build_dataset(paths, tmp_path / "ds", augment="none")
    whole = CachedDataset(tmp_path / "ds", "train")
    assert {s["source"] for s in whole.samples} == {"av2-forecasting", "nuscenes"}
    nus = CachedDataset(tmp_path / "ds", "train", sources=["nuscenes"])
    expected = [i for i, s in enumerate(whole.samples) if s["source"] == "nuscenes"]
    assert 0 < len(nus) == len(expected) < len(whole) and nus.split_size == len(whole)
    assert nus.positions.tolist() == expected and nus.sources == {"nuscenes"}
    for i in (0, len(nus) - 1):
        a, b = nus[i], whole[expected[i]]
        assert a.ego_state.tobytes() == b.ego_state.tobytes() and a.ego_future.tobytes() == b.ego_future.tobytes()
    group = CachedDataset(tmp_path / "ds", "train", sources=["ego-logged"])  # both sources are ego logs
    assert len(group) == len(whole) and group.positions.tolist() == list(range(len(whole)))
    with pytest.raises(DataError, match=r"'highway'.*neither a source group.*av2-forecasting, nuscenes"):
        CachedDataset(tmp_path / "ds", "train", sources=["highway"])
    with pytest.raises(DataError, match="selects none of the data's sources"):
        CachedDataset(tmp_path / "ds", "train", sources=["motorway"])
