"""`python -m bench.report SWEEP_OR_EXPERIMENT`: the ablation report of a sweep, from MLflow alone.

A report is a folder `reports/NAME/`: `report.md` (reads on GitHub), `report.html` (one
self-contained file, images inline), `results.csv` (one row per configuration) and PNG plots. For
a sweep it is also logged as artifacts (`report/`) of the sweep's parent run. A sweep writes its
report when it ends (bench.sweep); this module rebuilds one on demand.

NAME is a sweep id (printed when the sweep starts), a preset name (its latest sweep) or an MLflow
experiment name (all runs in it). Everything comes from MLflow: the runs' params, tags and last
metric values, and `get_metric_history` for the per-step curves; never from a training's memory.

Module-level imports stay light (no torch, no mlflow) so that importing this is cheap.
"""

from __future__ import annotations

import argparse
import math
import os
import re
import sys
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from bench.render import to_html, to_markdown

HEADLINE = "test/mse"
TABLE_METRICS = ["test/mse", "test/psnr", "test/ssim", "rollout/mse_closed", "cf/mse", "cf/sensitivity", "params", "train_time_s"]
BASELINE = "baseline/copylast_mse"  # copy-last on the same test batches, logged by every run
CURVES = {"test/mse_t": "t (frame)", "rollout/mse_h": "h (step after the context; h = 1 from true frames)"}
BASELINE_CURVE = "baseline/copylast_mse_t"
# The PredNet family is scored in each closed loop (bench.metrics.Evaluation); other models have one, rollout/mse_h.
MODE_CURVES = {"lotter": "rollout_lotter/mse_h", "zero_error": "rollout_zero_error/mse_h"}
REUSED_IN_TAG = "reused_in_sweeps"  # on a FINISHED run: the later sweeps that reused it (bench.sweep.join)


@dataclass
class Selection:
    """The runs a report is about: `runs` has one row per run (parent runs left out)."""

    name: str
    uri: str
    runs: pd.DataFrame
    parent_id: str | None = None
    command: str | None = None
    rebuilt_by: str = ""  # the bench.report command that wrote the report


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.report", description="Write the ablation report of a sweep from MLflow.")
    parser.add_argument("target", help="sweep id, preset name (its latest sweep) or MLflow experiment name (all its runs)")
    parser.add_argument("--tracking-uri", default=os.environ.get("MLFLOW_TRACKING_URI", "sqlite:///mlflow.db"), help="default: %(default)s")
    parser.add_argument("--out", default="reports", help="folder that gets the report's folder (default: %(default)s)")
    parser.add_argument("--require-clean", action="store_true", help="refuse unless every run comes from one commit with no uncommitted code or config (how the committed reports are made)")
    args = parser.parse_args(argv)
    database = args.tracking_uri.removeprefix("sqlite:///")
    if args.tracking_uri.startswith("sqlite:///") and not Path(database).is_file():  # MLflow would create an empty one
        print(f"error: --tracking-uri={args.tracking_uri}: no MLflow database at {Path(database).resolve()}", file=sys.stderr)
        return 2
    try:
        folder = write_report(args.tracking_uri, args.target, args.out, require_clean=args.require_clean)
    except LookupError as error:
        print(f"error: {error.args[0]}", file=sys.stderr)
        return 2
    print(f"report: {folder / 'report.md'} (also report.html, results.csv)")
    return 0


