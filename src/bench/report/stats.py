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
EXACT_ORDERINGS = 8  # up to this many configurations a rank correlation's p enumerates all n! orderings
# A logged error is a float32 (torch) value, known to 2^-24 of itself: the log of a ratio of two,
# to 2^-23. Identical log-ratios are then resolved no finer than that.
LOG_RESOLUTION = 2.0**-23
# The smallest error a float32 frame resolves: every pixel (values in [0, 1]) off by float32's
# machine epsilon, 2^-23, gives a squared error of 2^-46 = 1.4e-14. An error below it (a model that
# predicts the frames exactly logs 0, or a few roundings' worth) is taken at it: one rule on the log
# scale for every value, where a 0 has no log. Its ratio to another error is then a bound.
ERROR_RESOLUTION = 2.0**-46
BOOTSTRAP_RESAMPLES = 10_000  # an episode contrast's interval


def resolved(values: pd.Series) -> pd.Series:
    """Errors with every value below ERROR_RESOLUTION taken at it."""
    return values.clip(lower=ERROR_RESOLUTION)


@dataclass(frozen=True)
class Interval:
    """A configuration's central value over seeds and its 95% confidence interval.

    For errors (none negative), the geometric mean and the t interval of the mean log, exponentiated:
    it never goes below zero. A value below ERROR_RESOLUTION is taken at it (`floored` counts them):
    the centre is then an upper bound. Otherwise (PSNR, SSIM, sizes and times, shares) the arithmetic
    mean and its t interval, cut at 0 where the metric cannot be negative. Either is cut at the
    largest value the metric can take (1 for an error of pixels in [0, 1] or a share).
    `low` and `high` are NaN below two values."""

    centre: float
    low: float
    high: float
    n: int
    geometric: bool
    floored: int = 0


def interval(values, log_scale: bool = True, nonnegative: bool = True, at_most: float = math.inf) -> Interval:
    """The Interval of `values` over seeds: on the log scale if `log_scale` and none is negative;
    either is cut at `at_most` (an error of pixels in [0, 1], a share: 1)."""
    values = pd.Series(np.sort(pd.Series(values, dtype=float).dropna().to_numpy()))  # sorted: the same sums whatever the runs' order
    n = len(values)
    if n == 0:
        return Interval(math.nan, math.nan, math.nan, 0, False)
    geometric = log_scale and bool((values >= 0).all())
    floored = int((values < ERROR_RESOLUTION).sum()) if geometric else 0
    data = np.log(resolved(values)) if geometric else values
    centre = float(data.mean())
    half = float(stats.t.ppf(0.5 + CONFIDENCE / 2, n - 1) * data.std(ddof=1) / math.sqrt(n)) if n > 1 else math.nan
    low, high = centre - half, centre + half
    if geometric:
        return Interval(math.exp(centre), math.exp(low), min(math.exp(high), at_most), n, True, floored)
    if nonnegative and not math.isnan(low):
        low = max(low, 0.0)
    return Interval(centre, low, min(high, at_most) if not math.isnan(high) else high, n, False)


@dataclass(frozen=True)
class Contrast:
    """A / B of one metric over the seeds both have: the geometric-mean ratio with its 95% CI, the
    paired t-test on the log-ratios, the exact sign-flip (permutation) test of the same, the seeds on
    which A is lower, and the seeds on which A's and B's error was below ERROR_RESOLUTION and taken at
    it (where only A's was, the ratio is an upper bound; only B's, a lower one). `holm` is filled in
    over the family (see `holm`)."""

    n: int
    ratio: float
    low: float
    high: float
    p: float
    p_exact: float
    a_lower: int
    a_floored: int = 0
    b_floored: int = 0
    holm: float = math.nan


def paired(a: pd.Series, b: pd.Series) -> Contrast:
    """Contrast of `a` over `b`, two Series of one error indexed by seed (a seed that either lacks is
    left out). Every value is on the log scale, an error below ERROR_RESOLUTION taken at it, so a 0
    (a model that predicts the frames exactly) is scored like any other value: an error at least as
    far below the other's, on as many seeds, is never judged less significant."""
    both = pd.concat([a.rename("a"), b.rename("b")], axis=1).dropna().sort_index()  # by seed: the same sums whatever the runs' order
    n = len(both)
    if n == 0:
        return Contrast(0, math.nan, math.nan, math.nan, math.nan, math.nan, 0)
    logs = np.log(resolved(both.a).to_numpy() / resolved(both.b).to_numpy())
    a_lower = int((both.a < both.b).sum())
    floored = [int((side < ERROR_RESOLUTION).sum()) for side in (both.a, both.b)]
    mean, low, high, p, p_exact = mean_test(logs, LOG_RESOLUTION)
    return Contrast(n, math.exp(mean), math.exp(low), math.exp(high), p, p_exact, a_lower, *floored)


def mean_test(values: np.ndarray, resolution: float) -> tuple[float, float, float, float, float]:
    """(mean, its 95% t interval low and high, the t-test's p, the exact sign-flip p) of per-seed
    log-ratios, NaN below two seeds.

    One rule, monotone: the t-test of the mean, with the spread of the values taken as at least what
    their `resolution` lets one resolve (resolution / sqrt(6): two values each known to within half
    a resolution step). An effect at least as large and at least as consistent is never judged less
    significant, down to every seed the same, where the t-test alone has no spread and would print
    p = 0: it gets the smallest p its resolution allows, not a p that jumps to the exact test's."""
    mean = float(values.mean())
    n = len(values)
    if n < 2:
        return mean, math.nan, math.nan, math.nan, math.nan
    spread = max(float(values.std(ddof=1)), resolution / math.sqrt(6)) / math.sqrt(n)
    half = float(stats.t.ppf(0.5 + CONFIDENCE / 2, n - 1)) * spread
    p = float(2 * stats.t.sf(abs(mean) / spread, n - 1))
    return mean, mean - half, mean + half, p, sign_flip(values)


