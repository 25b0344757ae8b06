"""The report's words around its tables: the header (what ran, from which code, how it ended), the
settings swept and fixed, the deviations from the papers, the failed runs, and the notes under each
table."""

from __future__ import annotations

import re
import time
from pathlib import Path

import pandas as pd

from bench.report.stats import ERROR_RESOLUTION
from bench.report.verdicts import trained
from bench.tracking.selection import Selection, column, natural, seeded_keys


RESULTS_NOTE = (
    "Errors (MSE, MAE, rollout, cf/mse, cf/sensitivity): geometric mean over seeds with its 95% confidence interval "
    "(t interval of the mean log error, so it never goes below zero; cut at 1, the largest error of pixels in [0, 1]). An error below float32's resolution (2^-46 = "
    f"{ERROR_RESOLUTION:.2g}, every pixel off by float32's epsilon; a 0, as an action-blind model's cf/sensitivity) is taken at it, which makes the value an "
    "upper bound, marked ≤. Shares (control/*): the "
    "arithmetic mean, its interval cut at 0 and 1. PSNR and SSIM: mean ± 95% half-width (t interval), as a range where it is cut "
    "at the values the metric can take: PSNR (10 log10(1 / mse), data range 1) at 0 dB, SSIM at 1. "
    "n = seeds that finished (each counts its newest finished run); `at budget` counts runs that ended on their step or epoch budget still improving. "
    "Lower is better for MSE, higher for PSNR and SSIM; per-pixel means over t ≥ 1. The copy-last row is "
    "`baseline/copylast_mse` (x̂_t = x_{t−1} on the same test batches), one value per seed, one row per world; beside a subset's "
    "`test/mse_<subset>`, copy-last on the same frames."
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
    "control/success (bench.control) is the share of episodes that reached the goal. Every controlled model plays the same "
    "episodes of its seed, from the same state and with the same draws, so two models are compared episode by episode "
    "(control_episodes.csv): the difference is the mean of success A − success B over the paired episodes, its 95% interval "
    "from a hierarchical bootstrap (10,000 resamples of the seeds, then of the episodes within each), and p the exact "
    "within-episode permutation test (McNemar's exact test on the episodes only one of the two reached), adjusted by Holm "
    "over these contrasts. The rank correlation's p is a permutation test over the configurations' orderings."
)
HEADLINE_NOTE = "Grey dots: single seeds. Bars: geometric mean and its 95% confidence interval. Dashed: copy-last (dotted: a second world's)."
CLOSED_LOOP_NOTE = (
    "After `eval.context` true frames each model predicts on its own output; h = 1 is still a one-step prediction from "
    "true frames, h ≥ 2 are closed loop (`rollout/mse_closed` in the results table is their mean). The PredNet family "
    "(prednet, afa, concat) is scored in both ways of feeding its predictions back: `lotter` (coxlab/prednet: x̂_{t−1} "
    "is treated as the actual x_t) and `zero_error` (x̂_t is, so the layer-0 error is zero); its `rollout/` metrics are "
    "the one its `eval.closed_loop` names. ConvLSTM has one closed loop (x̂_{t−1} stands in for its input x_{t−1}), "
    "copy-last repeats the last true frame. Geometric mean and 95% CI over seeds; an error below float32's resolution "
    f"({ERROR_RESOLUTION:.2g}: "
    "a perfect prediction) is taken at it, marked ≤."
)
AGAINST_NOTE = (
    "Each contrast beside the same contrast of another report of the same question (`--against`): the same runs trained on "
    "under a stricter stopping rule (bench.extend), say. A verdict held where both reports say the same; a ratio inside "
    "the other's 95% CI is one the other report could not tell from its own."
)
DEVIATIONS_NOTE = (
    "Where each model departs from its paper, and each world from the data it stands in for, as logged with every run "
    "(params `deviation.N`, `deviation.data.N`)."
)


