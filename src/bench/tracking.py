"""MLflow wiring: check the tracking URI, open a run the harness owns, log results in batches."""

from __future__ import annotations

import hashlib
import json
import os
import re
import subprocess
import time
import urllib.error
import urllib.request
from pathlib import Path

import mlflow
import pandas as pd
from lightning.pytorch.loggers import MLFlowLogger
from mlflow.entities import Metric, Param
from mlflow.tracking import MlflowClient
from omegaconf import DictConfig, OmegaConf

from bench.errors import ConfigError

# Keys that never change a run's result; left out of config_hash.
UNHASHED_KEYS = ("tracking", "force", "threads", "checkpoint_dir")


def check_uri(uri: str) -> None:
    """Refuse a URI that cannot work, fast and with the fix, before anything is trained."""
    if uri.startswith(("http://", "https://")):
        try:
            urllib.request.urlopen(uri.rstrip("/") + "/health", timeout=5).close()
        except (urllib.error.URLError, OSError) as error:
            reason = getattr(error, "reason", error)
            raise ConfigError(
                f"tracking.uri={uri} is unreachable ({reason}): start the MLflow server or use tracking.uri=sqlite:///mlflow.db"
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


def ui_command(uri: str) -> str:
    """The `mlflow ui` command that shows runs of `uri`, with an absolute path for SQLite."""
    if uri.startswith("sqlite:///"):
        uri = "sqlite:///" + str(Path(uri[len("sqlite:///") :]).expanduser().resolve())
    return f"mlflow ui --backend-store-uri {uri}"


def retry_locked(call, attempts: int = 8):
    """Run `call`, retrying with backoff while SQLite says the database is locked."""
    for attempt in range(attempts):
        try:
            return call()
        except Exception as error:  # MLflow wraps SQLAlchemy's OperationalError in MlflowException
            if "database is locked" not in str(error) or attempt == attempts - 1:
                raise
            time.sleep(0.1 * 2**attempt)


def ensure_experiment(uri: str, name: str) -> str:
    """The id of experiment `name` at `uri`, created (with the database) if needed."""
    client = MlflowClient(tracking_uri=uri)

    def get_or_create() -> str:
        experiment = client.get_experiment_by_name(name)
        if experiment is not None:
            return experiment.experiment_id
        try:
            return client.create_experiment(name)
        except mlflow.exceptions.MlflowException:  # created meanwhile by a parallel job
            return client.get_experiment_by_name(name).experiment_id

    return retry_locked(get_or_create)


def config_hash(cfg: DictConfig) -> str:
    container = OmegaConf.to_container(cfg, resolve=True)
    for key in UNHASHED_KEYS:
        container.pop(key, None)
    return hashlib.sha256(json.dumps(container, sort_keys=True).encode()).hexdigest()[:12]


def git_sha() -> str:
    here = Path(__file__).resolve().parent
    try:
        sha = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, timeout=5).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain"], cwd=here, capture_output=True, text=True, timeout=5).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return (sha + ("-dirty" if dirty else "")) if sha else "unknown"


class RunLogger(MLFlowLogger):
    """Lightning's MLflow logger on a run the harness opened and closes.

    Lightning would mark the run FINISHED when `fit` ends, before the evaluation has run; the
    harness sets the final status itself (FINISHED, or FAILED if anything raised).
    """

    def finalize(self, status: str = "success") -> None:
        pass


def redact(uri: str) -> str:
    """A URI without its user:password@ part, fit to be logged."""
    return re.sub(r"//[^/@]*@", "//", uri)


def log_config(client: MlflowClient, run_id: str, cfg: DictConfig) -> None:
    """The resolved config as an artifact and as params named like overrides (model.num_gu)."""
    container = OmegaConf.to_container(cfg, resolve=True)
    container["tracking"]["uri"] = redact(container["tracking"]["uri"])
    client.log_text(run_id, OmegaConf.to_yaml(OmegaConf.create(container)), "config.yaml")
    flat = pd.json_normalize(container, sep=".").iloc[0].to_dict()
    params = [Param(key, str(value)[:6000]) for key, value in sorted(flat.items())]
    for start in range(0, len(params), 100):  # MLflow's limit per call
        retry_locked(lambda: client.log_batch(run_id, params=params[start : start + 100]))


def log_results(client: MlflowClient, run_id: str, scalars: dict[str, float], curves: dict[str, list[float]]) -> None:
    """All scalars and per-step curves in one log_batch; a curve point at index i has step i + 1."""
    now = int(time.time() * 1000)
    metrics = [Metric(key, value, now, 0) for key, value in scalars.items()]
    for key, values in curves.items():
        metrics += [Metric(key, value, now, step) for step, value in enumerate(values, start=1)]
    for start in range(0, len(metrics), 1000):  # MLflow's limit per call
        retry_locked(lambda: client.log_batch(run_id, metrics=metrics[start : start + 1000]))
