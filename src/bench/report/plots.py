"""The report's figures (bench.report): per-step error curves, the headline metric per
configuration, and learning curves. Each figure is drawn from MLflow's values alone."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd

from bench.report.scales import NOT_ERRORS, over_seeds
from bench.report.stats import interval, resolved

CURVES = {"test/mse_t": "t (frame)", "rollout/mse_h": "h (step after the context; h = 1 from true frames)"}
BASELINE_CURVE = "baseline/copylast_mse_t"
LEARNING = ("val/loss", "val/mse")


def pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def yscale(values: pd.Series, metric: str) -> str:
    """A log axis where the values span more than a factor of 10 (convlstm next to copy-last), else
    linear. An error is read as the tables read it, a 0 taken at float32's resolution: a model that
    predicts a world exactly is drawn at that floor, not flattening every other model onto a linear 0."""
    values = values.dropna()
    if metric not in NOT_ERRORS and len(values) and values.min() >= 0:
        values = resolved(values)
    return "log" if len(values) and values.min() > 0 and values.max() > 10 * values.min() else "linear"


def band(axis, table: pd.DataFrame, metric: str, label: str, **style) -> None:
    """Centre of a steps x runs table of `metric` with its 95% confidence band (bench.report.scales)."""
    rows = [over_seeds(metric, row) for _, row in table.iterrows()]
    centre = np.array([row.centre for row in rows])
    low = np.array([row.low if not math.isnan(row.low) else row.centre for row in rows])
    high = np.array([row.high if not math.isnan(row.high) else row.centre for row in rows])
    line = axis.plot(table.index, centre, marker="o", markersize=3, label=label, **style)[0]
    axis.fill_between(table.index, low, high, color=line.get_color(), alpha=0.2)


def save(figure, path: Path) -> None:
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    pyplot().close(figure)


def plot_curves(histories: pd.DataFrame, finished: pd.DataFrame, order: list[str], path: Path) -> None:
    plt = pyplot()
    figure, axes = plt.subplots(1, len(CURVES), figsize=(11, 4), squeeze=False)
    for axis, (key, xlabel) in zip(axes[0], CURVES.items()):
        for label in order:
            ids = finished.run_id[finished.configuration == label]
            points = histories[(histories.key == key) & histories.run_id.isin(ids)]
            if not points.empty:
                band(axis, points.pivot_table(index="step", columns="run_id", values="value"), key, label)
        if key == "test/mse_t":
            baseline = histories[histories.key == BASELINE_CURVE].groupby("step")["value"].mean()
            axis.plot(baseline.index, baseline.values, "k--", label="copy-last")
        axis.set(xlabel=xlabel, ylabel="MSE", title=key, yscale=yscale(histories.value[histories.key.isin([key, BASELINE_CURVE])], key))
        axis.legend(fontsize=7)
    save(figure, path)


def plot_headline(finished: pd.DataFrame, order: list[str], keys: list[str], headline: str, reference: pd.Series, path: Path) -> None:
    """Each configuration's seeds (grey) and centre with its 95% CI; copy-last dashed (one line per world)."""
    plt = pyplot()
    order = [label for label in order if (finished.configuration == label).any()]  # failed ones have nothing to show
    figure, axis = plt.subplots(figsize=(max(4.5, 0.9 * len(order) + 2.5), 3.8))
    for x, label in enumerate(order):
        values = finished.loc[finished.configuration == label, f"metrics.{headline}"].dropna()
        centre = over_seeds(headline, values)
        error = None if math.isnan(centre.low) else [[centre.centre - centre.low], [centre.high - centre.centre]]
        axis.scatter([x] * len(values), resolved(values) if centre.geometric else values, color="0.6", s=14, zorder=2)
        axis.errorbar(x, centre.centre, yerr=error, fmt="o", color="C0", capsize=5, zorder=3)
    worlds = reference.groupby(level=0) if len(reference) else []  # indexed by (data, seed): one line per world
    for (world, values), style in zip(worlds, ("--", ":", "-.")):
        axis.axhline(interval(values).centre, color="k", linestyle=style, label="copy-last" + (f", {world}" if len(worlds) > 1 else ""))
    ticks = [label.split("=", 1)[-1] for label in order] if len(keys) == 1 else order
    wide = max(map(len, ticks), default=0) >= 10
    axis.set_xticks(range(len(order)), ticks, rotation=30 if wide else 0, ha="right" if wide else "center")
    shown = pd.concat([finished[f"metrics.{headline}"], reference])
    axis.set(xlabel=", ".join(keys) or "configuration", ylabel=headline, title=f"{headline} (geometric mean, 95% CI)", yscale=yscale(shown, headline))
    axis.legend(fontsize=8)
    save(figure, path)


def plot_learning(histories: pd.DataFrame, finished: pd.DataFrame, order: list[str], path: Path) -> bool:
    """val/loss and val/mse against the training step: per configuration the mean over the seeds
    still training at that step, shaded from the lowest to the highest seed; a cross where each
    run stopped. False (no figure) if no run logged a validation."""
    if not histories.key.isin(LEARNING).any():
        return False
    plt = pyplot()
    figure, axes = plt.subplots(1, len(LEARNING), figsize=(11, 4), squeeze=False)
    for axis, key in zip(axes[0], LEARNING):
        for index, label in enumerate(order):
            ids = finished.run_id[finished.configuration == label]
            points = histories[(histories.key == key) & histories.run_id.isin(ids)]
            if points.empty:
                continue
            table = points.pivot_table(index="step", columns="run_id", values="value")
            colour = f"C{index % 10}"
            axis.plot(table.index, table.mean(axis=1), color=colour, label=label)
            axis.fill_between(table.index, table.min(axis=1), table.max(axis=1), color=colour, alpha=0.15)
            ends = points.sort_values("step").groupby("run_id").last()
            axis.scatter(ends.step, ends.value, color=colour, marker="x", s=18)
        axis.set(xlabel="training step", ylabel=key, title=f"{key} (mean over seeds, range shaded; x: run ended)", yscale="log")
        axis.legend(fontsize=7)
    save(figure, path)
    return True
