"""`python -m bench.report SWEEP_OR_EXPERIMENT`: the ablation report of a sweep, from MLflow alone.

A report is a folder `reports/NAME/`: `report.md` (reads on GitHub), `report.html` (one
self-contained file, images inline), `results.csv` (one row per run), `summary.csv` (one row per
configuration), `contrasts.csv` (the paired contrasts) and PNG plots. For a sweep it is also
logged as artifacts (`report/`) of the sweep's parent run. A sweep writes its report when it ends
(bench.sweep); this module rebuilds one on demand.

NAME is a sweep id (printed when the sweep starts), a preset name (its latest sweep) or an MLflow
experiment name (all runs in it). Everything comes from MLflow: the runs' params, tags and last
metric values, and `get_metric_history` for the curves; never from a training's memory.

The verdicts are contrasts paired by seed (bench.stats): those the preset declares under
`report.contrasts` (recorded on the sweep's parent run), else every configuration against
copy-last and every pair of configurations.

Module-level imports stay light (no torch, no mlflow) so that importing this is cheap.
"""

from __future__ import annotations

import argparse
import os
import re
import sys
import time
from pathlib import Path

import pandas as pd

from bench import report_plots
from bench.render import to_html, to_markdown
from bench.report_tables import MODE_CURVES, closed_loop_table, counted, per_run, per_seed_baseline, results
from bench.selection import Selection, column, labels, natural, seeded_keys, select_runs, settings_of, swept_keys
from bench.verdicts import HEADLINE, contrast_lines, contrast_table, contrasts, expand, not_converged, rank_line, stopping, success_contrasts, success_lines, trained, unscored



def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.report", description="Write the ablation report of a sweep from MLflow.")
    parser.add_argument("target", help="sweep id, preset name (its latest sweep) or MLflow experiment name (all its runs)")
    parser.add_argument("--tracking-uri", default=os.environ.get("MLFLOW_TRACKING_URI", "sqlite:///mlflow.db"), help="default: %(default)s")
    parser.add_argument("--out", default="reports", help="folder that gets the report's folder (default: %(default)s)")
    parser.add_argument("--require-clean", action="store_true", help="refuse unless every run comes from one commit with no uncommitted code or config (how the committed reports are made)")
    parser.add_argument("--require-converged", action="store_true", help="refuse if a trained run ended on its budget (or time limit) still improving")
    parser.add_argument("--contrast", action="append", metavar="'A / B'", help="a contrast to score instead of the declared ones (repeatable; e.g. 'afa / prednet', '* / copy-last')")
    args = parser.parse_args(argv)
    database = args.tracking_uri.removeprefix("sqlite:///")
    if args.tracking_uri.startswith("sqlite:///") and not Path(database).is_file():  # MLflow would create an empty one
        print(f"error: --tracking-uri={args.tracking_uri}: no MLflow database at {Path(database).resolve()}", file=sys.stderr)
        return 2
    try:
        folder = write_report(args.tracking_uri, args.target, args.out, args.require_clean, args.require_converged, args.contrast)
    except LookupError as error:
        print(f"error: {error.args[0]}", file=sys.stderr)
        return 2
    print(f"report: {folder / 'report.md'} (also report.html, results.csv, summary.csv, contrasts.csv)")
    return 0


def write_report(
    uri: str, target: str, reports_dir: str | Path = "reports", require_clean: bool = False, require_converged: bool = False, contrasts: list[str] | None = None
) -> Path:
    """Write the report of `target` to reports_dir/target/ (and to its parent run); returns the folder.
    With `require_clean`, raise LookupError unless all runs come from one clean commit; with
    `require_converged`, unless every trained run stopped on a plateau."""
    from mlflow.tracking import MlflowClient

    client = MlflowClient(tracking_uri=uri)
    selection = select_runs(client, uri, target)
    selection.contrasts = contrasts or selection.contrasts
    clean, code = code_state(selection.runs)
    if require_clean and not clean:
        raise LookupError(f"{target}: not a reference report: {code}; rerun the runs from one clean commit (git stash or commit first), or leave out --require-clean")
    histories = curves(client, selection.runs[selection.runs.status == "FINISHED"])
    selection.runs["stopping"] = stopping(selection.runs, histories)
    unconverged = not_converged(selection.runs)
    if require_converged and len(unconverged):
        raise LookupError(
            f"{target}: not a reference report: {len(unconverged)} trained runs ended still improving ({', '.join(unconverged)}); "
            "raise their budget (trainer.max_epochs) so that early stopping ends them, or leave out --require-converged"
        )
    from bench.tracking import redact  # lazily: bench.tracking imports lightning

    flags = (" --require-clean" if require_clean else "") + (" --require-converged" if require_converged else "")
    flags += "".join(f" --contrast '{spec}'" for spec in contrasts or [])
    selection.rebuilt_by = f"python -m bench.report {target} --tracking-uri {portable(redact(uri))}" + flags
    folder = Path(reports_dir) / re.sub(r"[^\w.-]", "_", target)
    folder.mkdir(parents=True, exist_ok=True)
    blocks, tables = build(selection, histories, folder)
    for name, table in tables.items():
        table.to_csv(folder / f"{name}.csv", index=False)
    (folder / "report.md").write_text(to_markdown(blocks))
    (folder / "report.html").write_text(to_html(blocks, folder, title=f"Report: {selection.name}"))
    if selection.parent_id:
        client.log_artifacts(selection.parent_id, str(folder), artifact_path="report")
    return folder