def contrasts_note(ns) -> str:
    """The contrasts' method in words, the exact test's floor written for the report's own n."""
    floors = ", ".join(f"{2 / 2**n:.2g} at n = {n}" for n in sorted({int(n) for n in ns if n >= 2})) or "2/2^n at n seeds"
    return (
        "The runs of one seed share their data (every world draws it from `seed`), so each contrast A / B is scored seed by "
        "seed: the ratio is the geometric mean of A's metric over B's on the same seed, with its 95% CI; p is the paired "
        "t-test on the log-ratios, their spread taken as at least the float32 rounding of a logged error, so that a larger and "
        "more consistent effect is never judged less significant, down to every seed the same. An error below float32's "
        f"resolution ({ERROR_RESOLUTION:.2g}, a 0 included) is taken at it, so a perfect prediction is scored like any other; the "
        "ratio is then a bound (≤: A's error was below it on some seed, ≥: B's). Beside it, the exact sign-flip "
        f"(permutation) test of the same, whose smallest possible value is 2/2^n: {floors}. Holm p is the t-test's p "
        "adjusted by Holm's step-down method over the family of contrasts of that metric. A verdict says lower or higher only "
        "where Holm p < 0.05; `A lower` counts the seeds where A's error is below B's. Against copy-last, test/mse uses each "
        "run's own `baseline/copylast_mse`; the other metrics use the copylast runs of the same seeds, where the sweep has them."
    )


def overview(selection: Selection, runs: pd.DataFrame, finished: pd.DataFrame, failed: pd.DataFrame) -> list[str]:
    lines = [f"Command: `{selection.command}`"] if selection.command else []
    lines += [f"Report: `{selection.rebuilt_by}`"] if selection.rebuilt_by else []
    where = f"MLflow: `mlflow ui --backend-store-uri {selection.uri}`"  # made portable and without credentials by write_report
    lines.append(where + (f", parent run `{selection.parent_id}`" if selection.parent_id else ""))
    lines.append(f"Runs: {len(runs)} ({int((runs.status == 'FINISHED').sum())} finished, {len(failed)} failed or unfinished)")
    older = int(((runs.status == "FINISHED") & ~runs.counted).sum())
    if older:
        lines.append(f"Left out: {older} older finished runs of a configuration's seed (each configuration and seed counts its newest run; results.csv marks them `counted` false)")
    if selection.evaluations:
        lines.append(f"Left out: {selection.evaluations} re-evaluations of trained models (`bench.evaluate`, tag `evaluates_run`): not seeds of their own")
    if selection.controls:
        lines.append(f"Control: {selection.controls} of the runs' models planned (`bench.control`, tag `controls_run`): `control/success` is the share of "
                     "its episodes that reached the goal, beside random actions and the world's simulator as the model on the same episodes; "
                     f"one plan, `{selection.plan}`")
    if selection.other_plans:
        lines.append(f"Left out: control runs of other plans ({'; '.join(selection.other_plans)}); `--plan K=V` shows those of another")
    lines.append(f"Code: {code_state(runs)[1]}")
    trained_runs = runs[trained(runs)]
    if len(trained_runs):
        reasons = trained_runs.stopping.str.split(" ").str[0].value_counts()
        counts = [f"{reasons.get('plateau', 0)} stopped on a plateau of val/loss", f"{reasons.get('budget', 0)} hit their budget still improving"]
        counts += [f"{reasons['max_time']} hit their time limit"] if "max_time" in reasons else []
        judged = int(trained_runs.stopping.str.endswith("(judged)").sum())
        judged_text = f" ({judged} judged from their logged val/loss: made before runs were tagged)" if judged else ""
        lines.append(f"Convergence: of {len(trained_runs)} trained runs, {', '.join(counts)}{judged_text}")
    threads = sorted({count for used in column(runs, "tags.torch_threads") for count in used.split(",")} - {""}, key=int)  # "2,1": it changed (bench.run.cores)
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
