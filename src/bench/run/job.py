"""A job as Hydra launched it: the config groups it chose and, in a multirun, the sweep it belongs
to. The launching process (bench.sweep) opens the sweep's parent run and passes its ids to the jobs
in environment variables, which joblib's workers inherit; a job's run joins its sweep with the tags
below, and a FINISHED run it reused is counted in it too."""

from __future__ import annotations

import logging
import os
import shlex

from hydra.core.hydra_config import HydraConfig
from hydra.types import RunMode
from mlflow.entities import RunTag

from bench.config.identity import redact
from bench.errors import ConfigError
from bench.tracking import selection

log = logging.getLogger("bench")

# set by bench.sweep in the launching process, inherited by every job
SWEEP_ID = "BENCH_SWEEP_ID"
PARENT_RUN_ID = "BENCH_SWEEP_PARENT_RUN_ID"


def choice(group: str) -> str:
    """The option the job chose for a config group (model=afa: "afa"); "?" outside Hydra."""
    return HydraConfig.get().runtime.choices.get(group, "?") if HydraConfig.initialized() else "?"


def in_multirun() -> bool:
    return HydraConfig.initialized() and HydraConfig.get().mode == RunMode.MULTIRUN


def job_tags() -> dict[str, str]:
    """Tags that put a job's run into its sweep: none outside a sweep."""
    if not (in_multirun() and os.environ.get(SWEEP_ID)):
        return {}
    hydra = HydraConfig.get()
    return {
        "sweep_id": os.environ[SWEEP_ID],
        "mlflow.parentRunId": os.environ[PARENT_RUN_ID],
        "sweep_job": str(hydra.job.num),
        "overrides": redact(shlex.join(hydra.overrides.task)),  # `python -m bench` + these reruns the job alone
        "job_dir": hydra.runtime.output_dir,  # its log, with the traceback if it failed
    }


def one_line(error: BaseException) -> str:
    """A ConfigError's own message (it names the key and the fix), else the type and first line."""
    if isinstance(error, ConfigError):
        return str(error)
    first = str(error).strip().splitlines()
    return f"{type(error).__name__}: {first[0] if first else ''}"[:500]


def join(client, run, error: BaseException | None = None) -> None:
    """Tag `run` as this job's (a run resumed from a sweep that left it unfinished moves here)
    and, if the job failed, with its one-line `error`. A run the job reused (`reuse`) keeps its
    sweep."""
    if reused_here(run):
        return
    tags = job_tags() | ({"error": one_line(error)} if error is not None else {})
    client.log_batch(run.info.run_id, tags=[RunTag(key, value) for key, value in tags.items()])


def reuse(client, run) -> None:
    """Count FINISHED `run`, which this job skipped as done, in this sweep too: it stays in the
    sweep that trained it, and this sweep's id joins its REUSED_IN_TAG (both reports count it)."""
    if job_tags():
        sweeps = [*run.data.tags.get(selection.REUSED_IN_TAG, "").split(","), os.environ[SWEEP_ID]]
        client.set_tag(run.info.run_id, selection.REUSED_IN_TAG, ",".join(filter(None, sweeps)))


def reused_here(run) -> bool:
    """Whether this job's sweep reused `run` (see `reuse`)."""
    sweep_id = os.environ.get(SWEEP_ID)
    return bool(sweep_id) and sweep_id in run.data.tags.get(selection.REUSED_IN_TAG, "").split(",")


def log_failure(error: Exception) -> None:
    """A job's error in its log (Hydra's job log file and the console); the sweep goes on."""
    if isinstance(error, ConfigError):
        log.error("job failed: %s", error)
    else:
        log.error("job failed", exc_info=error)
