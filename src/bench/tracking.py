"""MLflow wiring: check the tracking URI, open a run the harness owns, log results in batches."""

from __future__ import annotations

import contextlib
import functools
import hashlib
import json
import os
import random
import re
import sqlite3
import tempfile
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path

import mlflow
import pandas as pd
import sqlalchemy
from filelock import FileLock
from lightning.pytorch.loggers import MLFlowLogger
from mlflow.entities import Metric, Param
from mlflow.store.db.db_types import DATABASE_ENGINES
from mlflow.tracking import MlflowClient
from omegaconf import DictConfig, OmegaConf
from sqlalchemy import event
from sqlalchemy.engine import Engine

from bench.errors import ConfigError
from bench.trainer_args import lightning_defaults

# How long one SQLite statement waits for another process's write lock before it raises
# "database is locked" (Python's default is 5 s); retry_locked then retries the whole call.
SQLITE_BUSY_TIMEOUT_MS = 30_000
LOCKED = ("database is locked", "database table is locked")
# A parallel writer inserted the same row first (two jobs of a sweep logging one dataset input:
# MLflow's get-or-create is not atomic); SQLite's and PostgreSQL's words. A retry finds the row.
LOST_RACE = ("UNIQUE constraint failed", "duplicate key value violates unique constraint")
# The stores MLflow opens besides its databases (DATABASE_ENGINES, each with an optional +driver).
OTHER_SCHEMES = ("http", "https", "file", "databricks", "databricks-uc", "uc")
# How long a database check waits for a server before calling it unreachable (MLflow itself retries
# for about 2 minutes); each driver names the setting its own way.
CONNECT_SECONDS = 10
CONNECT_ARGS = {"postgresql": {"connect_timeout": CONNECT_SECONDS}, "mysql": {"connect_timeout": CONNECT_SECONDS}, "mssql": {"timeout": CONNECT_SECONDS}}
# The servers' words (PostgreSQL's, MySQL's) for a login they refuse and for a database they lack.
REFUSED_LOGIN = ("password authentication failed", "no password supplied", "role \"", "Access denied for user")
NO_DATABASE = ("database \"", "Unknown database")


@event.listens_for(Engine, "connect")
def _wait_for_sqlite_locks(connection, _record) -> None:
    """Every SQLite connection MLflow opens in this process waits for locks instead of failing."""
    if isinstance(connection, sqlite3.Connection):
        connection.execute(f"PRAGMA busy_timeout = {SQLITE_BUSY_TIMEOUT_MS}")

# Settings that change where results go, how a run looks while it trains or is reported, or whether
# an old run is reused, never the results: left out of config_hash, so that changing them neither
# retrains nor splits a configuration (a preset's job and the same job on the command line share
# one). Dotted paths name nested keys; data.workers is the simulated worlds' generator processes,
# whose data are bit-identical for any number of them (data/episodes.py).
UNHASHED_KEYS = (
    "tracking", "force", "reuse", "threads", "checkpoint_dir", "report", "data.workers", "trainer.enable_progress_bar",
    "trainer.enable_model_summary",
)  # fmt: skip


def check_uri(uri: str) -> None:
    """Refuse a URI that cannot work, fast and with the fix, before anything is trained."""
    scheme = uri.partition("://")[0].partition("+")[0] if "://" in uri else ""
    if scheme and scheme not in DATABASE_ENGINES and scheme not in OTHER_SCHEMES:
        raise ConfigError(
            f"tracking.uri={redact(uri)} has a scheme MLflow does not store runs in ({scheme}://): use sqlite:///mlflow.db, "
            "http://HOST:PORT (an MLflow server) or a database such as postgresql+psycopg://USER@HOST:PORT/DB"
        )
    if scheme in DATABASE_ENGINES and scheme != "sqlite":
        check_database(uri)
    elif scheme in ("http", "https"):
        try:  # without user:password@, which urllib cannot parse and which must not be shown
            urllib.request.urlopen(redact(uri).rstrip("/") + "/health", timeout=5).close()
        except (urllib.error.URLError, OSError) as error:
            reason = getattr(error, "reason", error)
            raise ConfigError(
                f"tracking.uri={redact(uri)} is unreachable ({reason}): start the MLflow server or use tracking.uri=sqlite:///mlflow.db"
            ) from None
    elif uri.startswith("sqlite:///"):
        folder = Path(uri[len("sqlite:///") :]).expanduser().resolve().parent
        if not folder.is_dir():
            raise ConfigError(f"tracking.uri={uri}: folder {folder} does not exist; create it or point tracking.uri elsewhere")
    elif uri.startswith("file:") or "://" not in uri:
        if not os.environ.get("MLFLOW_ALLOW_FILE_STORE"):
            raise ConfigError(
                f"tracking.uri={uri} is MLflow's retired file store: use tracking.uri=sqlite:///mlflow.db "
                "(or set MLFLOW_ALLOW_FILE_STORE=true to keep using it)"
            )


