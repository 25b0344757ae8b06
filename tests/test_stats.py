"""The statistics behind the verdicts (bench.stats), each against the mistake it guards."""

from __future__ import annotations

import itertools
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


def test_a_model_that_predicts_exactly_is_scored_like_any_other_and_monotone():
    """SimVP given the action predicts the minimal world exactly: an error of 0 on some seeds, a few
    roundings (4e-13) on others. A 0 has no log; leaving those seeds out (as the harness did) scored
    0, 0, 0, 0, 4e-13 on one paired seed ("cannot tell") while 0 on all five read "lower on every
    seed": an error lower on more seeds judged less. Taken at float32's resolution, every mix is
    scored on all its seeds, the ratio only falls as A's errors do, and says where it is a bound."""
    from bench.report import tables, verdicts

    errors = pd.Series([1e-4, 2e-4, 1.5e-4, 1e-4, 3e-4], index=range(5))
    steps = [[0.0] * 5, [0.0] * 4 + [4e-13], [0.0, 4e-13, 0.0, 4e-13, 0.0], [4e-13] * 5, [4e-13] * 4 + [5e-5]]
    results = [stats.paired(pd.Series(values, index=range(5)), errors) for values in steps]
    assert all(result.n == 5 and result.a_lower == 5 for result in results)
    assert all(result.p < 0.05 for result in results)
    assert [result.ratio for result in results] == sorted(result.ratio for result in results), "A's errors rise step by step"
    assert results[0].p <= results[3].p, "every seed's log-ratio shifted alike: as consistent, a smaller effect"
    assert [result.a_floored for result in results] == [5, 4, 3, 0, 0]
    rows = [pd.Series({"A": "simvp_action", "B": "afa", "metric": "test/mse", **vars(result), "holm": result.p, "unpaired": ""}) for result in results]
    assert all(verdicts.verdict(row) == "**simvp_action lower**" for row in rows)
    table = tables.contrast_table(pd.DataFrame(rows))
    assert table.ratio.str.startswith("≤").tolist() == [True, True, True, False, False]
    assert "float32's resolution" in verdicts.contrast_lines(pd.DataFrame(rows[:1]))[0]
    flipped = stats.paired(errors, pd.Series(steps[0], index=range(5)))
    assert flipped.b_floored == 5 and verdicts.bound(flipped) == "≥" and flipped.ratio == pytest.approx(1 / results[0].ratio)
    both = stats.paired(pd.Series(steps[0], index=range(5)), pd.Series(steps[0], index=range(5)))
    assert (both.n, both.ratio, both.p) == (5, 1.0, 1.0), "both exact: nothing to tell apart"


def test_exact_sign_flip_floor():
    """Every seed on one side: the exact test's p is 2 / 2^n, so 3 seeds can never reach 0.05."""
    assert stats.sign_flip(np.log([0.5, 0.6, 0.7])) == pytest.approx(0.25)
    assert stats.sign_flip(np.log([0.5, 0.6, 0.7, 0.8, 0.9])) == pytest.approx(0.0625)


@pytest.mark.parametrize("values", [[1.0, -2.0, 3.0], [0.5, -0.1, 0.2, 0.4], [-0.3, 0.1, -0.2, 0.25, -0.05]])
def test_sign_flip_of_mixed_signs_is_the_enumerated_p(values):
    """Seeds on both sides: the exact two-sided p is twice the smaller tail of the 2^n sign-flipped
    means, enumerated here independently ([1, -2, 3]: 6 of 8 sums reach |2|, p = 0.75). A test that
    returned its floor 2/2^n whatever the signs passed the all-positive case alone."""
    observed = np.mean(values)
    means = np.array([np.mean(np.array(values) * signs) for signs in itertools.product([1, -1], repeat=len(values))])
    tolerance = 1e-12
    expected = min(1.0, 2 * min(np.mean(means >= observed - tolerance), np.mean(means <= observed + tolerance)))
    assert stats.sign_flip(np.array(values)) == pytest.approx(expected)
    if values == [1.0, -2.0, 3.0]:
        assert expected == pytest.approx(0.75)