def write_report(uri: str, target: str, reports_dir: str | Path = "reports", require_clean: bool = False) -> Path:
    """Write the report of `target` to reports_dir/target/ (and to its parent run); returns the folder.
    With `require_clean`, raise LookupError unless all runs come from one clean commit."""
    from mlflow.tracking import MlflowClient

    client = MlflowClient(tracking_uri=uri)
    selection = select_runs(client, uri, target)
    clean, code = code_state(selection.runs)
    if require_clean and not clean:
        raise LookupError(f"{target}: not a reference report: {code}; rerun the runs from one clean commit (git stash or commit first), or leave out --require-clean")
    from bench.tracking import redact  # lazily: bench.tracking imports lightning

    selection.rebuilt_by = f"python -m bench.report {target} --tracking-uri {portable(redact(uri))}" + (" --require-clean" if require_clean else "")
    folder = Path(reports_dir) / re.sub(r"[^\w.-]", "_", target)
    folder.mkdir(parents=True, exist_ok=True)
    blocks, table = build(client, selection, folder)
    table.to_csv(folder / "results.csv", index=False)
    (folder / "report.md").write_text(to_markdown(blocks))
    (folder / "report.html").write_text(to_html(blocks, folder, title=f"Report: {selection.name}"))
    if selection.parent_id:
        client.log_artifacts(selection.parent_id, str(folder), artifact_path="report")
    return folder


def column(frame: pd.DataFrame, name: str) -> pd.Series:
    """frame[name], or empty strings where no run has it (MLflow leaves out what nobody logged)."""
    return frame[name].fillna("") if name in frame else pd.Series("", index=frame.index, dtype=str)


# --- which runs -------------------------------------------------------------------------------


def search(client, experiment_ids: list[str], filter_string: str = "") -> pd.DataFrame:
    """The runs as a table like mlflow.search_runs' (params and tags are strings, metrics their
    last value), for this client's URI; mlflow.search_runs would set the process-wide URI."""
    rows, token = [], None
    while True:
        page = client.search_runs(experiment_ids, filter_string, max_results=1000, page_token=token)
        for run in page:
            row = {"run_id": run.info.run_id, "run_name": run.info.run_name, "status": run.info.status, "start_time": run.info.start_time}
            row.update({f"params.{key}": value for key, value in run.data.params.items()})
            row.update({f"metrics.{key}": value for key, value in run.data.metrics.items()})
            row.update({f"tags.{key}": value for key, value in run.data.tags.items()})
            rows.append(row)
        token = page.token
        if not token:
            return pd.DataFrame(rows)


def sweep_runs(client, experiment_ids: list[str], sweep_id: str) -> pd.DataFrame:
    """The runs of sweep `sweep_id`: its parent and jobs, and the FINISHED runs of earlier sweeps
    that its jobs reused instead of retraining (tagged REUSED_IN_TAG)."""
    own = search(client, experiment_ids, f"tags.sweep_id = '{sweep_id}'")
    if own.empty:  # no such sweep (a preset's name is part of its sweeps' ids: never match by LIKE alone)
        return own
    reused = search(client, experiment_ids, f"tags.{REUSED_IN_TAG} LIKE '%{sweep_id}%'")  # then whole ids only:
    reused = reused[[sweep_id in ids.split(",") for ids in column(reused, f"tags.{REUSED_IN_TAG}")]] if len(reused) else reused
    return pd.concat([own, reused], ignore_index=True).drop_duplicates("run_id") if len(reused) else own


def select_runs(client, uri: str, target: str) -> Selection:
    """Runs of sweep `target`, else of the latest sweep of preset `target`, else of experiment `target`."""
    experiments = {experiment.name: experiment.experiment_id for experiment in client.search_experiments()}
    if not experiments:
        raise LookupError(f"no experiments at {uri}")
    quoted = target.replace("'", "")  # MLflow's filter strings cannot escape a quote
    sweep = sweep_runs(client, list(experiments.values()), quoted)
    if sweep.empty:
        parents = search(client, list(experiments.values()), f"tags.preset = '{quoted}' and tags.sweep_parent = 'true'")
        if not parents.empty:
            latest = parents.sort_values("start_time").iloc[-1]["tags.sweep_id"]
            sweep = sweep_runs(client, list(experiments.values()), latest)
    if not sweep.empty:
        is_parent = column(sweep, "tags.sweep_parent") == "true"
        parents = sweep[is_parent]
        return Selection(
            name=target,
            uri=uri,
            runs=sweep[~is_parent].reset_index(drop=True),
            parent_id=parents.run_id.iloc[0] if len(parents) else None,
            command=column(parents, "tags.command").iloc[0] if len(parents) else None,
        )
    if target in experiments:
        runs = search(client, [experiments[target]])
        is_parent = column(runs, "tags.sweep_parent") == "true"
        return Selection(name=target, uri=uri, runs=runs[~is_parent].reset_index(drop=True))
    raise LookupError(f"{target!r} is no sweep id, preset with a sweep, or experiment at {uri} (experiments: {', '.join(experiments)})")


