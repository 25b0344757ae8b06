"""Which runs a report is about, and how it names their configurations (bench.report).

A report's target is a sweep id, a preset (its latest sweep) or an MLflow experiment (all its
runs); parent runs, bench.evaluate's re-evaluations and bench.control's runs are never counted as
runs, but a training run carries the metrics of the latest FINISHED control run of its model. A run's
configuration is what it was asked to do, less its seed: its label names the settings that vary
("num_gu=2", "afa", "afa, precision=bf16-mixed"), and contrasts name those labels' parts.
"""

from __future__ import annotations

import ast
import json
from dataclasses import dataclass, field

import pandas as pd

REUSED_IN_TAG = "reused_in_sweeps"  # on a FINISHED run: the later sweeps that reused it (bench.run.job.reuse)
CONTRASTS_TAG = "contrasts"  # on a sweep's parent run: its preset's report.contrasts, as JSON
EPISODES_ARTIFACT = "control/episodes.csv"  # on a bench.control run: one row per episode and planner, these columns
EPISODE_FIELDS = ["episode", "planner", "success", "final_distance", "steps", "tied_steps", "redrawn"]


@dataclass
class Selection:
    """The runs a report is about: `runs` has one row per training run (parent runs,
    bench.evaluate's re-evaluations and bench.control's runs left out; `evaluations` and
    `controls` count the latter two)."""

    name: str
    uri: str
    runs: pd.DataFrame
    parent_id: str | None = None
    command: str | None = None
    rebuilt_by: str = ""  # the bench.report command that wrote the report
    contrasts: list[str] | None = None
    evaluations: int = 0
    controls: int = 0
    plan: str = ""  # the plan of the control runs shown, as "plan.K=V, ..." (one plan per report)
    other_plans: list[str] = field(default_factory=list)  # the plans of the control runs left out, with their counts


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


def select_runs(client, uri: str, target: str, plan: list[str] | None = None) -> Selection:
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
        parents = sweep[column(sweep, "tags.sweep_parent") == "true"]
        declared = column(parents, f"tags.{CONTRASTS_TAG}").iloc[0] if len(parents) else ""
        return training_runs(Selection(
            name=target, uri=uri, runs=sweep, parent_id=parents.run_id.iloc[0] if len(parents) else None,
            command=column(parents, "tags.command").iloc[0] if len(parents) else None, contrasts=json.loads(declared) if declared else None,
        ), search(client, list(experiments.values()), "tags.controls_run LIKE '%'"), plan)  # fmt: skip
    if target in experiments:
        runs = search(client, [experiments[target]])
        declared = set(column(runs, "params.report.contrasts")) - {"", "None"}  # the config's key, logged with every run
        contrasts = list(ast.literal_eval(declared.pop())) if len(declared) == 1 else None
        return training_runs(Selection(name=target, uri=uri, runs=runs, contrasts=contrasts), search(client, list(experiments.values()), "tags.controls_run LIKE '%'"), plan)
    raise LookupError(f"{target!r} is no sweep id, preset with a sweep, or experiment at {uri} (experiments: {', '.join(experiments)})")


def plan_of(controls: pd.DataFrame) -> pd.Series:
    """Each control run's plan in words, "plan.episodes=50, plan.horizon=5, ...": its plan.* params
    but the cache's folder, which changes no result."""
    keys = sorted(key for key in controls if key.startswith("params.plan.") and key != "params.plan.cache_dir")
    return controls[keys].fillna("").apply(lambda row: ", ".join(f"{key.removeprefix('params.')}={value}" for key, value in row.items()), axis=1)


