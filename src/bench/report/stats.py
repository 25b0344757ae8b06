"""The statistics behind a report's verdicts: intervals on the scale of an error, contrasts paired
by seed, Holm's correction over a family, and whether a run's validation loss reached a plateau.

Why paired: every world sets `seed: ${seed}`, so the runs of one seed share their train, val and
test data (and copy-last's error). Two configurations are then compared seed by seed, on the log
of their ratio: errors are positive and act multiplicatively (a 2x improvement at 0.02 and at
0.0003 is the same finding), and the geometric-mean ratio with its interval never crosses zero.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pandas as pd
from scipy import stats

CONFIDENCE = 0.95
EXACT_SEEDS = 16  # up to this many seeds the sign-flip p enumerates all 2^n patterns


@dataclass(frozen=True)
class Interval:
    """A configuration's central value over seeds and its 95% confidence interval.

    For errors whose values are all positive, the geometric mean and the t interval of the mean
    log, exponentiated: it never goes below zero. Otherwise (PSNR, SSIM, sizes and times, an error
    that is exactly 0 on some seed) the arithmetic mean and its t interval, cut at 0 where the
    metric cannot be negative, and at 1 for a share. `low` and `high` are NaN below two values."""

    centre: float
    low: float
    high: float
    n: int
    geometric: bool


def interval(values, log_scale: bool = True, nonnegative: bool = True, at_most: float = math.inf) -> Interval:
    """The Interval of `values` over seeds: on the log scale if `log_scale` and all are positive;
    an arithmetic one is cut at `at_most` too (a share: 1)."""
    values = pd.Series(values, dtype=float).dropna()
    n = len(values)
    if n == 0:
        return Interval(math.nan, math.nan, math.nan, 0, False)
    geometric = log_scale and bool((values > 0).all())
    data = np.log(values) if geometric else values
    centre = float(data.mean())
    half = float(stats.t.ppf(0.5 + CONFIDENCE / 2, n - 1) * data.std(ddof=1) / math.sqrt(n)) if n > 1 else math.nan
    low, high = centre - half, centre + half
    if geometric:
        return Interval(math.exp(centre), math.exp(low), math.exp(high), n, True)
    if nonnegative and not math.isnan(low):
        low = max(low, 0.0)
    return Interval(centre, low, min(high, at_most) if not math.isnan(high) else high, n, False)


@dataclass(frozen=True)
class Contrast:
    """A / B of one metric over the seeds both have: the geometric-mean ratio with its 95% CI, the
    paired t-test on the log-ratios, the exact sign-flip (permutation) test of the same, and the
    seeds on which A is lower. `holm` is filled in over the family (see `holm`)."""

    n: int
    ratio: float
    low: float
    high: float
    p: float
    p_exact: float
    a_lower: int
    holm: float = math.nan


def paired(a: pd.Series, b: pd.Series) -> Contrast:
    """Contrast of `a` over `b`, two Series of one metric indexed by seed (pairs where both have a
    positive value; a seed that either lacks is left out)."""
    both = pd.concat([a.rename("a"), b.rename("b")], axis=1).dropna()
    both = both[(both.a > 0) & (both.b > 0)]
    n = len(both)
    if n == 0:
        return Contrast(0, math.nan, math.nan, math.nan, math.nan, math.nan, 0)
    logs = np.log(both.a.to_numpy() / both.b.to_numpy())
    a_lower = int((both.a < both.b).sum())
    mean, low, high, p, p_exact = mean_test(logs)
    return Contrast(n, math.exp(mean), math.exp(low), math.exp(high), p, p_exact, a_lower)


@dataclass(frozen=True)
class Difference:
    """A - B of a share (control/success: 0 and 1 are ordinary values, so no log ratio) over the
    seeds both have: the mean paired difference with its 95% t interval, the paired t-test, the
    exact sign-flip test, and the seeds on which A is higher. `holm` as for Contrast."""

    n: int
    difference: float
    low: float
    high: float
    p: float
    p_exact: float
    a_higher: int
    holm: float = math.nan


def paired_difference(a: pd.Series, b: pd.Series) -> Difference:
    """Difference of `a` over `b`, two Series of one share indexed by seed."""
    both = pd.concat([a.rename("a"), b.rename("b")], axis=1).dropna()
    n, gaps = len(both), (both.a - both.b).to_numpy()
    if n == 0:
        return Difference(0, math.nan, math.nan, math.nan, math.nan, math.nan, 0)
    return Difference(n, *mean_test(gaps), int((gaps > 0).sum()))


def mean_test(values: np.ndarray) -> tuple[float, float, float, float, float]:
    """(mean, its 95% t interval low and high, the paired t-test's p, the exact sign-flip p) of
    per-seed log-ratios or differences. Where every seed has the same value (to rounding: shares
    are multiples of 1/episodes, so 0.9 - 0.8 and 0.8 - 0.7 differ in the 17th digit), the t-test
    has no spread to test against and would print p = 0: the interval is that value and p is the
    exact p, which is all that n seeds can show (0.25 at n = 3). NaN below two seeds."""
    mean = float(values.mean())
    if len(values) < 2:
        return mean, math.nan, math.nan, math.nan, math.nan
    exact = sign_flip(values)
    if np.ptp(values) <= 1e-9 * max(1.0, float(np.abs(values).max())):
        return mean, mean, mean, exact, exact
    half = float(stats.t.ppf(0.5 + CONFIDENCE / 2, len(values) - 1) * values.std(ddof=1) / math.sqrt(len(values)))
    return mean, mean - half, mean + half, float(stats.ttest_1samp(values, 0.0).pvalue), exact


def sign_flip(logs: np.ndarray) -> float:
    """Two-sided p of the paired permutation test of the log-ratios, or of the differences (scipy's
    permutation_test, one sample: every sign pattern). Exact, all 2^n patterns, up to EXACT_SEEDS
    seeds; past that 100,000 random patterns (seeded), as enumerating them would not fit in memory.
    Its smallest possible exact value is 2 / 2^n: 0.25 at n = 3, 0.0625 at n = 5."""
    resamples = np.inf if len(logs) <= EXACT_SEEDS else 100_000
    return float(stats.permutation_test((logs,), np.mean, permutation_type="samples", n_resamples=resamples, random_state=0).pvalue)


def holm(pvalues) -> np.ndarray:
    """Holm's step-down adjustment over one family (statsmodels); NaN entries are left out of the
    family and stay NaN."""
    from statsmodels.stats.multitest import multipletests

    pvalues = np.asarray(pvalues, dtype=float)
    adjusted = np.full_like(pvalues, math.nan)
    present = ~np.isnan(pvalues)
    if present.any():
        adjusted[present] = multipletests(pvalues[present], method="holm")[1]
    return adjusted


def plateau_at(losses, patience: int, min_delta: float) -> int | None:
    """The index of the validation at which early stopping on these losses (in order) stops: the
    patience-th validation in a row that is not at least `min_delta` (relative) below the best so
    far. None if it never would. The same rule as bench.run.callbacks.PlateauStopping, for runs logged
    before it existed."""
    best, waited = math.inf, 0
    for index, loss in enumerate(losses):
        if loss < best * (1 - min_delta) or best == math.inf:
            best, waited = loss, 0
        else:
            waited += 1
            if waited >= patience:
                return index
    return None