# --- configurations ---------------------------------------------------------------------------


def settings_of(runs: pd.DataFrame) -> pd.DataFrame:
    """What a run was asked to do: the `model` and `data` choices and every param, without the seed,
    params that copy it (data.seed), keys that never change a result (tracking.*, threads, ...) and
    the model's logged deviations (reported on their own)."""
    from bench.tracking import UNHASHED_KEYS  # lazily: bench.tracking imports lightning

    params = runs.filter(like="params.", axis=1).rename(columns=lambda column: column.removeprefix("params.")).fillna("")
    keep = [
        key for key in params
        if key != "seed" and key.split(".")[0] not in (*UNHASHED_KEYS, "deviation") and not (key.endswith(".seed") and (params[key] == params["seed"]).all())
    ]  # fmt: skip
    settings = params[keep].copy()
    settings.insert(0, "data", column(runs, "tags.data"))
    settings.insert(0, "model", column(runs, "tags.model"))
    return settings


def swept_keys(settings: pd.DataFrame) -> list[str]:
    """The settings that tell configurations apart, as a person would name them: `model` and `data`
    where they vary, and the params that vary among runs of one model and data. Params that change
    only with the model (num_gu exists only for afa) are left out: the model names them."""
    varying = [key for key in settings if settings[key].nunique() > 1]
    groups = settings.groupby(["model", "data"])
    return [key for key in varying if key in ("model", "data") or (groups[key].nunique() > 1).any()]


def natural(column: pd.Series) -> pd.Series:
    """Sort key: numbers as numbers (num_gu 2 before 10) where every value is one, else text."""
    numbers = pd.to_numeric(column, errors="coerce")
    return numbers if numbers.notna().all() else column


def labels(settings: pd.DataFrame, keys: list[str]) -> tuple[pd.Series, list[str]]:
    """Each run's configuration label ("num_gu=2", "afa", ...) and all labels in sorted order."""
    if not keys:
        label = pd.Series("all runs", index=settings.index)
        return label, ["all runs"]
    short = {key: key.rsplit(".", 1)[-1] for key in keys}
    if len(set(short.values())) < len(keys):  # model.x and data.x: keep the full names
        short = {key: key for key in keys}

    def name(row) -> str:
        return ", ".join(str(row[key]) if key in ("model", "data") else f"{short[key]}={row[key]}" for key in keys)

    label = settings[keys].apply(name, axis=1)
    ordered = settings[keys].drop_duplicates().sort_values(by=keys, key=natural)
    return label, [name(row) for _, row in ordered.iterrows()]


# --- statistics -------------------------------------------------------------------------------


def mean_ci(values) -> tuple[float, float, int]:
    """Mean, half-width of its 95% confidence interval (t-distribution, n - 1 degrees of freedom)
    and n; the half-width is NaN below two values."""
    from scipy import stats

    values = pd.Series(values, dtype=float).dropna()
    n = len(values)
    if n < 2:
        return (values.mean() if n else math.nan), math.nan, n
    return values.mean(), stats.t.ppf(0.975, n - 1) * values.std(ddof=1) / math.sqrt(n), n


