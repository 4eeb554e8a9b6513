"""State perturbation (PlanTF): hand-computed frame change, the expert future's rejoin, collision
halving, seeding per (epoch, sample), training split only."""

from __future__ import annotations

from dataclasses import fields, replace

import numpy as np
import pytest
import torch

from diffplan.errors import DataError
from diffplan.features.batch import PlanningFeatures
from diffplan.features.builder import features_from_scenario
from diffplan.features.perturb import PerturbConfig, apply_noise, collides, draw_noise, perturb_sample
from diffplan.scenario.datatypes import DT
from diffplan.training.data import EpochSampler, PerturbedDataset, PlanningDataModule
from tests.features.test_builder import curvy_scene


@pytest.fixture(scope="module")
def sample() -> PlanningFeatures:
    """A step where the subject overlaps no one (so a perturbation is not dropped) mid lane change."""
    return features_from_scenario(curvy_scene(), "a0", 80)


def by_hand(p: np.ndarray, x: float, y: float, h: float) -> np.ndarray:
    """p' = R(-h) (p - (x, y)), written out."""
    dx, dy = p[..., 0] - x, p[..., 1] - y
    return np.stack([np.cos(h) * dx + np.sin(h) * dy, -np.sin(h) * dx + np.cos(h) * dy], -1)


def test_zero_noise_changes_nothing(sample: PlanningFeatures) -> None:
    out = apply_noise(sample, np.zeros(7), rejoin_steps=20)
    for f in fields(PlanningFeatures):
        a, b = getattr(sample, f.name), getattr(out, f.name)
        assert a.shape == b.shape and a.dtype == b.dtype, f.name
        np.testing.assert_allclose(b, a, atol=1e-5, err_msg=f.name)
    assert perturb_sample(sample, np.random.default_rng(0), PerturbConfig(prob=0.0)) is sample


def test_every_spatial_feature_moves_into_the_perturbed_frame(sample: PlanningFeatures) -> None:
    x, y, h = 0.8, -0.4, 0.25
    out = apply_noise(sample, np.array([x, y, h, 0.0, 0.0, 0.0, 0.0]), rejoin_steps=20)
    a = sample.agent_valid
    np.testing.assert_allclose(out.agent_history[a][:, :2], by_hand(sample.agent_history[a][:, :2], x, y, h),
                               atol=1e-4)
    np.testing.assert_allclose(np.cos(out.agent_history[a][:, 2] - (sample.agent_history[a][:, 2] - h)), 1.0,
                               atol=1e-6)
    v = sample.agent_history[a][:, 3:5]  # velocities rotate, they do not shift
    np.testing.assert_allclose(out.agent_history[a][:, 3:5], by_hand(v, 0.0, 0.0, h), atol=1e-4)
    np.testing.assert_array_equal(out.agent_history[a][:, 5:7], sample.agent_history[a][:, 5:7])
    lv = sample.lane_valid
    np.testing.assert_allclose(out.lane_points[lv], by_hand(sample.lane_points[lv], x, y, h), atol=1e-4)
    assert not out.lane_points[~lv].any()  # padding stays zero
    rv = sample.ref_point_valid
    np.testing.assert_allclose(out.ref_points[rv], by_hand(sample.ref_points[rv], x, y, h), atol=1e-4)
    fv = sample.agent_future_valid
    np.testing.assert_allclose(out.agent_future[fv][:, :2], by_hand(sample.agent_future[fv][:, :2], x, y, h),
                               atol=1e-4)
    # the subject now sits at the new origin, its past in the new frame
    np.testing.assert_allclose(out.ego_state[:3], 0.0, atol=0)
    hv = sample.ego_history_valid
    np.testing.assert_allclose(out.ego_history[hv][:-1, :2], by_hand(sample.ego_history[hv][:-1, :2], x, y, h),
                               atol=1e-4)
    np.testing.assert_allclose(out.ego_history[-1, :3], 0.0, atol=0)
    for name in ("lane_kind", "lane_on_route", "lane_light", "agent_type", "light_ahead", "ref_speed_limit"):
        np.testing.assert_array_equal(getattr(out, name), getattr(sample, name), err_msg=name)


