"""The experiments' statistics against analytic answers: exact McNemar p from the binomial, Wilson intervals
from their closed form, the paired bootstrap on normal samples of known mean and spread."""

import math
from statistics import NormalDist

import numpy as np
import pytest

from vertiakd.experiments.statistics import mcnemar_exact, paired_difference, wilson_interval


@pytest.mark.slow  # importing the experiments' packages takes seconds (torch, matplotlib, MuJoCo)
def test_the_packages_re_export_the_one_definition():
    pytest.importorskip("mujoco")  # the packages' runs import the simulator
    from vertiakd.experiments import common, navigation, prediction

    assert common.paired_difference is prediction.paired_difference is paired_difference
    assert navigation.mcnemar_exact is mcnemar_exact


@pytest.mark.parametrize(
    ("b", "c", "p"),
    [
        (0, 0, 1.0),  # no discordant pair
        (3, 3, 1.0),
        (0, 5, 2 / 2**5),  # 0.0625: all five one way
        (10, 0, 2 / 2**10),
        (1, 9, 2 * (1 + 10) / 2**10),  # 2 P(X <= 1), X ~ B(10, 1/2)
        (6, 3, 2 * (1 + 9 + 36 + 84) / 2**9),  # 2 P(X <= 3), X ~ B(9, 1/2)
    ],
)
def test_mcnemar_exact_is_twice_the_binomial_tail_of_the_discordant_pairs(b, c, p):
    assert mcnemar_exact(b, c) == pytest.approx(p, rel=1e-12)
    assert mcnemar_exact(c, b) == pytest.approx(p, rel=1e-12)


def test_mcnemar_exact_matches_the_binomial_sum():
    for b, c in [(2, 11), (7, 15), (20, 20)]:
        n = b + c
        tail = sum(math.comb(n, k) for k in range(min(b, c) + 1)) / 2**n
        assert mcnemar_exact(b, c) == pytest.approx(min(1.0, 2 * tail), rel=1e-12)


@pytest.mark.parametrize(("b", "c"), [(-1, 2), (2, -1), (1.5, 2), (True, 2)])
def test_mcnemar_exact_refuses_what_is_not_a_count(b, c):
    with pytest.raises(ValueError, match="must be an int >= 0"):
        mcnemar_exact(b, c)


def wilson_closed_form(k: int, n: int, confidence: float) -> tuple[float, float]:
    z = NormalDist().inv_cdf(1 - (1 - confidence) / 2)
    p = k / n
    centre, half = p + z**2 / (2 * n), z * math.sqrt(p * (1 - p) / n + z**2 / (4 * n**2))
    return (centre - half) / (1 + z**2 / n), (centre + half) / (1 + z**2 / n)


def test_wilson_interval_is_the_textbook_one():
    low, high = wilson_interval(8, 10)
    assert (low, high) == pytest.approx((0.490, 0.943), abs=5e-4)
    for k, n, confidence in [(8, 10, 0.95), (0, 5, 0.95), (5, 5, 0.95), (3, 40, 0.9), (17, 23, 0.99)]:
        assert wilson_interval(k, n, confidence) == pytest.approx(
            wilson_closed_form(k, n, confidence), abs=1e-9
        )
    assert wilson_interval(0, 5)[0] == pytest.approx(0, abs=1e-12)
    assert wilson_interval(5, 5)[1] == pytest.approx(1, abs=1e-12)


@pytest.mark.parametrize(
    ("args", "match"),
    [
        ((1, 0), "trials must be an int >= 1"),
        ((6, 5), "successes must be at most trials"),
        ((-1, 5), "successes must be an int >= 0"),
        ((2.0, 5), "successes must be an int >= 0"),
        ((2, 5, 1.0), r"confidence must be in \(0, 1\)"),
    ],
)
def test_wilson_interval_names_the_bad_argument(args, match):
    with pytest.raises(ValueError, match=match):
        wilson_interval(*args)


def test_paired_difference_covers_the_true_mean_and_shrinks_like_one_over_root_n():
    rng = np.random.default_rng(3)
    widths = {}
    for n in (100, 1600):
        a = rng.normal(0.3, 1.0, n)
        b = rng.normal(0.0, 1.0, n)  # d = a - b ~ N(0.3, 2)
        d = paired_difference(a, b, seed=0)
        assert d["mean"] == pytest.approx(float(np.mean(a - b)))
        assert d["ci95_low"] < 0.3 < d["ci95_high"]
        widths[n] = d["ci95_high"] - d["ci95_low"]
        # The normal interval's width 2 z s / sqrt(n), to the bootstrap's own noise.
        normal = 2 * NormalDist().inv_cdf(0.975) * float(np.std(a - b)) / math.sqrt(n)
        assert widths[n] == pytest.approx(normal, rel=0.1)
    assert widths[1600] / widths[100] == pytest.approx(1 / 4, rel=0.15)


def test_paired_difference_sees_a_small_shift_through_large_shared_noise():
    rng = np.random.default_rng(1)
    shared = rng.exponential(2.0, size=200)  # window-to-window spread far above the shift
    a, b = shared + 0.05 + rng.normal(0, 0.01, 200), shared
    d = paired_difference(a, b, seed=0)
    assert d["mean"] == pytest.approx(0.05, abs=0.005)
    assert 0 < d["ci95_low"] < 0.05 < d["ci95_high"]
    assert paired_difference(a, b, seed=0) == d  # seeded
    assert paired_difference(a, b, seed=1) != d
    same = paired_difference(b, b, seed=0)
    assert same["ci95_low"] == same["mean"] == same["ci95_high"] == 0


def test_paired_difference_draws_the_resamples_of_the_committed_reports():
    rng = np.random.default_rng(2)
    a, b = rng.exponential(1.0, 50), rng.exponential(1.0, 50)
    # The hand-written percentile bootstrap the reports were made with.
    idx = np.random.default_rng(7).integers(0, 50, size=(2000, 50))
    expected = np.percentile((a - b)[idx].mean(axis=1), [2.5, 97.5])
    d = paired_difference(a, b, seed=7)
    assert [d["ci95_low"], d["ci95_high"]] == pytest.approx(expected, abs=1e-12)


@pytest.mark.parametrize(
    ("a", "b"),
    [(np.zeros(5), np.zeros(4)), (np.zeros((3, 2)), np.zeros((3, 2))), (np.zeros(1), np.zeros(1))],
)
def test_paired_difference_refuses_what_is_not_paired(a, b):
    with pytest.raises(ValueError, match=r"paired samples must be two \(W,\) arrays with W >= 2"):
        paired_difference(a, b, seed=0)


def test_paired_difference_refuses_no_resamples():
    with pytest.raises(ValueError, match="resamples must be an int >= 1"):
        paired_difference(np.zeros(3), np.ones(3), seed=0, resamples=0)
