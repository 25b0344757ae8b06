"""`python -m bench.report SWEEP_OR_EXPERIMENT`: the ablation report of a sweep, from MLflow alone.

A report is a folder `reports/NAME/`: `report.md` (reads on GitHub), `report.html` (one
self-contained file, images inline), `results.csv` (one row per run), `summary.csv` (one row per
configuration), `contrasts.csv` (the paired contrasts) and PNG plots. For a sweep it is also
logged as artifacts (`report/`) of the sweep's parent run. A sweep writes its report when it ends
(bench.sweep); this module rebuilds one on demand (`python -m bench.report`, report/__main__.py).

NAME is a sweep id (printed when the sweep starts), a preset name (its latest sweep) or an MLflow
experiment name (all runs in it). Everything comes from MLflow: the runs' params, tags and last
metric values, `get_metric_history` for the curves and the control runs' episodes; never from a
training's memory. The report keeps those inputs beside it (report/files.py), and `--from DIR ...`
writes it again from them alone, merging the parts of one study.

The verdicts are contrasts paired by seed (report/verdicts.py, report/stats.py): those the preset declares under
`report.contrasts` (recorded on the sweep's parent run), else every configuration against
copy-last and every pair of configurations.

Module-level imports stay light (no torch, no mlflow) so that importing this is cheap.
"""

from __future__ import annotations

import argparse
import os
import re
import sys
from dataclasses import replace
from pathlib import Path

import pandas as pd

from bench.report import files, plots as report_plots
from bench.report.render import to_html, to_markdown
from bench.report.sections import (
    AGAINST_NOTE, CLOSED_LOOP_NOTE, CURVES_NOTE, DEVIATIONS_NOTE, HEADLINE_NOTE, LEARNING_NOTE, RESULTS_NOTE, SUCCESS_NOTE,
    code_state, contrasts_note, deviations, failures, fixed, following_seed, overview, portable, swept_values,
)  # fmt: skip
from bench.report.tables import MODE_CURVES, against_table, closed_loop_table, contrast_table, counted, per_run, per_seed_baseline, results
from bench.report.verdicts import (
    HEADLINE, against, against_lines, blind_planners, contrast_lines, contrasts, expand, not_converged, rank_line, stopping, success_contrasts, success_lines,
    unscored,
)  # fmt: skip
from bench.tracking.selection import EPISODE_FIELDS, EPISODES_ARTIFACT, Selection, column, labels, select_runs, settings_of, swept_keys


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.report", description="Write the ablation report of a sweep from MLflow, or again from a report's own files.")
    parser.add_argument("target", nargs="?", help="sweep id, preset name (its latest sweep) or MLflow experiment name (all its runs); with --from, the merged report's name")
    parser.add_argument("--from", dest="parts", nargs="+", metavar="DIR", help="rebuild from these reports' own files (runs.csv, curves.csv, ...) instead of MLflow; several: the parts of one study, merged")
    parser.add_argument("--tracking-uri", default=os.environ.get("MLFLOW_TRACKING_URI", "sqlite:///mlflow.db"), help="default: %(default)s")
    parser.add_argument("--out", default="reports", help="folder that gets the report's folder (default: %(default)s)")
    parser.add_argument("--require-clean", action="store_true", help="refuse unless every run comes from one commit with no uncommitted code or config (how the committed reports are made)")
    parser.add_argument("--require-converged", action="store_true", help="refuse if a trained run ended on its budget (or time limit) still improving")
    parser.add_argument("--contrast", action="append", metavar="'A / B'", help="a contrast to score instead of the declared ones (repeatable; e.g. 'afa / prednet', '* / copy-last')")
    parser.add_argument("--against", metavar="DIR", help="set each contrast beside the same contrast of the report in DIR (the same study under another stopping rule)")
    parser.add_argument("--plan", action="append", metavar="K=V", help="show the control runs of this plan (repeatable, e.g. split=val); default: the plan of most of the runs' control runs")
    args = parser.parse_args(argv)
    try:
        if args.parts:
            if args.plan:
                raise LookupError("--plan chooses among the control runs in MLflow: a report's own files hold one plan's (rebuild from MLflow to choose another)")
            folder = rebuild(args.parts, args.target, args.out, args.require_clean, args.require_converged, args.contrast, args.against)
        else:
            if not args.target:
                raise LookupError("name a sweep id, preset or experiment, or give --from DIR")
            database = args.tracking_uri.removeprefix("sqlite:///")
            if args.tracking_uri.startswith("sqlite:///") and not Path(database).is_file():  # MLflow would create an empty one
                raise LookupError(f"--tracking-uri={args.tracking_uri}: no MLflow database at {Path(database).resolve()}")
            folder = write_report(args.tracking_uri, args.target, args.out, args.require_clean, args.require_converged, args.contrast, args.plan, args.against)
    except LookupError as error:
        print(f"error: {error.args[0]}", file=sys.stderr)
        return 2
    print(f"report: {folder / 'report.md'} (also report.html, results.csv, summary.csv, contrasts.csv)")
    return 0


