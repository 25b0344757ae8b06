"""The statistics behind the verdicts (bench.stats), each against the mistake it guards."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest
import torch
from scipy import stats as scipy_stats

from bench.report import stats
from bench.run.callbacks import PlateauStopping


def test_contrast_is_paired_by_seed():
    """Seeds pair the runs (same data, same copy-last): A is 10% below B on every seed, while the
    seeds themselves differ 16-fold. Paired, that is unmistakable; unpaired (Welch), it drowns."""
    b = pd.Series([0.001, 0.002, 0.004, 0.008, 0.016], index=range(5))
    a = b * np.array([0.89, 0.91, 0.90, 0.88, 0.92])
    result = stats.paired(a, b)
    assert result.n == 5 and result.a_lower == 5
    assert result.ratio == pytest.approx(np.exp(np.mean(np.log(a / b))))
    assert result.p < 0.001  # Welch on the same values: p > 0.8
    assert scipy_stats.ttest_ind(a, b, equal_var=False).pvalue > 0.8
    assert result.low < result.ratio < result.high < 1


def test_contrast_pairs_by_seed_not_by_position():
    """A seed that one side lacks is left out, and the pairs follow the seed, not the row order."""
    a = pd.Series([0.9, 1.8, 3.6], index=[2, 0, 1])
    b = pd.Series([2.0, 4.0, 1.0, 9.0], index=[0, 1, 2, 3])
    result = stats.paired(a, b)
    assert result.n == 3 and result.ratio == pytest.approx(0.9) and result.a_lower == 3


def test_exact_sign_flip_floor():
    """Every seed on one side: the exact test's p is 2 / 2^n, so 3 seeds can never reach 0.05."""
    assert stats.sign_flip(np.log([0.5, 0.6, 0.7])) == pytest.approx(0.25)
    assert stats.sign_flip(np.log([0.5, 0.6, 0.7, 0.8, 0.9])) == pytest.approx(0.0625)


def test_the_same_gap_on_every_seed_is_not_p_zero():
    """Shares move in steps of 1/episodes, so a gap can be the same on every seed: the t-test then
    has no spread and printed p = 0 (or 3.5e-16 where the gaps differ in the 17th digit), a
    verdict from 2 or 3 seeds. Its p is the exact one, which 3 seeds cannot push below 0.25."""
    seeds = range(3)
    same = stats.paired_difference(pd.Series([0.3, 0.5, 0.7], index=seeds), pd.Series([0.2, 0.4, 0.6], index=seeds))
    assert same.difference == pytest.approx(0.1) and same.low == same.high == same.difference
    assert same.p == same.p_exact == pytest.approx(0.25)
    rounding = stats.paired_difference(pd.Series([0.9, 0.8]), pd.Series([0.8, 0.7]))  # gaps 0.1 and 0.09999999999999998
    assert rounding.p == pytest.approx(0.5)
    ratio = stats.paired(pd.Series([0.2, 0.4, 0.8]), pd.Series([0.4, 0.8, 1.6]))  # half on every seed
    assert ratio.ratio == pytest.approx(0.5) and ratio.p == pytest.approx(0.25)
    none = stats.paired_difference(pd.Series([0.5, 0.5]), pd.Series([0.5, 0.5]))
    assert none.difference == 0 and none.p == 1.0


def test_interval_of_an_error_never_goes_below_zero():
    """A normal-theory interval of these three errors is -0.011 to 0.018; on the log scale it is
    positive and holds the geometric mean."""
    values = [0.0001, 0.0003, 0.01]
    arithmetic = np.mean(values) - scipy_stats.t.ppf(0.975, 2) * np.std(values, ddof=1) / math.sqrt(3)
    assert arithmetic < 0
    result = stats.interval(values)
    assert result.geometric and 0 < result.low < result.centre < result.high
    assert result.centre == pytest.approx(scipy_stats.gmean(values))
    with_zero = stats.interval([0.0, 0.0001, 0.02])  # an exact zero: arithmetic, cut at zero
    assert not with_zero.geometric and with_zero.low == 0.0
    signed = stats.interval([-1.0, 0.0, 0.5], nonnegative=False)  # SSIM can be negative
    assert signed.low < -1


def test_holm_steps_down():
    """Holm multiplies the k-th smallest p by (m - k + 1) and keeps the sequence monotone; NaN
    (a contrast with one seed) is not part of the family."""
    adjusted = stats.holm([0.01, 0.03, 0.02, math.nan, 0.5])
    np.testing.assert_allclose(adjusted[[0, 1, 2, 4]], [0.04, 0.06, 0.06, 0.5])
    assert math.isnan(adjusted[3])


def test_plateau_rule_matches_the_callback():
    """bench.report.stats.plateau_at replays the rule PlateauStopping applies during training: a
    relative min_delta, counted against the best so far."""
    losses = [1.0, 0.5, 0.498, 0.4, 0.399, 0.398, 0.397, 0.3]  # 0.4 is 20% below 0.5: a new best
    assert stats.plateau_at(losses, patience=3, min_delta=0.01) == 6
    assert stats.plateau_at(losses, patience=4, min_delta=0.01) is None
    assert stats.plateau_at([1.0, 0.99, 0.98, 0.97], patience=2, min_delta=0.0) is None  # any improvement counts
    callback = PlateauStopping(patience=3, min_delta=0.01)
    stops = [callback._evaluate_stopping_criteria(torch.tensor(loss))[0] for loss in losses]
    assert stops.index(True) == 6 and callback.plateaued


def test_a_share_is_contrasted_by_its_paired_difference():
    """control/success is a share: 0 is an ordinary value. A log ratio drops every seed where B
    reached no goal (here two of three); the paired difference keeps them all."""
    a = pd.Series([0.9, 1.0, 0.8], index=[0, 1, 2])
    b = pd.Series([0.0, 0.1, 0.0], index=[0, 1, 2])
    assert stats.paired(a, b).n == 1  # what a ratio would have left
    result = stats.paired_difference(a, b)
    assert result.n == 3 and result.a_higher == 3 and result.difference == pytest.approx(0.8667, abs=1e-4)
    assert result.p == pytest.approx(scipy_stats.ttest_rel(a, b).pvalue) and result.p_exact == pytest.approx(0.25)
    assert result.low < result.difference < result.high


def test_rank_correlation_of_error_and_success_across_configurations():
    """Spearman across configurations' centres; fewer than 3 with both metrics: nothing said."""
    from bench.report.verdicts import rank_line

    summary = pd.DataFrame({"test/mse_centre": [0.001, 0.002, 0.004, 0.02], "control/success_centre": [0.9, 0.5, 0.3, float("nan")]})
    assert "Across the 3 controlled configurations" in rank_line(summary) and "rho = -1.00" in rank_line(summary)
    assert rank_line(summary.iloc[1:]) is None and rank_line(summary[["test/mse_centre"]]) is None


def test_a_cut_interval_is_printed_as_its_range():
    """An error that is exactly 0 on one seed falls back to the arithmetic interval, cut at 0; printed
    as centre ± half its range it read 0.0067 ± 0.018 for these three, whose low end is below zero."""
    from bench.report.tables import cell

    cut = stats.interval([0.0, 0.0001, 0.02])
    text = cell("test/mse", cut)
    assert text == f"{cut.centre:.4g} (0–{cut.high:.3g})"
    assert "±" not in text
    assert "±" in cell("test/psnr", stats.interval([30.0, 31.0, 33.0], log_scale=False))