@dataclass(frozen=True)
class EpisodeContrast:
    """A - B of control success, episode by episode: every controlled model plays the same episodes
    of its seed, from the same state and with the same draws, so two models' outcomes pair by
    (seed, episode). `difference` is the mean of success_A - success_B over the paired episodes, with
    its 95% interval from a hierarchical bootstrap (seeds resampled, then episodes within each);
    `p` is the exact within-episode permutation test of the outcomes (swapping A's and B's outcome
    in any episode: McNemar's exact test on the episodes only one of them solved, `a_only` and
    `b_only`). `holm` as for Contrast."""

    seeds: int
    episodes: int
    difference: float
    low: float
    high: float
    p: float
    a_only: int
    b_only: int
    holm: float = math.nan


def episode_contrast(a: pd.DataFrame, b: pd.DataFrame, resamples: int = BOOTSTRAP_RESAMPLES) -> EpisodeContrast:
    """EpisodeContrast of `a` over `b`: frames of seed, episode and success (one side's episodes that
    the other lacks are left out)."""
    both = a[["seed", "episode", "success"]].merge(b[["seed", "episode", "success"]], on=["seed", "episode"], suffixes=("_a", "_b"))
    if both.empty:
        return EpisodeContrast(0, 0, math.nan, math.nan, math.nan, math.nan, 0, 0)
    gaps = both.success_a.astype(int) - both.success_b.astype(int)
    a_only, b_only = int((gaps > 0).sum()), int((gaps < 0).sum())
    p = float(stats.binomtest(a_only, a_only + b_only).pvalue) if a_only + b_only else 1.0
    groups = [group.to_numpy() for _, group in gaps.groupby(both.seed)]
    low, high = hierarchical_interval(groups, resamples)
    return EpisodeContrast(len(groups), len(both), float(gaps.mean()), low, high, p, a_only, b_only)


def hierarchical_interval(groups: list[np.ndarray], resamples: int) -> tuple[float, float]:
    """The 95% percentile interval of the mean of `groups` (one array per seed) under a two-stage
    bootstrap: seeds drawn with replacement, then each drawn seed's values with replacement (seeded).
    Each resample's value is the mean of its seeds' means."""
    rng = np.random.default_rng(0)
    picks = rng.integers(len(groups), size=(resamples, len(groups)))
    means = np.empty((resamples, len(groups)))
    for index, values in enumerate(groups):
        slots = picks == index
        draws = rng.integers(len(values), size=(int(slots.sum()), len(values)))
        means[slots] = values[draws].mean(axis=1)
    totals = means.mean(axis=1)
    return float(np.quantile(totals, (1 - CONFIDENCE) / 2)), float(np.quantile(totals, (1 + CONFIDENCE) / 2))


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


def improves(loss: float, best: float, min_delta: float) -> bool:
    """Whether `loss` is at least `min_delta` of the best's size below the best so far: relative to
    |best|, so that a negative loss (a plug-in model's NLL) must also go down to improve."""
    return loss < best - min_delta * abs(best)


def replay(losses, min_delta: float) -> list[tuple[float, int]]:
    """After each validation (in order), the best so far and how many in a row have not improved on
    it: the state the rule of bench.run.callbacks.PlateauStopping keeps."""
    best, waited, states = math.inf, 0, []
    for loss in losses:
        best, waited = (loss, 0) if best == math.inf or improves(loss, best, min_delta) else (best, waited + 1)
        states.append((best, waited))
    return states


def waits(losses, min_delta: float) -> list[int]:
    """After each validation, how many in a row have not improved on the best so far (replay)."""
    return [waited for _, waited in replay(losses, min_delta)]


def plateau_at(losses, patience: int, min_delta: float) -> int | None:
    """The index of the validation at which early stopping on these losses stops: the patience-th
    in a row that does not improve on the best so far. None if it never would."""
    return next((index for index, waited in enumerate(waits(losses, min_delta)) if waited >= patience), None)


def ended_on_plateau(losses, patience: int, min_delta: float) -> bool:
    """Whether a run logged before early stopping existed ended on a plateau: its last `patience`
    validations did not improve on the best before them. A run whose rule would have fired at some
    validation but which then improved a lot (1.0, 0.995, ..., 0.991, then 0.5, 0.3) was still
    learning when it ended: it ended on its budget."""
    counts = waits(losses, min_delta)
    return bool(counts) and counts[-1] >= patience


def rank_correlation(x, y) -> tuple[float, float, str]:
    """Spearman's rho of x and y across configurations, its two-sided permutation p, and how that p
    was computed: exact, over all n! pairings, up to EXACT_ORDERINGS configurations (scipy's default
    p is a t approximation, which with 6 tied configurations printed 0.021 for an exact 0.10);
    100,000 random pairings (seeded) beyond."""
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    exact = len(x) <= EXACT_ORDERINGS
    rho = lambda y: stats.spearmanr(x, y).statistic  # noqa: E731 (one sample reordered: n! pairings, not n!^2)
    result = stats.permutation_test((y,), rho, permutation_type="pairings", n_resamples=np.inf if exact else 100_000, random_state=0)
    how = f"exact over all {math.factorial(len(x)):,} orderings" if exact else "permutation test, 100,000 random orderings"
    return float(rho(y)), float(result.pvalue), how