def write_report(
    uri: str, target: str, reports_dir: str | Path = "reports", require_clean: bool = False, require_converged: bool = False,
    contrasts: list[str] | None = None, plan: list[str] | None = None, against: str | None = None,
) -> Path:
    """Write the report of `target` to reports_dir/target/ (and to its parent run); returns the folder.
    With `require_clean`, raise LookupError unless all runs come from one clean commit; with
    `require_converged`, unless every trained run stopped on a plateau; `plan` (plan.K=V or K=V)
    chooses the control runs shown; `against` (a report's folder) sets each contrast beside its own."""
    from mlflow.tracking import MlflowClient

    from bench.config.identity import redact  # lazily: it imports lightning

    client = MlflowClient(tracking_uri=uri)
    plan = [spec if spec.startswith("plan.") else f"plan.{spec}" for spec in plan or []]
    selection = select_runs(client, uri, target, plan)
    selection.uri = portable(redact(uri))  # a report gets committed: no credentials, no machine's folders
    histories = curves(client, selection.runs[selection.runs.status == "FINISHED"])
    flags = "".join(f" --plan {spec}" for spec in plan)
    folder = write(selection, histories, control_episodes(client, selection.runs), reports_dir, f"{target} --tracking-uri {selection.uri}", flags,
                   require_clean, require_converged, contrasts, against)  # fmt: skip
    if selection.parent_id:
        client.log_artifacts(selection.parent_id, str(folder), artifact_path="report")
    return folder


def rebuild(parts: list[str], name: str | None, reports_dir: str | Path = "reports", require_clean: bool = False, require_converged: bool = False,
            contrasts: list[str] | None = None, against: str | None = None) -> Path:  # fmt: skip
    """The report of the reports in `parts` written again from their own files (report/files.py),
    merged where there are several; returns its folder."""
    selection, histories, episodes = files.load([Path(part) for part in parts], name)
    source = f"{selection.name} --from {' '.join(parts)}" if name else f"--from {' '.join(parts)}"
    return write(selection, histories, episodes, reports_dir, source, "", require_clean, require_converged, contrasts, against)


