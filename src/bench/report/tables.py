"""The report's tables (bench.report): one row per configuration (summary.csv and the Results
table, copy-last once per world), one row per run (results.csv), the closed loops step by step,
the text of a cell (a centre and its 95% interval on the metric's own scale), and the contrasts
as tables, each alone and beside another report's (--against)."""

from __future__ import annotations

import math

import pandas as pd

from bench.report import plots as report_plots
from bench.report.scales import CONTROL_METRICS, over_seeds
from bench.report.stats import ERROR_RESOLUTION, Interval
from bench.report.verdicts import BASELINE, HEADLINE, bound, number, other_interval, seeds_text, verdict
from bench.tracking.selection import column, natural

TABLE_METRICS = ["test/mse", "test/psnr", "test/ssim", "rollout/mse_closed", "cf/mse", "cf/sensitivity", "params", "train_time_s"]
# The PredNet family is scored in each closed loop (bench.run.metrics.Evaluation); other models have one, rollout/mse_h.
MODE_CURVES = {"lotter": "rollout_lotter/mse_h", "zero_error": "rollout_zero_error/mse_h"}


def cell(metric: str, centre: Interval) -> str:
    """A configuration's value: the centre and its 95% CI as a range where the interval is not
    symmetric (errors: geometric; or cut at its metric's range), mean ± half-width otherwise. An error
    below float32's resolution on some seed, taken at it, makes the centre an upper bound: "≤"."""
    if math.isnan(centre.centre):
        return "—"
    if metric == "params":
        return f"{centre.centre:,.0f}"
    mark = "≤" if centre.floored else ""
    if centre.floored == centre.n:  # every seed below the resolution: one value, no interval
        return f"≤{ERROR_RESOLUTION:.2g}"
    # the centre, the ends of a range and a half-width; a time in whole seconds (16,787, not 1.679e+04)
    figure, end, half = (",.0f",) * 3 if metric == "train_time_s" else (".4g", ".3g", ".2g")
    if math.isnan(centre.low):
        return f"{mark}{centre.centre:{figure}}"
    if centre.geometric or not math.isclose(centre.centre - centre.low, centre.high - centre.centre):
        # On the log scale, or cut at the metric's range: not centre ± a half-width, whose end would read past it
        return f"{mark}{centre.centre:{figure}} ({centre.low:{end}}–{centre.high:{end}})"
    return f"{centre.centre:{figure}} ± {(centre.high - centre.low) / 2:{half}}"


def subsets_of(runs: pd.DataFrame) -> list[str]:
    """A world's step subsets (test/mse_wrap, test/mse_contact, ...), logged beside test/mse."""
    return sorted(name.removeprefix("metrics.") for name in runs.columns if name.startswith("metrics.test/mse_") and name != "metrics.test/mse_t")


def counted(runs: pd.DataFrame) -> pd.Series:
    """Whether a run is one of the report's numbers: the newest FINISHED run of each configuration
    and seed. An older one (a configuration rerun with force=true, or by newer code in an
    experiment-level report) would count its seed twice in the table, as if it were another seed."""
    finished = runs[runs.status == "FINISHED"].sort_values("start_time")
    newest = finished.drop_duplicates(["configuration", "params.seed"], keep="last").index
    return pd.Series(runs.index.isin(newest), index=runs.index)


def results(runs: pd.DataFrame, settings: pd.DataFrame, keys: list[str], order: list[str]) -> tuple[pd.DataFrame, pd.DataFrame]:
    """The per-configuration table twice: numeric (summary.csv) and as text for the report; copy-last last."""
    finished = runs[runs.counted]
    subsets = subsets_of(runs)
    controlled = [metric for metric in CONTROL_METRICS if f"metrics.{metric}" in runs]
    metrics = [TABLE_METRICS[0], *subsets, *TABLE_METRICS[1:-2], *controlled, *TABLE_METRICS[-2:]]
    numeric, shown = [], []
    for label in order:
        mine = runs.configuration == label
        done = finished[finished.configuration == label]
        setting = {key: settings.loc[mine, key].iloc[0] for key in keys}
        failed = int((mine & (runs.status != "FINISHED")).sum())
        budget = int((done.stopping != "").sum() - done.stopping.str.startswith("plateau").sum())
        row = {"configuration": label, **setting, "n": len(done), "failed": failed, "at_budget": budget}
        text = {**(setting or {"configuration": label}), "n": f"{len(done)}" + (f" ({budget} at budget)" if budget else "") + (f" (+{failed} failed)" if failed else "")}
        for metric in metrics:
            values = done.get(f"metrics.{metric}", pd.Series(dtype=float))
            centre = over_seeds(metric, values)
            row.update({f"{metric}_centre": centre.centre, f"{metric}_low": centre.low, f"{metric}_high": centre.high})
            text[metric] = cell(metric, centre)
        numeric.append(row)
        shown.append(text)
    worlds = sorted(set(finished.tags_data))
    for world in worlds:  # copy-last of each world on its own: a world's frames set its error
        name = "copy-last (reference)" + (f", {world}" if len(worlds) > 1 else "")
        row, text = {"configuration": name, "failed": 0}, {(keys or ["configuration"])[0]: name}
        for metric in (HEADLINE, *subsets):
            values = per_seed_baseline(finished[finished.tags_data == world], BASELINE + metric.removeprefix(HEADLINE))
            centre = over_seeds(metric, values)
            row.update({f"{metric}_centre": centre.centre, f"{metric}_low": centre.low, f"{metric}_high": centre.high} | ({"n": centre.n} if metric == HEADLINE else {}))
            text.update({metric: cell(metric, centre)} | ({"n": str(centre.n)} if metric == HEADLINE else {}))
        numeric.append(row)
        shown.append(text)
    return pd.DataFrame(numeric), pd.DataFrame(shown).fillna("—")