def verdict(a, b) -> str:
    """Whether the difference between two sets of per-seed values exceeds their seed spread, in words."""
    from scipy import stats

    (mean_a, half_a, n_a), (mean_b, half_b, n_b) = mean_ci(a), mean_ci(b)
    if min(n_a, n_b) < 2:
        return "cannot tell with fewer than 2 seeds"
    apart = mean_a - half_a > mean_b + half_b or mean_b - half_b > mean_a + half_a
    with warnings.catch_warnings():  # copy-last is often the same for every seed: scipy warns, the answer stands
        warnings.simplefilter("ignore", RuntimeWarning)
        p = stats.ttest_ind(np.asarray(a, float), np.asarray(b, float), equal_var=False).pvalue  # NaN when neither varies
    test = f"Welch t-test p = {p:.2g}" if np.isfinite(p) else "no seed spread to test"
    if apart:
        return f"**larger than the seed spread** (95% CIs do not overlap; {test})"
    if np.isfinite(p) and p < 0.05:
        return f"probably real ({test}), though the 95% CIs overlap"
    return f"within the seed spread (95% CIs overlap; {test})"


def cell(metric: str, mean: float, half: float) -> str:
    if math.isnan(mean):
        return "—"
    if metric == "params":
        return f"{mean:,.0f}"
    return f"{mean:.4g}" if math.isnan(half) else f"{mean:.4g} ± {half:.2g}"


# --- the report -------------------------------------------------------------------------------


def build(client, selection: Selection, folder: Path) -> tuple[list, pd.DataFrame]:
    """The report's blocks (see to_markdown) and its results table; writes the plots into `folder`."""
    runs = selection.runs
    if runs.empty:
        raise LookupError(f"{selection.name!r} has no runs")
    settings = settings_of(runs)
    keys = swept_keys(settings)
    label, order = labels(settings, keys)
    runs = runs.assign(configuration=label)
    finished = runs[runs.status == "FINISHED"]
    failed = runs[runs.status != "FINISHED"]
    table, shown = results(runs, settings, keys, order)

    blocks: list = [("h1", f"Report: {selection.name}"), ("list", overview(selection, runs, finished, failed))]
    blocks += [("h2", "What was swept"), ("list", [f"`{key}`: {', '.join(map(str, values))}" for key, values in swept_values(settings, runs, keys)])]
    blocks += [("h2", "What was fixed"), *fixed(settings, keys)]
    blocks += [("h2", "Results"), ("p", RESULTS_NOTE), ("table", shown)]
    if not finished.empty:
        blocks += [("h2", f"Which differences exceed the seed spread ({HEADLINE})"), ("list", comparisons(finished, order)), ("p", COMPARISON_NOTE)]
        histories = curves(client, finished)
        plot_curves(histories, finished, order, folder / "curves.png")
        plot_headline(finished, order, keys, folder / "headline.png")
        blocks += [("h2", "Per-step error"), ("image", "curves.png", "per-step error curves"), ("p", CURVES_NOTE)]
        blocks += [("h2", f"{HEADLINE} against {' and '.join(keys) or 'configuration'}"), ("image", "headline.png", HEADLINE), ("p", HEADLINE_NOTE)]
        blocks += [("h2", "Closed loop, step by step (rollout mse_h)"), ("p", CLOSED_LOOP_NOTE), ("table", closed_loop_table(histories, finished, order))]
    blocks += [("h2", "Deviations from the papers"), ("p", DEVIATIONS_NOTE), deviations(runs)]
    blocks += [("h2", "Failed runs"), failures(failed, settings, keys)]
    return blocks, table


