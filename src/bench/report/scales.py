"""Each metric's scale and range: errors are read on the log scale, the rest (PSNR, SSIM, shares,
sizes, times) arithmetically, and every interval is cut at the values its metric can take."""

from __future__ import annotations

import math

from bench.report.stats import Interval, interval

SIGNED = ("test/psnr", "test/ssim")  # not errors: arithmetic means
CONTROL_METRICS = ["control/success", "control/random_success", "control/oracle_success"]  # where runs were controlled (bench.control)
# The values a metric can take, at which its interval is cut. Every world's frames and every model's
# prediction (clipped to [0, pixel_max = 1]) lie in [0, 1], so every error here (an MSE or MAE of
# pixels, cf/sensitivity among them) lies in [0, 1], and PSNR, 10 log10(1 / mse) at data range 1, is
# at least 0 dB. SSIM is at most 1. A size or a time: at least 0.
RANGES = {"test/psnr": (0.0, math.inf), "test/ssim": (-math.inf, 1.0), **{metric: (0.0, 1.0) for metric in CONTROL_METRICS}}
NOT_ERRORS = (*SIGNED, "params", "train_time_s", *CONTROL_METRICS)  # arithmetic means: the log scale is for errors


def over_seeds(metric: str, values) -> Interval:
    """The metric's values over seeds as an Interval on its own scale: the log scale for errors."""
    error = metric not in NOT_ERRORS
    low, high = RANGES.get(metric, (0.0, 1.0) if error else (0.0, math.inf))
    return interval(values, log_scale=error, nonnegative=low == 0.0, at_most=high)