@pytest.mark.parametrize("noise", [(0.8, -0.6, 0.3, 0.9, 0.4, 0.05, 0.1), (-1.0, 0.75, -0.35, -1.0, -0.5, -0.1, -0.2)])
def test_the_future_leaves_the_perturbed_state_and_rejoins_the_expert(sample: PlanningFeatures,
                                                                       noise: tuple[float, ...]) -> None:
    k = 20
    out = apply_noise(sample, np.array(noise), rejoin_steps=k)
    x, y, h = noise[:3]
    expert = by_hand(sample.ego_future[:, :2].astype(np.float64), x, y, h)
    fut = out.ego_future.astype(np.float64)
    # from the rejoin step on: the expert, untouched (but in the new frame)
    np.testing.assert_allclose(fut[k - 1:, :2], expert[k - 1:], atol=1e-4)
    np.testing.assert_allclose(fut[k - 1:, 3], sample.ego_future[k - 1:, 3], atol=1e-6)
    # the first step leaves the perturbed state (origin, heading 0, speed v + dv) at its velocity
    v0 = max(0.0, float(sample.ego_state[3]) + noise[3])
    np.testing.assert_allclose(fut[0, :2], [v0 * DT, 0.0], atol=0.03)
    assert abs(fut[0, 2]) < 0.05 and abs(fut[0, 3] - v0) < 0.1
    # smooth: no jump in velocity anywhere, also across the join (second differences stay small)
    path = np.concatenate([np.zeros((1, 2)), fut[:, :2]])
    acc = np.diff(path, 2, axis=0) / DT**2
    assert np.abs(acc[: k + 5]).max() < 6.0
    # kinematically consistent: the speed channel is the distance travelled per step
    step = np.linalg.norm(np.diff(path[: k + 1], axis=0), axis=1) / DT
    np.testing.assert_allclose(fut[:k, 3], step, atol=0.25)
    # and the heading channel points where the blend goes (the subject moves at 5+ m/s here)
    motion = np.arctan2(np.diff(path[: k + 1, 1]), np.diff(path[: k + 1, 0]))
    np.testing.assert_allclose(np.cos(fut[:k, 2] - motion), 1.0, atol=5e-3)


def test_a_perturbation_into_another_box_is_halved_then_dropped(sample: PlanningFeatures) -> None:
    # an agent 2 m ahead of the subject: a +1.0 m jump forward hits it, +0.5 does not
    ahead = sample.agent_history.copy()
    ahead[0, -1, :] = [2.0 + sample.ego_size[0], 0.0, 0.0, 0.0, 0.0, 4.5, 2.0]
    valid = sample.agent_valid.copy()
    valid[0, -1] = True
    f = replace(sample, agent_history=ahead, agent_valid=valid)
    assert collides(f, np.array([2.5, 0.0, 0.0])) and not collides(f, np.array([0.5, 0.0, 0.0]))
    cfg = PerturbConfig(low=(2.5, 0, 0, 0, 0, 0, 0), high=(2.5, 0, 0, 0, 0, 0, 0))
    np.testing.assert_allclose(draw_noise(f, np.random.default_rng(0), cfg)[0], 1.25)
    stuck = PerturbConfig(low=(2.5, 0, 0, 0, 0, 0, 0), high=(2.5, 0, 0, 0, 0, 0, 0), max_tries=1)
    assert not draw_noise(f, np.random.default_rng(0), stuck).any()


def test_bad_config_names_the_field() -> None:
    with pytest.raises(DataError, match="prob"):
        PerturbConfig(prob=1.5)
    with pytest.raises(DataError, match="high"):
        PerturbConfig(low=(0.0,) * 7, high=(-1.0,) * 7)
    with pytest.raises(ValueError, match="7 finite"):
        apply_noise(features_from_scenario(curvy_scene(), "a0", 80), np.full(7, np.nan), 20)


def test_dataset_draws_per_epoch_and_sample_and_perturbs_training_only(sample: PlanningFeatures) -> None:
    base = [sample] * 6
    ds = PerturbedDataset(base, PerturbConfig(prob=1.0), seed=3)
    a, b, c = ds[(0, 2)], ds[(0, 2)], ds[(1, 2)]
    np.testing.assert_array_equal(a.lane_points, b.lane_points)  # the same draw, whichever worker asks
    assert not np.allclose(a.lane_points, c.lane_points)  # a new one next epoch
    assert not np.allclose(a.lane_points, sample.lane_points)
    sampler = EpochSampler(torch.utils.data.SequentialSampler(base))
    assert list(sampler) == [(0, i) for i in range(6)] and next(iter(sampler)) == (1, 0)
    sampler.set_epoch(7)
    assert next(iter(sampler)) == (7, 0)
    dm = PlanningDataModule(train_set=base, val_set=[sample] * 2, batch_size=2, perturb=1.0)
    dm.setup()
    assert isinstance(dm.train_set, PerturbedDataset) and not isinstance(dm.val_set, PerturbedDataset)
    train = next(iter(dm.train_dataloader()))
    val = next(iter(dm.val_dataloader()))
    assert not torch.allclose(train.lane_points[0], torch.from_numpy(sample.lane_points))
    torch.testing.assert_close(val.lane_points[0], torch.from_numpy(sample.lane_points))