RESULTS_NOTE = (
    "Mean ± half-width of the 95% confidence interval over seeds (t-distribution, n − 1 degrees of freedom; "
    "n = seeds that finished). Lower is better for MSE, higher for PSNR and SSIM; per-pixel means over t ≥ 1. "
    "The copy-last row is `baseline/copylast_mse` (x̂_t = x_{t−1} on the same test batches), one value per seed; "
    "beside a subset's `test/mse_<subset>` (frames a push made, a pixel wrapped), copy-last on the same frames."
)
COMPARISON_NOTE = "p-values are not corrected for multiple comparisons; with few seeds the test has little power."
CURVES_NOTE = (
    "Mean over seeds with its 95% confidence band. Left: one-step error `test/mse_t` at each frame t "
    "(copy-last dashed). Right: closed-loop error `rollout/mse_h` at the h-th step after the context (h = 1 is one step ahead from true frames)."
)
HEADLINE_NOTE = "Grey dots: single seeds. Bars: mean and 95% confidence interval. Dashed: copy-last."
CLOSED_LOOP_NOTE = (
    "After `eval.context` true frames each model predicts on its own output; h = 1 is still a one-step prediction from "
    "true frames, h ≥ 2 are closed loop (`rollout/mse_closed` in the results table is their mean). The PredNet family "
    "(prednet, afa, concat) is scored in both ways of feeding its predictions back: `lotter` (coxlab/prednet: x̂_{t−1} "
    "is treated as the actual x_t) and `zero_error` (x̂_t is, so the layer-0 error is zero); its `rollout/` metrics are "
    "the one its `eval.closed_loop` names. ConvLSTM has one closed loop (x̂_{t−1} stands in for its input x_{t−1}), "
    "copy-last repeats the last true frame. Mean ± 95% CI half-width over seeds."
)
DEVIATIONS_NOTE = (
    "Where each model departs from its paper, and each world from the data it stands in for, as logged with every run "
    "(params `deviation.N`, `deviation.data.N`)."
)


def overview(selection: Selection, runs: pd.DataFrame, finished: pd.DataFrame, failed: pd.DataFrame) -> list[str]:
    from bench.tracking import redact  # lazily: bench.tracking imports lightning

    lines = [f"Command: `{selection.command}`"] if selection.command else []
    lines += [f"Report: `{selection.rebuilt_by}`"] if selection.rebuilt_by else []
    where = f"MLflow: `mlflow ui --backend-store-uri {portable(redact(selection.uri))}`"  # a report gets committed: no credentials
    lines.append(where + (f", parent run `{selection.parent_id}`" if selection.parent_id else ""))
    lines.append(f"Runs: {len(runs)} ({len(finished)} finished, {len(failed)} failed or unfinished)")
    lines.append(f"Code: {code_state(runs)[1]}")
    threads = sorted(set(column(runs, "tags.torch_threads")) - {""}, key=int)
    if threads:
        lines.append(f"Torch threads per run: {', '.join(threads)} (another count sums in another order: results differ in the 4th digit)")
    checkpoints = column(finished, "tags.evaluated_checkpoint")
    best = int(checkpoints.str.startswith("best.ckpt").sum())
    lines.append(f"Evaluated: the checkpoint with the lowest val/loss (`best.ckpt`) in {best} of {len(finished)} finished runs (tag `evaluated_checkpoint`; copy-last has none)")
    modes = sorted(set(column(finished, "params.eval.closed_loop")) - {""})
    if modes:
        lines.append(f"Closed loop (`eval.closed_loop`, the PredNet family's `rollout/`): {', '.join(modes)}")
    lines.append(f"Written: {time.strftime('%Y-%m-%d %H:%M')}")
    return lines


def code_state(runs: pd.DataFrame) -> tuple[bool, str]:
    """(whether all runs come from one clean commit, that in words for the report's header)."""
    shas = sorted(set(column(runs, "tags.git_sha")))
    if shas == [""] or not shas:
        return False, "**unknown** (the runs carry no git_sha)"
    listed = "`, `".join(sha or "unknown" for sha in shas)
    if len(shas) > 1:
        return False, f"**MIXED**: the runs come from {len(shas)} code versions (`{listed}`)"
    if shas[0].endswith("-dirty") or shas[0] == "unknown":
        return False, f"**DIRTY**: `{listed}` had uncommitted changes to code or config"
    return True, f"one clean commit, `{shas[0]}`, for all {len(runs)} runs"