# --- the report -------------------------------------------------------------------------------


def build(selection: Selection, histories: pd.DataFrame, folder: Path) -> tuple[list, dict[str, pd.DataFrame]]:
    """The report's blocks (see to_markdown) and its tables by file name; writes the plots into `folder`."""
    runs = selection.runs
    if runs.empty:
        raise LookupError(f"{selection.name!r} has no runs")
    settings = settings_of(runs)
    keys = swept_keys(settings)
    label, order = labels(settings, keys)
    runs = runs.assign(configuration=label, tags_model=column(runs, "tags.model"), tags_data=column(runs, "tags.data"))
    runs["counted"] = counted(runs)
    finished = runs[runs.counted]
    failed = runs[runs.status != "FINISHED"]
    summary, shown = results(runs, settings, keys, order)
    pairs, unmatched = expand(selection.contrasts, order, finished)
    scored, successes = contrasts(finished, pairs), success_contrasts(finished, pairs)

    blocks: list = [("h1", f"Report: {selection.name}"), ("list", overview(selection, runs, finished, failed))]
    swept = [f"`{key}`: {', '.join(map(str, values))}" for key, values in swept_values(settings, runs, keys)] + following_seed(runs)
    blocks += [("h2", "What was swept"), ("list", swept)]
    blocks += [("h2", "What was fixed"), *fixed(settings, keys)]
    blocks += [("h2", "Results"), ("p", RESULTS_NOTE), ("table", shown)]
    if not finished.empty:
        family = "declared by the preset (`report.contrasts`)" if selection.contrasts else "every configuration against copy-last, then every pair (no contrasts declared)"
        blocks += [("h2", "Contrasts, paired by seed"), ("p", f"The contrasts {family}. " + CONTRASTS_NOTE)]
        blocks += [("list", (contrast_lines(scored) or ["No contrast had a seed in common."]) + unscored(finished, pairs, scored))]
        blocks += [("list", [f"`{spec}` matched no configuration" for spec in unmatched])] if unmatched else []
        blocks += [("table", contrast_table(scored))] if len(scored) else []
        ranked = rank_line(summary)
        if len(successes) or ranked:
            blocks += [("h2", "Control: goals reached (bench.control)"), ("p", SUCCESS_NOTE), ("list", [*([ranked] if ranked else []), *success_lines(successes)])]
        report_plots.plot_curves(histories, finished, order, folder / "curves.png")
        report_plots.plot_headline(finished, order, keys, HEADLINE, per_seed_baseline(finished), folder / "headline.png")
        if report_plots.plot_learning(histories, finished, order, folder / "learning.png"):
            blocks += [("h2", "Learning curves"), ("image", "learning.png", "validation loss and MSE against the training step"), ("p", LEARNING_NOTE)]
        blocks += [("h2", "Per-step error"), ("image", "curves.png", "per-step error curves"), ("p", CURVES_NOTE)]
        blocks += [("h2", f"{HEADLINE} against {' and '.join(keys) or 'configuration'}"), ("image", "headline.png", HEADLINE), ("p", HEADLINE_NOTE)]
        blocks += [("h2", "Closed loop, step by step (rollout mse_h)"), ("p", CLOSED_LOOP_NOTE), ("table", closed_loop_table(histories, finished, order))]
    blocks += [("h2", "Deviations from the papers"), ("p", DEVIATIONS_NOTE), deviations(runs)]
    blocks += [("h2", "Failed runs"), failures(failed, settings, keys)]
    return blocks, {"results": per_run(runs, keys), "summary": summary, "contrasts": scored, **({"control_contrasts": successes} if len(successes) else {})}