def training_runs(selection: Selection, controls: pd.DataFrame, plan: list[str] | None = None) -> Selection:
    """Leave out the parent run, bench.evaluate's runs (tag `evaluates_run`: a trained model
    evaluated again, not another seed) and bench.control's (tag `controls_run`), counting them.

    One plan per report: the control runs shown are of one plan, the one `plan` names (plan.K=V
    settings it must have), else the one that planned with the most of these runs' models (the
    newest of those on a tie), so that a tuning run on plan.split=val is never paired with runs on
    the test split. Each training run takes the `control/*` metrics of its latest FINISHED control
    run of that plan, its run id as `control_run_id` and its git_sha as `control_git_sha`; the other
    plans are named in `other_plans`."""
    runs = selection.runs
    evaluation, control = column(runs, "tags.evaluates_run") != "", column(runs, "tags.controls_run") != ""
    selection.evaluations = int(evaluation.sum())
    runs = runs[(column(runs, "tags.sweep_parent") != "true") & ~evaluation & ~control].reset_index(drop=True)
    done = controls[(controls.status == "FINISHED") & controls["tags.controls_run"].isin(runs.run_id)] if len(controls) else controls
    if len(done):
        done = done.assign(plan=plan_of(done)).sort_values("start_time")
        if plan:
            wanted = done.plan.map(lambda words: set(plan) <= set(words.split(", ")))
            if not wanted.any():
                raise LookupError(f"no control run of these runs has the plan {', '.join(plan)} (their plans: {'; '.join(done.plan.unique())})")
            chosen = done.plan[wanted].iloc[-1]
        else:
            covered = done.groupby("plan").agg(models=("tags.controls_run", "nunique"), newest=("start_time", "max"))
            chosen = covered.sort_values(["models", "newest"]).index[-1]
        others = done[done.plan != chosen]
        selection.plan, selection.other_plans = chosen, [f"{count} of {words}" for words, count in others.plan.value_counts().items()]
        done = done[done.plan == chosen].drop_duplicates("tags.controls_run", keep="last").set_index("tags.controls_run")
        selection.controls = len(done)
        for name in (name for name in done if name.startswith("metrics.control/")):
            runs[name] = runs.run_id.map(done[name])
        runs["control_run_id"] = runs.run_id.map(done.run_id).fillna("")
        runs["control_git_sha"] = runs.run_id.map(column(done, "tags.git_sha")).fillna("")  # its code made those metrics
    selection.runs = runs
    return selection


# --- configurations ---------------------------------------------------------------------------


def settings_of(runs: pd.DataFrame) -> pd.DataFrame:
    """What a run was asked to do: the `model` and `data` choices and every param, without the seed,
    params that follow it (tag `seeded_params`: data.seed, a data.root of one export per seed; in
    runs older than the tag, a `.seed` equal to it), keys that never change a result (tracking.*,
    threads, ...) and the model's logged deviations (reported on their own)."""
    from bench.config.identity import UNHASHED_KEYS  # lazily: it imports lightning

    params = runs.filter(like="params.", axis=1).rename(columns=lambda column: column.removeprefix("params.")).fillna("")
    unhashed = lambda key: any(key == name or key.startswith(name + ".") for name in UNHASHED_KEYS)  # noqa: E731
    seeded = seeded_keys(runs)
    keep = [
        key for key in params
        if key != "seed" and key not in seeded and not unhashed(key) and key.split(".")[0] != "deviation"
        and not (key.endswith(".seed") and (params[key] == params["seed"]).all())
    ]  # fmt: skip
    settings = params[keep].copy()
    settings.insert(0, "data", column(runs, "tags.data"))
    settings.insert(0, "model", column(runs, "tags.model"))
    return settings


def seeded_keys(runs: pd.DataFrame) -> list[str]:
    """The params that follow the seed in any of the runs (tag `seeded_params`, bench.config.identity)."""
    return sorted({key for keys in column(runs, "tags.seeded_params") for key in keys.split(",") if key})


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
    """Each run's configuration label ("num_gu=2", "afa", "afa, precision=bf16-mixed") and all
    labels in sorted order. A label's parts are joined by ", "; contrasts name parts."""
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