def portable(uri: str) -> str:
    """A SQLite URI relative to the working directory where the database lies under it, so that a
    committed report names no machine's folders; other URIs as they are."""
    if not uri.startswith("sqlite:///"):
        return uri
    path = Path(uri.removeprefix("sqlite:///")).expanduser().resolve()
    return f"sqlite:///{path.relative_to(Path.cwd())}" if path.is_relative_to(Path.cwd()) else uri


def swept_values(settings: pd.DataFrame, runs: pd.DataFrame, keys: list[str]) -> list[tuple[str, list]]:
    """Each swept setting and the seed with their values, in natural order."""
    columns = [(key, settings[key]) for key in keys] + [("seed", column(runs, "params.seed"))]
    return [(key, pd.Series(column.unique()).sort_values(key=natural).tolist()) for key, column in columns]


def fixed(settings: pd.DataFrame, keys: list[str]) -> list:
    """Settings shared by all runs (folded away: there are many), and a word on those that follow the model."""
    constant = [key for key in settings if settings[key].nunique() == 1 and settings[key].iloc[0] != ""]
    table = pd.DataFrame({"setting": constant, "value": [settings[key].iloc[0] for key in constant]})
    blocks: list = [("p", "Every run had these settings (besides the seed and the keys that never change a result, such as `tracking.*`)."), ("details", f"{len(constant)} settings", table)]
    following = [key for key in settings if key not in constant and key not in keys]
    if following:
        blocks.append(("p", f"{len(following)} settings differ only with the model or data (e.g. `{following[0]}`); each run's `config.yaml` artifact holds them."))
    return blocks


def results(runs: pd.DataFrame, settings: pd.DataFrame, keys: list[str], order: list[str]) -> tuple[pd.DataFrame, pd.DataFrame]:
    """The results table twice: numeric (results.csv) and as text for the report; copy-last last."""
    finished = runs[runs.status == "FINISHED"]
    # A world's step subsets (test/mse_wrap, test/mse_contact) follow test/mse, with copy-last's on the same frames.
    subsets = sorted(name.removeprefix("metrics.") for name in runs.columns if name.startswith("metrics.test/mse_") and name != "metrics.test/mse_t")
    metrics = [TABLE_METRICS[0], *subsets, *TABLE_METRICS[1:]]
    numeric, shown = [], []
    for label in order:
        mine = runs.configuration == label
        done = finished[finished.configuration == label]
        setting = {key: settings.loc[mine, key].iloc[0] for key in keys}
        failed = int(mine.sum()) - len(done)
        row = {"configuration": label, **setting, "n": len(done), "failed": failed}
        ordered = runs[mine].sort_values("params.seed", key=natural)  # which runs, from which code
        row |= {"git_sha": " ".join(sorted(set(column(ordered, "tags.git_sha")))), "config_hash": " ".join(column(ordered, "tags.config_hash")), "run_id": " ".join(ordered.run_id)}
        text = {**(setting or {"configuration": label}), "n": f"{len(done)}" + (f" (+{failed} failed)" if failed else "")}
        for metric in metrics:
            mean, half, _ = mean_ci(done.get(f"metrics.{metric}", pd.Series(dtype=float)))
            row.update({f"{metric}_mean": mean, f"{metric}_ci95": half})
            text[metric] = cell(metric, mean, half)
        numeric.append(row)
        shown.append(text)
    if not finished.empty:
        row, text = {"configuration": "copy-last (reference)", "failed": 0}, {(keys or ["configuration"])[0]: "copy-last (reference)"}
        for metric in (HEADLINE, *subsets):
            mean, half, n = mean_ci(per_seed_baseline(finished, BASELINE + metric.removeprefix(HEADLINE)))
            row.update({f"{metric}_mean": mean, f"{metric}_ci95": half} | ({"n": n} if metric == HEADLINE else {}))
            text.update({metric: cell(metric, mean, half)} | ({"n": str(n)} if metric == HEADLINE else {}))
        numeric.append(row)
        shown.append(text)
    return pd.DataFrame(numeric), pd.DataFrame(shown).fillna("—")