RESULTS_NOTE = (
    "Errors (MSE, MAE, rollout, cf/mse, cf/sensitivity): geometric mean over seeds with its 95% confidence interval "
    "(t interval of the mean log error, so it never goes below zero); where a value is 0 (an action-blind model's "
    "cf/sensitivity), the arithmetic mean with its t interval, cut at 0 (printed as a range). Shares (control/*): the "
    "arithmetic mean, its interval cut at 0 and 1. PSNR and SSIM: mean ± 95% half-width. "
    "n = seeds that finished (each counts its newest finished run); `at budget` counts runs that ended on their step or epoch budget still improving. "
    "Lower is better for MSE, higher for PSNR and SSIM; per-pixel means over t ≥ 1. The copy-last row is "
    "`baseline/copylast_mse` (x̂_t = x_{t−1} on the same test batches), one value per seed, one row per world; beside a subset's "
    "`test/mse_<subset>`, copy-last on the same frames."
)
CONTRASTS_NOTE = (
    "The runs of one seed share their data (every world draws it from `seed`), so each contrast A / B is scored seed by "
    "seed: the ratio is the geometric mean of A's metric over B's on the same seed, with its 95% CI; p is the paired "
    "t-test on the log-ratios, beside the exact sign-flip (permutation) test of the same (its smallest possible value is "
    "2/2^n: 0.0625 at n = 5); Holm p is the t-test's p adjusted by Holm's step-down method over the family of contrasts "
    "of that metric (where every seed has the same ratio, the t-test has no spread: p is then the exact p). "
    "A verdict says lower or higher only where Holm p < 0.05; `A lower` counts the seeds where A's "
    "error is below B's. Against copy-last, test/mse uses each run's own `baseline/copylast_mse`; the other metrics "
    "use the copylast runs of the same seeds, where the sweep has them."
)
LEARNING_NOTE = (
    "Validation loss (the training objective, on its own scale per model) and one-step validation MSE at every "
    "validation: the mean over the seeds still training at that step, shaded from the lowest to the highest seed; x marks "
    "the last validation of each run (early stopping on a plateau of val/loss, or the budget)."
)
CURVES_NOTE = (
    "Geometric mean over seeds with its 95% confidence band. Left: one-step error `test/mse_t` at each frame t "
    "(copy-last dashed). Right: closed-loop error `rollout/mse_h` at the h-th step after the context (h = 1 is one step ahead from true frames)."
)
SUCCESS_NOTE = (
    "control/success (bench.control) is a share of episodes, where 0 and 1 are ordinary values, so its contrasts are the mean "
    "paired difference A - B over seeds with its 95% t interval, the paired t-test's p adjusted by Holm over these contrasts, "
    "and the exact sign-flip p (at least 2/2^n: 0.25 at 3 seeds; where every seed has the same gap, p is the exact p)."
)
HEADLINE_NOTE = "Grey dots: single seeds. Bars: geometric mean and its 95% confidence interval. Dashed: copy-last (dotted: a second world's)."
CLOSED_LOOP_NOTE = (
    "After `eval.context` true frames each model predicts on its own output; h = 1 is still a one-step prediction from "
    "true frames, h ≥ 2 are closed loop (`rollout/mse_closed` in the results table is their mean). The PredNet family "
    "(prednet, afa, concat) is scored in both ways of feeding its predictions back: `lotter` (coxlab/prednet: x̂_{t−1} "
    "is treated as the actual x_t) and `zero_error` (x̂_t is, so the layer-0 error is zero); its `rollout/` metrics are "
    "the one its `eval.closed_loop` names. ConvLSTM has one closed loop (x̂_{t−1} stands in for its input x_{t−1}), "
    "copy-last repeats the last true frame. Geometric mean and 95% CI over seeds."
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
    lines.append(f"Runs: {len(runs)} ({int((runs.status == 'FINISHED').sum())} finished, {len(failed)} failed or unfinished)")
    older = int(((runs.status == "FINISHED") & ~runs.counted).sum())
    if older:
        lines.append(f"Left out: {older} older finished runs of a configuration's seed (each configuration and seed counts its newest run; results.csv marks them `counted` false)")
    if selection.evaluations:
        lines.append(f"Left out: {selection.evaluations} re-evaluations of trained models (`bench.evaluate`, tag `evaluates_run`): not seeds of their own")
    if selection.controls:
        lines.append(f"Control: {selection.controls} of the runs' models planned (`bench.control`, tag `controls_run`): `control/success` is the share of "
                     "its episodes that reached the goal, beside random actions and the world's simulator as the model on the same episodes")
    lines.append(f"Code: {code_state(runs)[1]}")
    trained_runs = runs[trained(runs)]
    if len(trained_runs):
        reasons = trained_runs.stopping.str.split(" ").str[0].value_counts()
        counts = [f"{reasons.get('plateau', 0)} stopped on a plateau of val/loss", f"{reasons.get('budget', 0)} hit their budget still improving"]
        counts += [f"{reasons['max_time']} hit their time limit"] if "max_time" in reasons else []
        judged = int(trained_runs.stopping.str.endswith("(judged)").sum())
        judged_text = f" ({judged} judged from their logged val/loss: made before runs were tagged)" if judged else ""
        lines.append(f"Convergence: of {len(trained_runs)} trained runs, {', '.join(counts)}{judged_text}")
    threads = sorted({count for used in column(runs, "tags.torch_threads") for count in used.split(",")} - {""}, key=int)  # "2,1": it changed (bench.cores)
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
    """(whether all runs come from one clean commit, that in words for the report's header). The
    bench.control runs whose control/* metrics a run carries (tag `controls_run`) count too: their
    code made those numbers."""
    controls = column(runs, "control_git_sha")
    shas = sorted(set(column(runs, "tags.git_sha")) | set(controls[controls != ""]))
    if shas == [""] or not shas:
        return False, "**unknown** (the runs carry no git_sha)"
    listed = "`, `".join(sha or "unknown" for sha in shas)
    if len(shas) > 1:
        return False, f"**MIXED**: the runs{' and their control runs' if (controls != '').any() else ''} come from {len(shas)} code versions (`{listed}`)"
    if shas[0].endswith("-dirty") or shas[0] == "unknown":
        return False, f"**DIRTY**: `{listed}` had uncommitted changes to code or config"
    planned = int((controls != "").sum())
    return True, f"one clean commit, `{shas[0]}`, for all {len(runs)} runs" + (f" and the {planned} control runs of their models" if planned else "")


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


def following_seed(runs: pd.DataFrame) -> list[str]:
    """A line for each param that follows the seed with values of its own (data.root of one export
    per seed; data.seed, the seed itself, goes unsaid)."""
    lines = []
    for key in seeded_keys(runs):
        values = column(runs, f"params.{key}")
        values = values[values != ""]  # the runs of another world may not have the key
        if (values != column(runs, "params.seed")[values.index]).any():
            lines.append(f"`{key}` follows the seed: {', '.join(sorted(values.unique(), key=str))}")
    return lines


def fixed(settings: pd.DataFrame, keys: list[str]) -> list:
    """Settings shared by all runs (folded away: there are many), and a word on those that follow the model."""
    constant = [key for key in settings if settings[key].nunique() == 1 and settings[key].iloc[0] != ""]
    table = pd.DataFrame({"setting": constant, "value": [settings[key].iloc[0] for key in constant]})
    blocks: list = [("p", "Every run had these settings (besides the seed and the keys that never change a result, such as `tracking.*`)."), ("details", f"{len(constant)} settings", table)]
    following = [key for key in settings if key not in constant and key not in keys]
    if following:
        blocks.append(("p", f"{len(following)} settings differ only with the model or data (e.g. `{following[0]}`); each run's `config.yaml` artifact holds them."))
    return blocks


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


def curves(client, finished: pd.DataFrame) -> pd.DataFrame:
    """Every curve of the finished runs (per-step errors, closed loops, validation), one row a
    point: run_id, key, step, value. A step logged twice keeps its later value: a run killed
    between logging an epoch and writing last.ckpt trains and validates that epoch again when it
    resumes, and its val/loss counted twice would look like a validation without improvement."""
    keys = (*report_plots.CURVES, report_plots.BASELINE_CURVE, *MODE_CURVES.values(), *report_plots.LEARNING)
    rows = [(run_id, key, point.step, point.timestamp, point.value) for run_id in finished.run_id for key in keys for point in client.get_metric_history(run_id, key)]
    points = pd.DataFrame(rows, columns=["run_id", "key", "step", "timestamp", "value"]).sort_values("timestamp", kind="stable")
    return points.drop_duplicates(["run_id", "key", "step"], keep="last").drop(columns="timestamp").reset_index(drop=True)


if __name__ == "__main__":
    sys.exit(main())