def write(selection: Selection, histories: pd.DataFrame, episodes: pd.DataFrame, reports_dir: str | Path, source: str, flags: str,
          require_clean: bool, require_converged: bool, contrasts: list[str] | None, against: str | None = None) -> Path:  # fmt: skip
    """The report's checks, then its folder reports_dir/NAME/: tables, plots, report.md and .html, and
    the files it is computed from. `source` and `flags` make the command written in its header;
    `against` is another report's folder whose contrasts this one's are set beside."""
    target = selection.name
    clean, code = code_state(selection.runs)
    if require_clean and not clean:
        raise LookupError(f"{target}: not a reference report: {code}; rerun the runs from one clean commit (git stash or commit first), or leave out --require-clean")
    saved = selection.runs.copy()  # as read, before the report's own columns
    selection.runs["stopping"] = stopping(selection.runs, histories)
    unconverged = not_converged(selection.runs)
    if require_converged and len(unconverged):
        raise LookupError(
            f"{target}: not a reference report: {len(unconverged)} trained runs ended still improving ({', '.join(unconverged)}); "
            "raise their budget (trainer.max_epochs) so that early stopping ends them, or leave out --require-converged"
        )
    selection.contrasts = contrasts or selection.contrasts
    flags = (" --require-clean" if require_clean else "") + (" --require-converged" if require_converged else "") + flags
    flags += "".join(f" --contrast '{spec}'" for spec in contrasts or []) + (f" --against {against}" if against else "")
    other = read_contrasts(against) if against else None
    selection.rebuilt_by = f"python -m bench.report {source}" + flags
    folder = Path(reports_dir) / re.sub(r"[^\w.-]", "_", target)
    folder.mkdir(parents=True, exist_ok=True)
    blocks, tables = build(selection, histories, episodes, folder, other)
    for name, table in tables.items():
        table.to_csv(folder / f"{name}.csv", index=False)
    files.save(folder, replace(selection, runs=saved), histories, selection.uri)
    (folder / "report.md").write_text(to_markdown(blocks))
    (folder / "report.html").write_text(to_html(blocks, folder, title=f"Report: {selection.name}"))
    return folder


def read_contrasts(folder: str) -> tuple[str, pd.DataFrame]:
    """(the report's name, its contrasts.csv), for --against; LookupError if it has none."""
    path = Path(folder) / "contrasts.csv"
    if not path.is_file():
        raise LookupError(f"--against {folder}: no contrasts.csv there; name the folder of a report of the same study")
    return Path(folder).name, pd.read_csv(path)


def build(selection: Selection, histories: pd.DataFrame, episodes: pd.DataFrame, folder: Path, other: tuple[str, pd.DataFrame] | None = None) -> tuple[list, dict[str, pd.DataFrame]]:
    """The report's blocks (see to_markdown) and its tables by file name; writes the plots into
    `folder`. `other`: (name, contrasts) of another report, each contrast set beside this one's."""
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
    episodes = episodes.merge(finished[["run_id", "configuration"]], on="run_id")[["configuration", *episodes.columns]] if len(episodes) else episodes
    scored, successes = contrasts(finished, pairs), success_contrasts(finished, pairs, episodes)
    compared = against(scored, other[1]) if other is not None and len(scored) else None

    blocks: list = [("h1", f"Report: {selection.name}"), ("list", overview(selection, runs, finished, failed))]
    swept = [f"`{key}`: {', '.join(map(str, values))}" for key, values in swept_values(settings, runs, keys)] + following_seed(runs)
    blocks += [("h2", "What was swept"), ("list", swept)]
    blocks += [("h2", "What was fixed"), *fixed(settings, keys)]
    blocks += [("h2", "Results"), ("p", RESULTS_NOTE), ("table", shown)]
    if not finished.empty:
        family = "declared by the preset (`report.contrasts`)" if selection.contrasts else "every configuration against copy-last, then every pair (no contrasts declared)"
        blocks += [("h2", "Contrasts, paired by seed"), ("p", f"The contrasts {family}. " + contrasts_note(scored.n))]
        blocks += [("list", (contrast_lines(scored) or ["No contrast had a seed in common."]) + unscored(finished, pairs, scored))]
        blocks += [("list", [f"`{spec}` matched no configuration" for spec in unmatched])] if unmatched else []
        blocks += [("table", contrast_table(scored))] if len(scored) else []
        if compared is not None:
            blocks += [("h2", f"Against {other[0]}"), ("p", AGAINST_NOTE), ("list", against_lines(compared, other[0])), ("table", against_table(compared, other[0]))]
        ranked, blind = rank_line(summary), blind_planners(episodes)
        if len(successes) or ranked:
            lines = [line for line in (ranked, blind) if line] + success_lines(successes)
            blocks += [("h2", "Control: goals reached (bench.control)"), ("p", SUCCESS_NOTE), ("list", lines)]
        report_plots.plot_curves(histories, finished, order, folder / "curves.png")
        report_plots.plot_headline(finished, order, keys, HEADLINE, per_seed_baseline(finished), folder / "headline.png")
        if report_plots.plot_learning(histories, finished, order, folder / "learning.png"):
            blocks += [("h2", "Learning curves"), ("image", "learning.png", "validation loss and MSE against the training step"), ("p", LEARNING_NOTE)]
        blocks += [("h2", "Per-step error"), ("image", "curves.png", "per-step error curves"), ("p", CURVES_NOTE)]
        blocks += [("h2", f"{HEADLINE} against {' and '.join(keys) or 'configuration'}"), ("image", "headline.png", HEADLINE), ("p", HEADLINE_NOTE)]
        blocks += [("h2", "Closed loop, step by step (rollout mse_h)"), ("p", CLOSED_LOOP_NOTE), ("table", closed_loop_table(histories, finished, order))]
    blocks += [("h2", "Deviations from the papers"), ("p", DEVIATIONS_NOTE), deviations(runs)]
    blocks += [("h2", "Failed runs"), failures(failed, settings, keys)]
    tables = {"results": per_run(runs, keys), "summary": summary, "contrasts": scored} | ({"against": compared} if compared is not None else {})
    return blocks, tables | ({"control_contrasts": successes} if len(successes) else {}) | ({"control_episodes": episodes} if len(episodes) else {})


