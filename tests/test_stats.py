"""Bootstrap intervals of closed-loop scores, checked against known distributions."""
import numpy as np
import pytest

from cloudaug.stats import bootstrap_summary, paired_difference, rank_correlation


def test_constant_scores_have_a_point_interval():
    s = bootstrap_summary(np.full((3, 20), 0.8), n_boot=500)
    assert s["mean"] == pytest.approx(0.8) and s["ci95"] == pytest.approx([0.8, 0.8])
    assert s["starts"] == pytest.approx([0.8] * 20) and s["seeds"] == pytest.approx([0.8] * 3)


def test_one_seed_interval_matches_the_normal_approximation():
    rng = np.random.default_rng(1)
    x = rng.uniform(0, 1, 40)                         # sd 1/sqrt(12)
    lo, hi = bootstrap_summary(x, n_boot=4000)["ci95"]
    half = 1.96 * x.std(ddof=1) / np.sqrt(len(x))
    assert hi - lo == pytest.approx(2 * half, rel=0.15)
    assert lo < x.mean() < hi


def test_two_level_interval_counts_the_seed_spread():
    # seeds shift a model's score (sd 0.1), starts have a difficulty (sd 0.05): an interval over
    # starts alone misses the true mean most of the time, the two-level one far less often
    def coverage(two_level):
        rng = np.random.default_rng(2)
        hits = 0
        for _ in range(120):
            m = 0.7 + rng.normal(0, 0.1, 3)[:, None] + rng.normal(0, 0.05, 20)[None] + rng.normal(0, 0.02, (3, 20))
            lo, hi = bootstrap_summary(m if two_level else m.mean(0), n_boot=1000,
                                       seed=int(rng.integers(1 << 30)))["ci95"]
            hits += lo <= 0.7 <= hi
        return hits / 120
    two, starts_only = coverage(True), coverage(False)
    # measured 0.66 and 0.28: three seeds are few for any bootstrap (docs/results/experiment.md says so)
    assert two >= 0.55 and starts_only <= 0.45 and two > starts_only + 0.2


def test_paired_difference_sees_a_shift_that_start_difficulty_hides():
    rng = np.random.default_rng(3)
    start = rng.uniform(0.2, 1.0, 20)                  # hard and easy starts, shared by both configs
    ours = np.clip(start[None] + rng.normal(0, 0.01, (3, 20)), 0, 1)
    worse = ours - 0.05
    d = paired_difference(worse, ours, n_boot=2000)
    assert d["diff"] == pytest.approx(-0.05) and d["verdict"] == "below" and d["ci95"][1] < 0
    # unpaired, the two intervals overlap: the shift is within the start-to-start spread
    a, b = bootstrap_summary(worse, n_boot=2000)["ci95"], bootstrap_summary(ours, n_boot=2000)["ci95"]
    assert a[1] > b[0]
    assert paired_difference(ours, ours, n_boot=500)["verdict"] == "tie"


def test_bad_scores_are_refused():
    with pytest.raises(ValueError):
        bootstrap_summary([])
    with pytest.raises(ValueError):
        bootstrap_summary([[0.5, np.nan]])
    with pytest.raises(ValueError, match="same starts"):
        paired_difference(np.ones((1, 3)), np.ones((1, 4)))


def test_rank_correlation_known_cases():
    x = np.array([0.05, 0.07, 0.09, 0.10, 0.12])
    assert rank_correlation(x, np.exp(-x)) == pytest.approx(-1.0)      # any falling function
    assert rank_correlation(x, x ** 3) == pytest.approx(1.0)
    # one swapped pair out of 4 values: 1 - 6 * 2 / (4 * 15) = 0.8 (Spearman's formula, no ties)
    assert rank_correlation([1, 2, 3, 4], [1, 3, 2, 4]) == pytest.approx(0.8)
    # ties share their mean rank: ranks (0.5, 0.5, 2) against (0, 1, 2)
    r = np.array([0.5, 0.5, 2.0]) - 1.0
    assert rank_correlation([1, 1, 2], [1, 2, 3]) == pytest.approx((r * np.array([-1, 0, 1])).sum()
                                                                    / np.sqrt((r ** 2).sum() * 2))
    assert np.isnan(rank_correlation([1, 1, 1], [1, 2, 3]))
    with pytest.raises(ValueError):
        rank_correlation([1, 2], [1, 2, 3])