def per_seed_baseline(runs: pd.DataFrame, metric: str = BASELINE) -> pd.Series:
    """Copy-last's error once per seed (and data): every run of a seed logs the same value."""
    if f"metrics.{metric}" not in runs:  # runs from before the harness logged it
        return pd.Series(dtype=float)
    return runs.groupby([column(runs, "tags.data"), runs["params.seed"]])[f"metrics.{metric}"].mean()


def comparisons(finished: pd.DataFrame, order: list[str]) -> list[str]:
    """Plain sentences: each configuration against the best one and against copy-last."""
    values = {label: finished.loc[finished.configuration == label, f"metrics.{HEADLINE}"].dropna() for label in order}
    values = {label: series for label, series in values.items() if len(series)}
    if not values:
        return [f"No finished run logged {HEADLINE}."]
    best = min(values, key=lambda label: values[label].mean())
    mean, half, n = mean_ci(values[best])
    interval = "" if math.isnan(half) else f", 95% CI {mean - half:.4g} to {mean + half:.4g}"
    lines = [f"Lowest {HEADLINE}: **{best}**, {mean:.4g}{interval}, n = {n}."]
    for label, series in values.items():
        if label != best:
            difference = series.mean() - mean
            lines.append(f"`{label}` vs `{best}`: {difference:+.3g} ({difference / mean:+.0%}); {verdict(series, values[best])}.")
    for label, series in values.items():
        runs = finished[finished.configuration == label]
        baseline = per_seed_baseline(runs)
        difference = series.mean() - baseline.mean()
        side = "below" if difference < 0 else "above" if difference > 0 else "equal"
        lines.append(f"`{label}` vs copy-last: {difference:+.3g} ({side}); {verdict(series, baseline)}.")
    return lines


def closed_loop_table(histories: pd.DataFrame, finished: pd.DataFrame, order: list[str]) -> pd.DataFrame:
    """One row per configuration and closed loop: rollout mse_h at each h, mean ± CI over seeds."""
    rows = []
    for label in order:
        ids = finished.run_id[finished.configuration == label]
        mine = histories[histories.run_id.isin(ids)]
        modes = {mode: key for mode, key in MODE_CURVES.items() if (mine.key == key).any()} or {"its own": "rollout/mse_h"}
        for mode, key in modes.items():
            points = mine[mine.key == key].pivot_table(index="step", columns="run_id", values="value")
            row = {"configuration": label, "closed loop": mode}
            for h, values in points.iterrows():
                row[f"h={h}"] = cell(key, *mean_ci(values)[:2])
            rows.append(row)
    return pd.DataFrame(rows).fillna("—")


def deviations(runs: pd.DataFrame):
    """Each model's logged deviations (params deviation.N), once per model; then each world's
    (params deviation.data.N), once per world."""
    lines = []
    for tag, pattern in (("model", r"params\.deviation\.\d+"), ("data", r"params\.deviation\.data\.\d+")):
        keys = sorted((key for key in runs if re.fullmatch(pattern, key)), key=lambda key: int(key.rsplit(".", 1)[-1]))
        names = column(runs, f"tags.{tag}")
        for name in sorted(names.unique()):
            notes = [note for key in keys for note in runs.loc[names == name, key].dropna().unique() if note]
            lines += [f"`{name}`: {note}" if tag == "model" else f"`data={name}`: {note}" for note in notes]
    return ("list", lines) if lines else ("p", "None logged (copy-last has nothing to deviate from; runs older than this report's code logged none).")


def failures(failed: pd.DataFrame, settings: pd.DataFrame, keys: list[str]):
    if failed.empty:
        return ("p", "None.")
    table = settings.loc[failed.index, keys].copy() if keys else pd.DataFrame(index=failed.index)
    table["seed"] = column(failed, "params.seed")
    table["status"] = failed.status
    table["run"] = failed.run_name + " (" + failed.run_id.str[:8] + ")"
    table["error"] = column(failed, "tags.error").replace("", "(no error recorded)")
    return ("table", table.reset_index(drop=True))


