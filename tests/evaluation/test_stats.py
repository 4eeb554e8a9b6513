"""Score intervals: the percentile bootstrap against SciPy's, hand-checkable cases, the paired test."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from diffplan.evaluation.stats import bootstrap_mean, mean_std, mean_std_text, paired_difference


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
