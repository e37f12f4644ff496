"""The experiments' statistics, in one place and built on :mod:`scipy.stats`: the paired bootstrap of two
models scored on the same windows (Table I and the studies beside it), the exact McNemar test of paired
successes and the Wilson interval of a success rate (Table III)."""

from __future__ import annotations

import numpy as np
from scipy.stats import binomtest, bootstrap


def _count(name: str, value: int, least: int = 0) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < least:
        raise ValueError(f"{name} must be an int >= {least}, got {value!r}")
    return int(value)


def paired_difference(a: np.ndarray, b: np.ndarray, seed: int, resamples: int = 2000) -> dict[str, float]:
    """Mean of d = a - b over paired samples (W,) with a 95% percentile-bootstrap interval (seeded).

    Both models are scored on the same held-out windows, so their difference is far less noisy than
    either mean: the interval says whether a gain of a few percent is more than window-to-window noise.
    The interval is the 2.5th and 97.5th percentiles of the mean of d over ``resamples`` resamples of
    its W windows with replacement (Efron & Tibshirani 1993, Sec. 13.3), by
    ``scipy.stats.bootstrap(method="percentile")`` drawing from ``np.random.default_rng(seed)``.

    Percentile rather than BCa (ibid., Sec. 14.3), whose bias correction and jackknife acceleration buy
    better coverage for a skewed d over few windows: BCa is undefined when d is constant, where scipy
    returns NaN bounds, and Table I meets that case (VertiAKD against its best retained descriptor when
    that descriptor alone is retained: the same alpha); and the percentile bounds are those of the
    hand-written bootstrap this replaces (same resamples for the same seed), so the committed reports'
    intervals stay reproducible.
    """
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if a.shape != b.shape or a.ndim != 1 or a.size < 2:
        raise ValueError(f"paired samples must be two (W,) arrays with W >= 2, got {a.shape} and {b.shape}")
    resamples = _count("resamples", resamples, least=1)
    diff = a - b
    ci = bootstrap(
        (diff,),
        np.mean,
        n_resamples=resamples,
        confidence_level=0.95,
        method="percentile",
        random_state=np.random.default_rng(seed),  # `rng=` from scipy 1.15; pyproject allows 1.11
    ).confidence_interval
    return {"mean": float(diff.mean()), "ci95_low": float(ci.low), "ci95_high": float(ci.high)}


def mcnemar_exact(b: int, c: int) -> float:
    """Two-sided exact McNemar p (McNemar 1947) of ``b`` pairs where only the first mode succeeded
    against ``c`` where only the second did: under equal success b ~ Binomial(b + c, 1/2), and
    p = min(1, 2 P(X <= min(b, c))), ``scipy.stats.binomtest(b, b + c, 0.5)``; 1 with no discordant pair.
    """
    b, c = _count("b", b), _count("c", c)
    return 1.0 if b + c == 0 else float(binomtest(b, b + c, 0.5).pvalue)


def wilson_interval(successes: int, trials: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval (Wilson 1927) of a success rate p = k / n, k of n trials:
    (p + z²/2n ± z sqrt(p(1 - p)/n + z²/4n²)) / (1 + z²/n) with z = Φ⁻¹(1 - (1 - confidence)/2), by
    ``scipy.stats.binomtest(k, n).proportion_ci(confidence, method="wilson")``. Unlike the normal
    approximation it stays within [0, 1] and keeps a width at k = 0 and k = n, which few trials often give."""
    k, n = _count("successes", successes), _count("trials", trials, least=1)
    if k > n:
        raise ValueError(f"successes must be at most trials, got {k} of {n}")
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must be in (0, 1), got {confidence!r}")
    ci = binomtest(k, n).proportion_ci(confidence_level=confidence, method="wilson")
    return float(ci.low), float(ci.high)