def test_interval_uses_the_t_quantile_of_its_seeds():
    """Five seeds: the 95% interval is the mean log-ratio +- t(4) = 2.7764 (a table's value) times
    its standard error; 1.96, the normal quantile, gives a narrower one that passes an order check."""
    logs = np.array([-0.2, -0.1, -0.15, -0.3, -0.05])
    b = pd.Series([0.01, 0.02, 0.03, 0.04, 0.05])
    result = stats.paired(b * np.exp(logs), b)
    half = 2.7764451051977987 * logs.std(ddof=1) / math.sqrt(5)
    assert result.low == pytest.approx(math.exp(logs.mean() - half)) and result.high == pytest.approx(math.exp(logs.mean() + half))
    assert result.p == pytest.approx(scipy_stats.ttest_1samp(logs, 0.0).pvalue)  # a spread above rounding: the plain t-test


def test_verdicts_are_monotone_down_to_every_seed_the_same():
    """An effect at least as large and as consistent is never less significant. The same log-ratio
    -0.72 on three seeds has no spread; it used to take the exact p (0.25: no difference shown),
    while a noisier -0.72, -0.72, -0.80 got the t-test's 0.0013. Now its spread is the float32
    rounding of a logged error (2^-23 / sqrt(6)), and p is the t-test's: for 2 degrees of freedom,
    two-sided p = 1 - t / sqrt(t^2 + 2)."""
    b = pd.Series([0.01, 0.02, 0.04])
    same = stats.paired(b * math.exp(-0.72), b)
    noisier = stats.paired(b * np.exp([-0.72, -0.72, -0.80]), b)
    t = 0.72 / (2.0**-23 / math.sqrt(6) / math.sqrt(3))
    assert same.p == pytest.approx(1 - t / math.sqrt(t**2 + 2), rel=1e-3) and 0 < same.p < 1e-9
    assert noisier.p == pytest.approx(scipy_stats.ttest_1samp(np.log(noisier.ratio) * 0 + [-0.72, -0.72, -0.80], 0).pvalue, rel=1e-6)
    assert same.p < noisier.p < 0.05
    assert same.p_exact == noisier.p_exact == pytest.approx(0.25)  # printed beside: what 3 seeds can show without a model
    none = stats.paired(b, b)
    assert none.ratio == 1 and none.p == 1.0


def test_success_is_contrasted_episode_by_episode():
    """Every controlled model plays the same episodes: A reaches 5 of 50 more than B on each of 3
    seeds, and nothing B reaches. On seed means that is a gap of 0.1 three times, which the exact
    test cannot push below 0.25; episode by episode it is 15 episodes to 0, McNemar's exact p =
    2 / 2^15."""
    rows = [{"seed": seed, "episode": episode, "success": episode < 20 + 5 * (side == "a")} for seed in range(3) for episode in range(50) for side in "a"]
    a = pd.DataFrame(rows)
    b = a.assign(success=a.episode < 20)
    result = stats.episode_contrast(a, b)
    assert (result.seeds, result.episodes, result.a_only, result.b_only) == (3, 150, 15, 0)
    assert result.difference == pytest.approx(0.1) and result.p == pytest.approx(2 / 2**15)
    assert 0 < result.low <= 0.1 <= result.high <= 0.2
    flipped = stats.episode_contrast(b, a)
    assert flipped.difference == pytest.approx(-0.1) and flipped.p == pytest.approx(result.p)
    assert stats.episode_contrast(a, a).p == 1.0 and stats.episode_contrast(a, a).low == 0.0