EPISODE_COLUMNS = ["seed", "run_id", "control_run_id", *EPISODE_FIELDS]


def control_episodes(client, runs: pd.DataFrame) -> pd.DataFrame:
    """Every shown control run's episodes (its EPISODES_ARTIFACT), one row per episode and planner,
    with the training run and its seed: control_episodes.csv, from which the success contrasts are
    scored. A control run made before bench.control logged its episodes has none."""
    import tempfile

    from mlflow.exceptions import MlflowException

    frames = []
    for index in runs.index[column(runs, "control_run_id") != ""]:
        run_id, control_id = runs.at[index, "run_id"], runs.at[index, "control_run_id"]
        with tempfile.TemporaryDirectory() as folder:
            try:
                table = pd.read_csv(client.download_artifacts(control_id, EPISODES_ARTIFACT, folder))
            except (MlflowException, OSError):
                continue
        frames.append(table.assign(seed=int(runs.at[index, "params.seed"]), run_id=run_id, control_run_id=control_id))
    return pd.concat(frames, ignore_index=True)[EPISODE_COLUMNS] if frames else pd.DataFrame(columns=EPISODE_COLUMNS)


def curves(client, finished: pd.DataFrame) -> pd.DataFrame:
    """Every curve of the finished runs (per-step errors, closed loops, validation), one row a
    point: run_id, key, step, value. A step logged twice keeps its later value: a run killed
    between logging an epoch and writing last.ckpt trains and validates that epoch again when it
    resumes, and its val/loss counted twice would look like a validation without improvement."""
    keys = (*report_plots.CURVES, report_plots.BASELINE_CURVE, *MODE_CURVES.values(), *report_plots.LEARNING)
    rows = [(run_id, key, point.step, point.timestamp, point.value) for run_id in finished.run_id for key in keys for point in client.get_metric_history(run_id, key)]
    points = pd.DataFrame(rows, columns=["run_id", "key", "step", "timestamp", "value"]).sort_values("timestamp", kind="stable")
    return points.drop_duplicates(["run_id", "key", "step"], keep="last").drop(columns="timestamp").reset_index(drop=True)