def per_run(runs: pd.DataFrame, keys: list[str]) -> pd.DataFrame:
    """results.csv: one row per run, to re-analyse a report without the database: its
    configuration, swept settings, seed, identity, how training ended, and every scalar."""
    curves = {*report_plots.CURVES, report_plots.BASELINE_CURVE, *MODE_CURVES.values()}
    scalars = sorted(name for name in runs if name.startswith("metrics.") and name.removeprefix("metrics.") not in curves)
    table = pd.DataFrame({"configuration": runs.configuration})
    for key in keys:
        table[key] = column(runs, f"params.{key}") if key not in ("model", "data") else column(runs, f"tags.{key}")
    table["seed"] = pd.to_numeric(column(runs, "params.seed"), errors="coerce")
    table["status"], table["run_id"], table["counted"] = runs.status, runs.run_id, runs.counted
    for tag in ("git_sha", "config_hash", "code_version", "data_hash", "best_step", "stopped_step", "converged"):
        table[tag] = column(runs, f"tags.{tag}")
    table["stopping_reason"] = runs.stopping
    for name in scalars:
        table[name.removeprefix("metrics.")] = runs[name]
    return table.sort_values(["configuration", "seed"], key=natural).reset_index(drop=True)


def per_seed_baseline(runs: pd.DataFrame, metric: str = BASELINE) -> pd.Series:
    """Copy-last's error once per seed (and data): every run of a seed logs the same value."""
    if f"metrics.{metric}" not in runs:  # runs from before the harness logged it
        return pd.Series(dtype=float)
    return runs.groupby([column(runs, "tags.data"), runs["params.seed"]])[f"metrics.{metric}"].mean()


def closed_loop_table(histories: pd.DataFrame, finished: pd.DataFrame, order: list[str]) -> pd.DataFrame:
    """One row per configuration and closed loop: rollout mse_h at each h, over seeds."""
    rows = []
    for label in order:
        ids = finished.run_id[finished.configuration == label]
        mine = histories[histories.run_id.isin(ids)]
        modes = {mode: key for mode, key in MODE_CURVES.items() if (mine.key == key).any()} or {"its own": "rollout/mse_h"}
        for mode, key in modes.items():
            points = mine[mine.key == key].pivot_table(index="step", columns="run_id", values="value")
            row = {"configuration": label, "closed loop": mode}
            for h, values in points.iterrows():
                row[f"h={h}"] = cell(key, over_seeds(key, values))
            rows.append(row)
    return pd.DataFrame(rows).fillna("—")


def contrast_table(table: pd.DataFrame) -> pd.DataFrame:
    return pd.DataFrame({
        "contrast": table.A + " / " + table.B, "metric": table.metric, "n": table.n, "ratio": [bound(row) + number(row.ratio) for row in table.itertuples()],
        "95% CI": [("—" if math.isnan(low) else f"{low:.3g}–{high:.3g}") for low, high in zip(table.low, table.high)],
        "p (t, log ratio)": table.p.map(number), "p (exact sign-flip)": table.p_exact.map(number), "Holm p": table.holm.map(number),
        "A lower": [f"{row.a_lower} of {row.n}{seeds_text(row)}" for row in table.itertuples()], "verdict": [verdict(row) for row in table.itertuples()],
    })  # fmt: skip


def against_table(compared: pd.DataFrame, name: str) -> pd.DataFrame:
    return pd.DataFrame({
        "contrast": compared.A + " / " + compared.B, "metric": compared.metric, "ratio": compared.bound + compared.ratio.map(number),
        f"ratio in {name} (95% CI)": [other_interval(row) for row in compared.itertuples()],
        "verdict": compared.verdict, f"verdict in {name}": compared.verdict_other, "held": compared.verdict_held.map({True: "yes", False: "**no**"}),
        "inside its CI": compared.inside_other_ci.map({True: "yes", False: "**no**"}).fillna("—"),
    })  # fmt: skip