def test_interval_of_an_error_never_goes_below_zero():
    """A normal-theory interval of these three errors is -0.011 to 0.018; on the log scale it is
    positive and holds the geometric mean."""
    values = [0.0001, 0.0003, 0.01]
    arithmetic = np.mean(values) - scipy_stats.t.ppf(0.975, 2) * np.std(values, ddof=1) / math.sqrt(3)
    assert arithmetic < 0
    result = stats.interval(values)
    assert result.geometric and 0 < result.low < result.centre < result.high
    assert result.centre == pytest.approx(scipy_stats.gmean(values))
    with_zero = stats.interval([0.0, 0.0001, 0.02])  # an exact zero: at float32's resolution, still on the log scale
    assert with_zero.geometric and with_zero.floored == 1 and 0 < with_zero.low < with_zero.centre
    signed = stats.interval([-1.0, 0.0, 0.5], nonnegative=False)  # SSIM can be negative
    assert signed.low < -1


def test_holm_steps_down():
    """Holm multiplies the k-th smallest p by (m - k + 1) and keeps the sequence monotone; NaN
    (a contrast with one seed) is not part of the family. 0.01, 0.04, 0.045 is where Holm's
    step-down (0.03, 0.08, 0.08) and Hochberg's step-up (0.03, 0.045, 0.045) part."""
    adjusted = stats.holm([0.01, 0.03, 0.02, math.nan, 0.5])
    np.testing.assert_allclose(adjusted[[0, 1, 2, 4]], [0.04, 0.06, 0.06, 0.5])
    assert math.isnan(adjusted[3])
    np.testing.assert_allclose(stats.holm([0.045, 0.01, 0.04]), [0.08, 0.03, 0.08])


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


def test_relative_min_delta_is_sign_safe():
    """A negative val/loss (a plug-in model's NLL) that gets worse, -1.0 then -0.995: as a share of
    the best (best * (1 - min_delta) = -0.99) each was an improvement, and training never stopped.
    Relative to |best| it must go below -1.01 to improve."""
    losses = [-1.0, -0.995, -0.995, -0.995, -0.995]
    assert stats.plateau_at(losses, patience=3, min_delta=0.01) == 3
    assert stats.plateau_at([-1.0, -1.02, -1.04, -1.06], patience=2, min_delta=0.01) is None  # 2% better each time
    callback = PlateauStopping(patience=3, min_delta=0.01)
    stops = [callback._evaluate_stopping_criteria(torch.tensor(loss))[0] for loss in losses]
    assert stops.index(True) == 3


def test_convergence_is_judged_by_how_the_run_ended():
    """A run logged before early stopping existed is judged by its last validations: the rule would
    have fired at the sixth of these, but the run then halved its loss and was still learning."""
    from bench.report.verdicts import stopping

    runs = pd.DataFrame({"run_id": ["a", "b"], "status": "FINISHED", "tags.evaluated_checkpoint": "best.ckpt", "tags.stopping_reason": "",
                         "params.train.patience": "5", "params.train.min_delta": "0.01"})  # fmt: skip
    learning = [1.0, 0.995, 0.994, 0.993, 0.992, 0.991, 0.5, 0.3]
    flat = [1.0, 0.5, 0.499, 0.498, 0.497, 0.496, 0.495]
    histories = pd.DataFrame([{"run_id": run, "key": "val/loss", "step": step, "value": value} for run, losses in (("a", learning), ("b", flat)) for step, value in enumerate(losses)])
    assert stats.plateau_at(learning, 5, 0.01) == 5
    assert list(stopping(runs, histories)) == ["budget (judged)", "plateau (judged)"]


def test_rank_correlation_of_error_and_success_across_configurations():
    """Spearman across configurations' centres; fewer than 3 with both metrics: nothing said."""
    from bench.report.verdicts import rank_line

    summary = pd.DataFrame({"test/mse_centre": [0.001, 0.002, 0.004, 0.02], "control/success_centre": [0.9, 0.5, 0.3, float("nan")]})
    assert "Across the 3 controlled configurations" in rank_line(summary) and "rho = -1.00" in rank_line(summary)
    assert rank_line(summary.iloc[1:]) is None and rank_line(summary[["test/mse_centre"]]) is None


