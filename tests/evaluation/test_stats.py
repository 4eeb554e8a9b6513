"""Score intervals: the percentile bootstrap against SciPy's, hand-checkable cases, the paired test."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from scipy import stats

from diffplan.evaluation.stats import (
    bootstrap_mean,
    mean_std,
    mean_std_text,
    paired_difference,
    seeds_and_scenarios_difference,
    seeds_and_scenarios_resamples,
)


def test_interval_agrees_with_scipys_percentile_bootstrap() -> None:
    rng = np.random.default_rng(7)
    scores = np.clip(rng.beta(4, 2, size=150), 0, 1)
    scores[rng.random(150) < 0.2] = 0.0  # the multiplier metrics make nuPlan scores zero-inflated
    ours = bootstrap_mean(scores)
    ref = stats.bootstrap((scores * 100,), np.mean, n_resamples=20_000, method="percentile", confidence_level=0.95,
                          random_state=np.random.default_rng(1)).confidence_interval
    # two independent Monte-Carlo estimates of the same quantiles: they agree to ~0.1 points
    assert ours.mean == pytest.approx(100 * scores.mean())
    assert ours.low == pytest.approx(ref.low, abs=0.35) and ours.high == pytest.approx(ref.high, abs=0.35)
    # and both match the normal approximation of the mean's spread on this many scenarios
    se = 100 * scores.std(ddof=1) / np.sqrt(scores.size)
    assert ours.high - ours.low == pytest.approx(2 * 1.96 * se, rel=0.08)


def test_degenerate_cases() -> None:
    same = bootstrap_mean([1.0] * 20)
    assert (same.mean, same.low, same.high, same.n) == (100.0, 100.0, 100.0, 20)
    assert bootstrap_mean([]).n == 0 and str(bootstrap_mean([])) == "-"
    assert bootstrap_mean([0.5, 1.0], seed=3) == bootstrap_mean([0.5, 1.0], seed=3)  # reproducible
    with pytest.raises(ValueError, match="non-finite"):
        bootstrap_mean([0.5, float("nan")])
    one = bootstrap_mean([0.0, 1.0])
    assert 0.0 <= one.low <= 50.0 <= one.high <= 100.0


def test_paired_comparison_sees_a_small_consistent_gain_that_unpaired_intervals_miss() -> None:
    rng = np.random.default_rng(0)
    base = rng.random(200)  # scenario difficulty dominates both planners' scores
    a = {f"s{i}": float(v) for i, v in enumerate(base)}
    b = {f"s{i}": float(min(1.0, v + 0.03)) for i, v in enumerate(base)}
    ia, ib = bootstrap_mean(list(a.values())), bootstrap_mean(list(b.values()))
    assert ib.low < ia.high  # the two marginal intervals overlap ...
    cmp = paired_difference(a, b)
    assert cmp.significant and cmp.difference.low > 0  # ... the paired difference does not include 0
    assert cmp.better + cmp.same == 200 and cmp.worse == 0
    b2 = {**b, "extra": 1.0}
    del b2["s0"]
    part = paired_difference(a, b2)
    assert part.difference.n == 199 and part.only_a == ("s0",) and part.only_b == ("extra",)
    assert not paired_difference(a, a).significant


def test_mean_and_sample_std_by_hand() -> None:
    assert mean_std([1.0, 2.0, 3.0]) == (2.0, 1.0)
    assert mean_std([60.0, 64.0]) == (62.0, 2.8284271247461903)  # sqrt(8)
    assert mean_std([5.0])[1] is None
    assert mean_std_text([1.0, 2.0, 3.0]) == "2.00 ± 1.00"
    assert mean_std_text([60.0, 64.0], 1) == "62.0 ± 2.8"
    assert mean_std_text([70.125]) in ("70.12", "70.13")
    assert mean_std_text([None, float("nan")]) == "-"
    assert mean_std_text([None, 4.0, 6.0]) == "5.00 ± 1.41"


def _exact_two_level(a: np.ndarray, b: np.ndarray, paired: bool) -> np.ndarray:
    """Every equally likely outcome of the two-level bootstrap, enumerated: each group's seed draws
    (jointly when paired) and the scenario draws, each a tuple of indices with replacement."""
    sa, sb, n = a.shape[0], b.shape[0], a.shape[1]
    seed_draws = [(ia, ia) for ia in itertools.product(range(sa), repeat=sa)] if paired else \
        list(itertools.product(itertools.product(range(sa), repeat=sa), itertools.product(range(sb), repeat=sb)))
    out = [b[np.ix_(ib, j)].mean() - a[np.ix_(ia, j)].mean()
           for ia, ib in seed_draws for j in itertools.product(range(n), repeat=n)]
    return np.asarray(out)


@pytest.mark.parametrize("paired", [False, True])
def test_two_level_resamples_follow_the_enumerated_bootstrap_distribution(paired: bool) -> None:
    a = np.array([[10.0, 50.0, 90.0], [30.0, 40.0, 80.0]])  # 2 seeds x 3 scenarios
    b = np.array([[20.0, 70.0, 90.0], [60.0, 40.0, 100.0]])
    exact = _exact_two_level(a, b, paired)  # 4 (paired) or 16 seed outcomes x 27 scenario outcomes
    draws = seeds_and_scenarios_resamples(a, b, paired_seeds=paired, resamples=40_000, seed=3)
    assert draws.mean() == pytest.approx(exact.mean(), abs=4 * exact.std() / np.sqrt(draws.size))
    assert draws.std() == pytest.approx(exact.std(), rel=0.03)
    for q in (0.1, 0.5, 0.9):  # the distribution itself, not only its moments (ties at an atom: 1e-9)
        x = np.quantile(exact, q) + 1e-9
        assert np.mean(draws <= x) == pytest.approx(np.mean(exact <= x), abs=0.02)
    assert exact.mean() == pytest.approx(b.mean() - a.mean())  # unbiased for the seed-averaged difference


def test_two_level_with_one_seed_a_side_is_the_paired_bootstrap() -> None:
    rng = np.random.default_rng(5)
    base = rng.random(200)
    a = {f"s{i}": float(v) for i, v in enumerate(base)}
    b = {f"s{i}": float(np.clip(v + rng.normal(0.02, 0.1), 0, 1)) for i, v in enumerate(base)}
    two, one = seeds_and_scenarios_difference([a], [b]), paired_difference(a, b).difference
    assert two.mean == pytest.approx(one.mean) and two.n == one.n == 200
    assert two.low == pytest.approx(one.low, abs=0.3) and two.high == pytest.approx(one.high, abs=0.3)


def test_a_gain_smaller_than_the_seed_spread_is_not_significant_over_seeds_unless_seeds_pair() -> None:
    rng = np.random.default_rng(1)
    base = rng.uniform(0.2, 0.8, size=200)
    offsets = (-0.08, 0.0, 0.08)  # what each seed's training adds, shared by the two fine-tunes of a seed
    a = [{f"s{i}": float(v + o + e) for i, (v, e) in enumerate(zip(base, rng.normal(0, 0.02, 200)))} for o in offsets]
    b = [{f"s{i}": float(v + o + 0.03 + e) for i, (v, e) in enumerate(zip(base, rng.normal(0, 0.02, 200)))}
         for o in offsets]
    mean_a = {k: float(np.mean([r[k] for r in a])) for k in a[0]}
    mean_b = {k: float(np.mean([r[k] for r in b])) for k in b[0]}
    assert paired_difference(mean_a, mean_b).significant  # seed-averaged: +3 points, a tight interval
    unpaired = seeds_and_scenarios_difference(a, b)
    assert unpaired.mean == pytest.approx(3.0, abs=0.5) and not unpaired.excludes_zero  # seeds differ by 8
    paired = seeds_and_scenarios_difference(a, b, paired_seeds=True)
    assert paired.excludes_zero and paired.low > 2.0  # seed i against seed i: the gain holds on every seed
    assert unpaired.high - unpaired.low > 3 * (paired.high - paired.low)


def test_two_level_refuses_what_it_cannot_pair() -> None:
    with pytest.raises(ValueError, match="as many seeds"):
        seeds_and_scenarios_resamples(np.zeros((2, 3)), np.zeros((3, 3)), paired_seeds=True)
    with pytest.raises(ValueError, match="same scenarios"):
        seeds_and_scenarios_resamples(np.zeros((2, 3)), np.zeros((2, 4)))
    with pytest.raises(ValueError, match="non-finite"):
        seeds_and_scenarios_resamples(np.array([[0.5, np.nan]]), np.zeros((1, 2)))
    assert seeds_and_scenarios_difference([{"a": 1.0}], [{"b": 1.0}]).n == 0  # nothing in common