# --- curves and plots -------------------------------------------------------------------------


def curves(client, finished: pd.DataFrame) -> pd.DataFrame:
    """Every per-step curve of the finished runs, one row a point: run_id, key, step, value."""
    rows = [
        (run_id, key, point.step, point.value)
        for run_id in finished.run_id
        for key in (*CURVES, BASELINE_CURVE, *MODE_CURVES.values())
        for point in client.get_metric_history(run_id, key)
    ]
    return pd.DataFrame(rows, columns=["run_id", "key", "step", "value"])


def pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def yscale(values: pd.Series) -> str:
    """A log axis where the values span more than a factor of 10 (convlstm next to copy-last), else linear."""
    return "log" if values.min() > 0 and values.max() > 10 * values.min() else "linear"


def band(axis, table: pd.DataFrame, label: str, **style) -> None:
    """Mean of a steps x runs table with its 95% confidence band."""
    stats = pd.DataFrame([mean_ci(row) for _, row in table.iterrows()], index=table.index, columns=["mean", "half", "n"])
    line = axis.plot(stats.index, stats["mean"], marker="o", markersize=3, label=label, **style)[0]
    axis.fill_between(stats.index, stats["mean"] - stats["half"].fillna(0), stats["mean"] + stats["half"].fillna(0), color=line.get_color(), alpha=0.2)


def plot_curves(histories: pd.DataFrame, finished: pd.DataFrame, order: list[str], path: Path) -> None:
    plt = pyplot()
    figure, axes = plt.subplots(1, len(CURVES), figsize=(11, 4), squeeze=False)
    for axis, (key, xlabel) in zip(axes[0], CURVES.items()):
        for label in order:
            ids = finished.run_id[finished.configuration == label]
            points = histories[(histories.key == key) & histories.run_id.isin(ids)]
            if not points.empty:
                band(axis, points.pivot_table(index="step", columns="run_id", values="value"), label)
        if key == "test/mse_t":
            baseline = histories[histories.key == BASELINE_CURVE].groupby("step")["value"].mean()
            axis.plot(baseline.index, baseline.values, "k--", label="copy-last")
        axis.set(xlabel=xlabel, ylabel="MSE", title=key, yscale=yscale(histories.value[histories.key.isin([key, BASELINE_CURVE])]))
        axis.legend(fontsize=7)
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)


def plot_headline(finished: pd.DataFrame, order: list[str], keys: list[str], path: Path) -> None:
    plt = pyplot()
    order = [label for label in order if (finished.configuration == label).any()]  # failed ones have nothing to show
    figure, axis = plt.subplots(figsize=(max(4.5, 0.9 * len(order) + 2.5), 3.8))
    for x, label in enumerate(order):
        values = finished.loc[finished.configuration == label, f"metrics.{HEADLINE}"].dropna()
        mean, half, _ = mean_ci(values)
        axis.scatter([x] * len(values), values, color="0.6", s=14, zorder=2)
        axis.errorbar(x, mean, yerr=None if math.isnan(half) else half, fmt="o", color="C0", capsize=5, zorder=3)
    axis.axhline(per_seed_baseline(finished).mean(), color="k", linestyle="--", label="copy-last")
    ticks = [label.split("=", 1)[-1] for label in order] if len(keys) == 1 else order
    axis.set_xticks(range(len(order)), ticks, rotation=0 if max(map(len, ticks)) < 10 else 30, ha="center" if max(map(len, ticks)) < 10 else "right")
    shown = pd.concat([finished[f"metrics.{HEADLINE}"], per_seed_baseline(finished)])
    axis.set(xlabel=", ".join(keys) or "configuration", ylabel=HEADLINE, title=f"{HEADLINE} (mean, 95% CI)", yscale=yscale(shown.dropna()))
    axis.legend(fontsize=8)
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)


if __name__ == "__main__":
    sys.exit(main())
