"""MLflow wiring: a client that waits out SQLite's locks, the experiment, a configuration's newest run,
the Lightning logger of a run the harness owns, and the config and results logged in batches."""

from __future__ import annotations

import contextlib
import functools
import hashlib
import random
import sqlite3
import tempfile
import threading
import time
from pathlib import Path

import mlflow
from filelock import FileLock
from lightning.pytorch.loggers import MLFlowLogger
from mlflow.entities import Metric, Param
from mlflow.tracking import MlflowClient
from omegaconf import DictConfig, OmegaConf
from sqlalchemy import event
from sqlalchemy.engine import Engine

from bench.config.identity import flat_params, resolved_config

# How long one SQLite statement waits for another process's write lock before it raises
# "database is locked" (Python's default is 5 s); retry_locked then retries the whole call.
SQLITE_BUSY_TIMEOUT_MS = 30_000
LOCKED = ("database is locked", "database table is locked")
# A parallel writer inserted the same row first (two jobs of a sweep logging one dataset input:
# MLflow's get-or-create is not atomic); SQLite's and PostgreSQL's words. A retry finds the row.
LOST_RACE = ("UNIQUE constraint failed", "duplicate key value violates unique constraint")


@event.listens_for(Engine, "connect")
def _wait_for_sqlite_locks(connection, _record) -> None:
    """Every SQLite connection MLflow opens in this process waits for locks instead of failing."""
    if isinstance(connection, sqlite3.Connection):
        connection.execute(f"PRAGMA busy_timeout = {SQLITE_BUSY_TIMEOUT_MS}")


_retrying = threading.local()


def retry_locked(call, attempts: int = 10):
    """Run `call`, retrying with jittered exponential backoff (0.1 s doubling, at most 5 s; about
    half a minute in all) while SQLite says the database is locked or another writer inserted the
    same row first (LOST_RACE). Nested calls (a RetryingClient inside retry_locked) retry only at
    the outermost level."""
    if getattr(_retrying, "active", False):
        return call()
    _retrying.active = True
    try:
        for attempt in range(attempts):
            try:
                return call()
            except Exception as error:  # MLflow wraps SQLAlchemy's OperationalError in MlflowException
                if not any(text in str(error) for text in (*LOCKED, *LOST_RACE)) or attempt == attempts - 1:
                    raise
                time.sleep(min(0.1 * 2**attempt, 5.0) * (0.5 + random.random()))
    finally:
        _retrying.active = False


class RetryingClient:
    """An MlflowClient whose every call goes through retry_locked: parallel jobs (joblib workers,
    two sweeps at once) share one SQLite file, and any write can meet another's lock."""

    def __init__(self, tracking_uri: str):
        with sqlite_init_lock(tracking_uri):  # MlflowClient() opens the store, creating a new database
            self._client = MlflowClient(tracking_uri=tracking_uri)

    def __getattr__(self, name: str):
        attribute = getattr(self._client, name)
        if not callable(attribute):
            return attribute

        @functools.wraps(attribute)
        def call(*args, **kwargs):
            return retry_locked(lambda: attribute(*args, **kwargs))

        return call


@contextlib.contextmanager
def sqlite_init_lock(uri: str):
    """Hold a machine-wide lock for the SQLite file of `uri` (a no-op for other URIs).

    MLflow creates its tables (an Alembic migration) on first use, and processes that open a new
    file at the same moment race in it; under this lock the first creates them, the others find
    them. The lock file lives in the temporary folder, keyed by the database's absolute path.
    """
    if not uri.startswith("sqlite:///"):
        yield
        return
    path = Path(uri[len("sqlite:///") :].split("?")[0]).expanduser().resolve()
    name = hashlib.sha256(str(path).encode()).hexdigest()[:16]
    with FileLock(Path(tempfile.gettempdir()) / f"bench-mlflow-{name}.lock", fallback_to_soft=False, preserve_lock_file=True):
        yield


# MLflow 3's UI opens an experiment by its kind; untagged, it guesses and may land on the GenAI
# onboarding page ("Send your first trace") instead of the runs.
EXPERIMENT_KIND, MODEL_TRAINING = "mlflow.experimentKind", "custom_model_development"


def ensure_experiment(uri: str, name: str) -> str:
    """The id of experiment `name` at `uri`, created (with the database) if needed."""
    client = RetryingClient(uri)

    def get_or_create() -> str:
        experiment = client.get_experiment_by_name(name)
        if experiment is not None:
            if EXPERIMENT_KIND not in experiment.tags:  # made before the harness set it
                client.set_experiment_tag(experiment.experiment_id, EXPERIMENT_KIND, MODEL_TRAINING)
            return experiment.experiment_id
        try:
            return client.create_experiment(name, tags={EXPERIMENT_KIND: MODEL_TRAINING})
        except mlflow.exceptions.MlflowException as error:  # created meanwhile by a parallel job
            if any(text in str(error) for text in LOCKED):
                raise  # retry_locked tries again
            return client.get_experiment_by_name(name).experiment_id

    return retry_locked(get_or_create)


def latest_run(client: RetryingClient, experiment_id: str, config_hash: str):
    """The newest run of this configuration in the experiment, or None: the one a rerun skips to,
    resumes or replaces (checkpoints/<config_hash>/ holds its checkpoints)."""
    runs = client.search_runs(
        [experiment_id], filter_string=f"tags.config_hash = '{config_hash}'", order_by=["attributes.start_time DESC"], max_results=1
    )
    return runs[0] if runs else None


class RunLogger(MLFlowLogger):
    """Lightning's MLflow logger on a run the harness opened and closes.

    Lightning would mark the run FINISHED when `fit` ends, before the evaluation has run; the
    harness sets the final status itself (FINISHED, or FAILED if anything raised).
    """

    def __init__(self, tracking_uri: str, run_id: str, **kwargs):
        with sqlite_init_lock(tracking_uri):
            super().__init__(tracking_uri=tracking_uri, run_id=run_id, **kwargs)
        self._mlflow_client = RetryingClient(tracking_uri)  # its log_batch calls meet parallel jobs' locks too

    def finalize(self, status: str = "success") -> None:
        pass


def log_config(client: RetryingClient, run_id: str, cfg: DictConfig) -> None:
    """The resolved config as an artifact and as params named like overrides (model.num_gu)."""
    container = resolved_config(cfg)
    client.log_text(run_id, OmegaConf.to_yaml(OmegaConf.create(container)), "config.yaml")
    params = [Param(key, str(value)[:6000]) for key, value in sorted(flat_params(container).items())]
    for start in range(0, len(params), 100):  # MLflow's limit per call
        client.log_batch(run_id, params=params[start : start + 100])


def log_results(client: RetryingClient, run_id: str, scalars: dict[str, float], curves: dict[str, list[float]]) -> None:
    """All scalars and per-step curves in one log_batch; a curve point at index i has step i + 1."""
    now = int(time.time() * 1000)
    metrics = [Metric(key, value, now, 0) for key, value in scalars.items()]
    for key, values in curves.items():
        metrics += [Metric(key, value, now, step) for step, value in enumerate(values, start=1)]
    for start in range(0, len(metrics), 1000):  # MLflow's limit per call
        client.log_batch(run_id, metrics=metrics[start : start + 1000])