@pytest.mark.parametrize(
    ("pairs", "exact"),
    [
        # the committed control studies' six configurations (test/mse, control/success), with ties:
        # scipy's t approximation printed p = 0.021 and 0.0051
        ([(0.0001521, 1.0), (0.000146, 1.0), (0.0057451, 0.2533), (0.0002693, 1.0), (0.0208333, 0.2533), (0.0055134, 0.2533)], 72 / 720),
        ([(0.0044698, 0.276), (0.0037816, 0.36), (0.0138639, 0.088), (0.0039284, 0.336), (0.0256315, 0.088), (0.0140021, 0.088)], 12 / 720),
    ],
)
def test_rank_correlation_p_is_exact_over_every_ordering(pairs, exact):
    """The p counts the orderings of the 6 successes whose |rho| reaches the observed one, here
    enumerated independently of scipy's permutation_test."""
    x, y = map(np.array, zip(*pairs))
    rho, p, how = stats.rank_correlation(x, y)
    observed = abs(scipy_stats.spearmanr(x, y).statistic)
    reached = sum(abs(scipy_stats.spearmanr(x, y[list(order)]).statistic) >= observed - 1e-12 for order in itertools.permutations(range(6)))
    assert reached / 720 == pytest.approx(exact)
    assert p == pytest.approx(exact) and how == "exact over all 720 orderings"


def test_an_error_below_resolution_is_printed_as_a_bound():
    """An error that is exactly 0 on one seed used to fall back to the arithmetic interval: printed as
    centre ± half its range it read 0.0067 ± 0.018 for these three, whose low end is below zero. On
    the log scale, the 0 taken at float32's resolution, it is a range above zero marked as a bound."""
    from bench.report.scales import over_seeds
    from bench.report.tables import cell

    some = stats.interval([0.0, 0.0001, 0.02])
    text = cell("test/mse", some)
    assert text == f"≤{some.centre:.4g} ({some.low:.3g}–{some.high:.3g})" and 0 < some.low
    assert "±" not in text
    assert cell("cf/sensitivity", stats.interval([0.0, 0.0, 0.0])) == f"≤{stats.ERROR_RESOLUTION:.2g}"  # an action-blind model
    assert "±" in cell("test/psnr", over_seeds("test/psnr", [30.0, 31.0, 33.0]))  # inside its range: centre ± half-width
    # Two seeds (t(1) = 12.7): the t interval of PSNR reached -25 dB and SSIM's 1.11; each is cut at
    # the values its metric can take, as a range (the interval of 37.38 ± 62 dB in a 2-seed report)
    psnr, ssim = over_seeds("test/psnr", [32.5, 42.26]), over_seeds("test/ssim", [0.976, 0.9955])
    assert cell("test/psnr", psnr) == f"{psnr.centre:.4g} (0–{psnr.high:.3g})" and psnr.high == pytest.approx(37.38 + 62.0, abs=0.1)
    assert cell("test/ssim", ssim) == f"{ssim.centre:.4g} ({ssim.low:.3g}–1)" and ssim.low == pytest.approx(0.9858 - 0.124, abs=1e-3)
    # An error of pixels in [0, 1] is at most 1: predrnn_action's test/mse over two seeds read
    # 0.0001826 (1.28e-10–261) before the cut
    mse = over_seeds("test/mse", [0.000557, 5.99e-05])
    assert cell("test/mse", mse) == f"{mse.centre:.4g} ({mse.low:.3g}–1)" and mse.centre == pytest.approx(math.sqrt(0.000557 * 5.99e-05))
    # a training time in whole seconds: it read 1.679e+04 for one run and 2052 ± 3e+02 for five
    assert cell("train_time_s", over_seeds("train_time_s", [16787.2])) == "16,787"
    assert cell("train_time_s", over_seeds("train_time_s", [1000.0, 1100.0, 1300.0])) == "1,133 ± 379"  # t(2) = 4.303, sd 152.8 / sqrt(3)
    assert cell("train_time_s", over_seeds("train_time_s", [1000.0, 2000.0, 3000.0])) == "2,000 (0–4,484)"  # cut at 0 s: a range
