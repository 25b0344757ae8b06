"""What a report is computed from, kept beside it, so that `python -m bench.report --from DIR ...`
rebuilds it without the MLflow store it came from, and merges the parts of one study run on
several machines: the runs as the report read them (runs.csv: every param, tag and last metric
value), their curves (curves.csv: per-step errors, closed loops, validation), the control
episodes (control_episodes.csv, which the report writes as one of its tables) and what the report
knew of its selection (selection.json: name, store, parent run, command, declared contrasts, plan).

Values round-trip exactly: params and tags are read back as the strings MLflow holds, metrics as
the floats written (shortest repr, which pandas parses back exactly)."""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd

from bench.tracking.selection import Selection, column

RUNS, CURVES, EPISODES, SELECTION = "runs.csv", "curves.csv", "control_episodes.csv", "selection.json"
SAVED = ("name", "uri", "parent_id", "command", "contrasts", "evaluations", "controls", "plan", "other_plans")
TEXT = ("run_id", "run_name", "status", "control_run_id", "control_git_sha")  # besides params.* and tags.*
# Tags that name the machine a run ran on (its paths, its user), which no table reads: a committed
# report holds no machine's paths.
MACHINE_TAGS = ("tags.mlflow.source.name", "tags.mlflow.source.git.repoURL", "tags.job_dir", "tags.mlflow.user")


def save(folder: Path, selection: Selection, histories: pd.DataFrame, uri: str) -> None:
    """runs.csv, curves.csv and selection.json of a report (its control_episodes.csv is a table of
    its own); `uri` is the store as the report names it (portable, no credentials). The runs are
    saved without MACHINE_TAGS."""
    selection.runs.drop(columns=[tag for tag in MACHINE_TAGS if tag in selection.runs]).to_csv(folder / RUNS, index=False)
    histories.to_csv(folder / CURVES, index=False)
    saved = {key: getattr(selection, key) for key in SAVED} | {"uri": uri}
    (folder / SELECTION).write_text(json.dumps(saved, indent=1) + "\n")


def read_table(path: Path) -> pd.DataFrame:
    """A saved table with params, tags and ids as strings (empty: missing) and the rest as numbers."""
    header = pd.read_csv(path, nrows=0).columns
    text = {name: str for name in header if name.startswith(("params.", "tags.")) or name in TEXT}
    return pd.read_csv(path, dtype=text, keep_default_na=False, na_values={name: [""] for name in header})


def load(folders: list[Path], name: str | None = None) -> tuple[Selection, pd.DataFrame, pd.DataFrame]:
    """(selection, curves, control episodes) of the reports in `folders`, merged into one: the parts
    of one study, each run counted once. Raises LookupError naming the fix where a folder holds no
    report's inputs, or where the parts ran different code or declare different contrasts."""
    for folder in folders:
        missing = [file for file in (RUNS, CURVES, SELECTION) if not (folder / file).is_file()]
        if missing:
            raise LookupError(f"--from {folder}: no {', '.join(missing)} there: give the folder of a report written with its inputs (by this version of bench.report)")
    metas = [json.loads((folder / SELECTION).read_text()) for folder in folders]
    runs = [read_table(folder / RUNS) for folder in folders]
    episodes = [read_table(folder / EPISODES).drop(columns="configuration") for folder in folders if (folder / EPISODES).is_file()]
    # Each model and world has a code_version of its own (the code its runs import): the parts must
    # agree model by model, not on one version for the whole study.
    versions = pd.concat([pd.DataFrame({"folder": str(folder), "model": column(part, "tags.model"), "data": column(part, "tags.data"),
                                        "code_version": column(part, "tags.code_version")}) for folder, part in zip(folders, runs)])  # fmt: skip
    versions = versions[versions.code_version != ""]
    split = versions.groupby(["model", "data"]).code_version.nunique()
    if len(folders) > 1 and (split > 1).any():
        model, data = split[split > 1].index[0]
        mine = versions[(versions.model == model) & (versions.data == data)].drop_duplicates(["folder", "code_version"])
        listed = "; ".join(f"{row.folder}: {row.code_version}" for row in mine.itertuples())
        raise LookupError(f"--from: the parts ran different code ({model} on {data}, code_version {listed}): merge only parts run from one commit")
    declared = {json.dumps(meta["contrasts"]) for meta in metas}
    if len(declared) > 1:
        raise LookupError(f"--from: the parts declare different contrasts ({' vs '.join(sorted(declared))}): name the ones to score with --contrast")
    plans = {meta["plan"] for meta in metas} - {""}
    if len(plans) > 1:
        raise LookupError(f"--from: the parts show control runs of different plans ({' vs '.join(sorted(plans))}): write each part with the same --plan")
    first = metas[0]
    selection = Selection(
        name=name or first["name"], uri=first["uri"] if len({meta["uri"] for meta in metas}) == 1 else "several stores",
        runs=pd.concat(runs, ignore_index=True).drop_duplicates("run_id"),
        parent_id=first["parent_id"] if len(metas) == 1 else None, command="; ".join(dict.fromkeys(meta["command"] for meta in metas if meta["command"])) or None,
        contrasts=first["contrasts"], evaluations=sum(meta["evaluations"] for meta in metas), controls=sum(meta["controls"] for meta in metas),
        plan=next(iter(plans), ""), other_plans=[plan for meta in metas for plan in meta["other_plans"]],
    )  # fmt: skip
    curves = pd.concat([read_table(folder / CURVES) for folder in folders], ignore_index=True).drop_duplicates(["run_id", "key", "step"])
    return selection, curves, pd.concat(episodes, ignore_index=True) if episodes else pd.DataFrame()