def check_database(uri: str) -> None:
    """Connect once, within CONNECT_SECONDS, and name what failed: the driver, the server, the login
    or the database (MLflow would retry for 2 minutes and end in SQLAlchemy's traceback)."""
    shown = redact(uri)
    try:
        url = sqlalchemy.engine.make_url(uri)
        shown = url.render_as_string(hide_password=True)  # the user stays: which login failed
        engine = sqlalchemy.create_engine(url, connect_args=CONNECT_ARGS.get(url.get_backend_name(), {}))
    except (sqlalchemy.exc.ArgumentError, sqlalchemy.exc.NoSuchModuleError, ImportError) as error:
        name = getattr(error, "name", None) or str(error).splitlines()[0]
        raise ConfigError(
            f"tracking.uri={shown}: its driver is not installed ({name}): install it, or name an installed one, "
            "e.g. postgresql+psycopg://USER@HOST:PORT/DB (pip install -e '.[server]')"
        ) from None
    try:
        engine.connect().close()
    except sqlalchemy.exc.DBAPIError as error:
        cause = " ".join(str(error.orig).split())
        cause = cause.replace(url.password, "***") if url.password else cause
        if any(words in cause for words in REFUSED_LOGIN):
            fix = "check the user and password in the URI (a password may also come from ~/.pgpass or PGPASSWORD)"
            raise ConfigError(f"tracking.uri={shown}: the server refused the login ({cause}): {fix}") from None
        if any(words in cause for words in NO_DATABASE):
            fix = f"create it (createdb -h {url.host} -p {url.port} {url.database}) or name one that exists"
            raise ConfigError(f"tracking.uri={shown}: the server has no database {url.database} ({cause}): {fix}") from None
        fix = "start the database server, check its host and port, or use tracking.uri=sqlite:///mlflow.db"
        raise ConfigError(f"tracking.uri={shown} is unreachable ({cause}): {fix}") from None
    finally:
        engine.dispose()


def ui_command(uri: str) -> str:
    """The `mlflow ui` command that shows runs of `uri`, with an absolute path for SQLite."""
    if uri.startswith("sqlite:///"):
        uri = "sqlite:///" + str(Path(uri[len("sqlite:///") :]).expanduser().resolve())
    return f"mlflow ui --backend-store-uri {uri}"


def ui_url(uri: str, experiment_id: str, run_id: str | None = None) -> str:
    """The MLflow UI's page of a run (or of the experiment's runs) for a store at `uri`: the
    server's own address, or `mlflow ui`'s default one for a SQLite file. MLflow 3.18's UI picks
    its workflow (GenAI, the default, or Model training) per browser, not per experiment kind; the
    link asks for Model training."""
    base = redact(uri).rstrip("/") if uri.startswith(("http://", "https://")) else "http://127.0.0.1:5000"
    return f"{base}/#/experiments/{experiment_id}/runs" + (f"/{run_id}" if run_id else "") + "?workflowType=machine_learning"


def where_to_view(uri: str, experiment_id: str, run_id: str | None = None) -> str:
    """'mlflow ui ..., then open URL' for a SQLite file; the URL alone for a server."""
    url = ui_url(uri, experiment_id, run_id)
    return url if uri.startswith(("http://", "https://")) else f"{ui_command(uri)}, then open {url}"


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


def config_hash(cfg: DictConfig) -> str:
    """12 hex digits of the resolved config without UNHASHED_KEYS and without Trainer arguments left
    at Lightning's default (a Lightning release that adds an argument changes no hash)."""
    container = OmegaConf.to_container(cfg, resolve=True)
    trainer = container.get("trainer", {})
    for name, default in lightning_defaults().items():
        if name in trainer and trainer[name] == default:
            del trainer[name]
    for key in UNHASHED_KEYS:
        *parents, leaf = key.split(".")
        node = container
        for parent in parents:
            node = node.get(parent) if isinstance(node, dict) else None
        if isinstance(node, dict):
            node.pop(leaf, None)
    return hashlib.sha256(json.dumps(container, sort_keys=True).encode()).hexdigest()[:12]


def seeded_params(cfg: DictConfig) -> list[str]:
    """The params that follow `seed` (`data.seed: ${seed}`, or `data.root=exports/push-${seed}`):
    those whose resolved value changes when the seed does. A report counts them as part of the seed,
    not as settings that tell configurations apart (tag `seeded_params`)."""
    if not isinstance(cfg.get("seed"), int):
        return []
    mine, other = flat_params(resolved_config(cfg)), flat_params(resolved_config(OmegaConf.merge(cfg, {"seed": cfg.seed + 1})))
    return sorted(key for key in mine if key != "seed" and str(mine[key]) != str(other.get(key)))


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


def redact(uri: str) -> str:
    """A URI without its user:password@ part, fit to be logged."""
    return re.sub(r"//[^/@]*@", "//", uri)


def resolved_config(cfg: DictConfig) -> dict:
    """The resolved config as plain containers, fit to be logged (no user:password@ in the URI)."""
    container = OmegaConf.to_container(cfg, resolve=True)
    container["tracking"]["uri"] = redact(container["tracking"]["uri"])
    return container


def flat_params(container: dict) -> dict:
    """A resolved config as params named like overrides: {"model.num_gu": 2, ...}."""
    return pd.json_normalize(container, sep=".").iloc[0].to_dict()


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
