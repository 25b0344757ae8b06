"""Shared fixtures: real configs composed from conf/, runs in a temporary working directory, and the
services several test files use (a throwaway PostgreSQL cluster and `mlflow server` on loopback)."""

from __future__ import annotations

import atexit
import collections
import functools
import glob
import json
import multiprocessing
import os
import re
import shutil
import signal
import socket
import sqlite3
import subprocess
import sys
import tempfile
import time
import urllib.parse
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from mlflow.utils import requirements_utils

from bench.config import trainer_args  # noqa: F401 (registers trainer/lightning, which the composed configs start from)
from bench.config.paths import config_dir

# pytest-xdist runs the suite on several workers (`-n` in pyproject.toml). Each worker, and every
# run its tests start, takes the worker's share of the cores: OpenMP threads spin, and two workers
# of two threads each on two cores (beside a study's two runs) took 1,429 s over test_training's
# in-process trainings, 314 s with the share. bench.run.cores divides a started run's
# OMP_NUM_THREADS further among the runs beside it.
WORKERS = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
if WORKERS > 1 and "OMP_NUM_THREADS" not in os.environ:
    os.environ["OMP_NUM_THREADS"] = str(max(1, len(os.sched_getaffinity(0)) // WORKERS))
    torch.set_num_threads(int(os.environ["OMP_NUM_THREADS"]))


def pytest_xdist_auto_num_workers(config):
    """`-n auto`: one worker more than the cores (pyproject's --maxprocesses caps it). Part of the
    suite waits rather than computes (a server or SLURM starting, a job or a port polled): on this
    2-core machine its processes used 1,263 s of CPU in all (user and system, measured beside a
    study), where CI's whole job on two idle cores took 1,038 s, set-up included. At one thread a
    worker, a third worker cannot make threads spin against each other. PYTEST_XDIST_AUTO_NUM_WORKERS,
    or -n N, decides when given."""
    if "PYTEST_XDIST_AUTO_NUM_WORKERS" in os.environ:
        return None  # xdist's own provider reads it
    return len(os.sched_getaffinity(0)) + 1


# A training short enough for tests: a few batches of the real default config, logging no figures
# and no model (0.88 of a forked afa run's 3.52 CPU-s): a test that reads either adds LOGGED.
QUICK = [
    "trainer.max_epochs=1",
    "trainer.limit_train_batches=4",
    "trainer.limit_val_batches=1",
    "trainer.enable_progress_bar=false",
    "trainer.log_every_n_steps=1",
    "data.num_sequences.train=128",
    "data.num_sequences.val=32",
    "data.num_sequences.test=64",
    "tracking.log_figures=false",
    "tracking.log_model=false",
]
LOGGED = ["tracking.log_figures=true", "tracking.log_model=true"]  # the default's figures and model, after QUICK
# One training batch and 32 test sequences per job: for the tests of where and how jobs run.
JOB_QUICK = [*QUICK, "trainer.limit_train_batches=1", "data.num_sequences.test=32"]


@pytest.fixture(autouse=True)
def tracking_uri_stays_in_its_test():
    """mlflow.set_tracking_uri also sets MLFLOW_TRACKING_URI in os.environ (MLflow 3), which every
    later test's `python -m bench.evaluate` would inherit and read as its store."""
    before = os.environ.get("MLFLOW_TRACKING_URI")
    yield
    if before is None:
        os.environ.pop("MLFLOW_TRACKING_URI", None)
    else:
        os.environ["MLFLOW_TRACKING_URI"] = before


@pytest.fixture
def workdir(tmp_path, monkeypatch):
    """An empty working directory holding this test's mlflow.db."""
    monkeypatch.chdir(tmp_path)
    return tmp_path


@pytest.fixture
def make_cfg():
    """compose(overrides) of the real conf/ tree, as `python -m bench` would see it."""

    def make(overrides=()):
        with initialize_config_dir(config_dir=config_dir(), version_base="1.3"):
            return compose(config_name="config", overrides=list(overrides), return_hydra_config=True)

    return make


# `python -m bench` in a test costs 8 s of imports (lightning 5 s, mlflow 2 s) before it does
# anything. run_cli starts each run as a child of multiprocessing's fork server, which has imported
# the harness once: the child is a fresh process (its own pid, state, working directory, exit code)
# that skips only the imports. A sweep on a launcher that starts processes of its own (joblib's
# loky workers hang when started from such a child; submitit, Ray) runs in a new interpreter, as
# do the tests that kill a run or start sweeps side by side, so the real start stays covered too.
# The fork server also imports what a run imports only once it runs (MLflow's SQL store, GitPython,
# the sweep's report), and builds MLflow's map of installed packages that log_model checks the
# model's requirements against (below; MLflow keeps it for the process): a quick afa run by run_cli
# took 5.0-6.1 CPU-s from such a server, 6.0-6.6 from one with the harness's imports only (8 each,
# beside a study). A missing optional module (Ray's launcher) is skipped, as multiprocessing skips any.
FORKSERVER = multiprocessing.get_context("forkserver")
RUN_IMPORTS = ["mlflow.store.tracking.sqlalchemy_store", "git", "bench.report.build", "mlflow.pyfunc.loaders", "mlflow.tracing.processor.base_mlflow",
               "tabulate", "hydra_plugins.hydra_ray_launcher._config"]  # fmt: skip
FORKSERVER.set_forkserver_preload(["conftest", "bench.run.app", "bench.evaluate", *RUN_IMPORTS])
requirements_utils._init_packages_to_modules_map()  # here in every worker too (0.4 s), once


# A run on a new SQLite store spends about 2.5 s of CPU on MLflow creating its tables (alembic's
# migrations one by one), against 0.1 s on a copy of an empty one. run_cli's forked runs create
# theirs from a copy: MLflow's table creation (db.utils._initialize_tables) is replaced in the child
# by SQLite's backup of a store made once per worker, all its tables and no experiment, so MLflow
# then adds the Default experiment for the run's own folder as it does on a new store (checked: the
# same tables, indexes, alembic version and experiments, in another order). A test that starts
# `python -m bench` in an interpreter of its own, and is not about a new store, puts a copy of that
# store in the run's folder first (store_in). The tests of a new store itself (a quiet first run, two
# sweeps creating one store at once, a first DDP run) create theirs as a user's first run does.
@functools.cache
def empty_store() -> str:
    from mlflow.tracking import MlflowClient

    folder = tempfile.mkdtemp(prefix="bench-empty-store-")
    atexit.register(shutil.rmtree, folder, ignore_errors=True)
    path = os.path.join(folder, "mlflow.db")
    MlflowClient(f"sqlite:///{path}").search_experiments()  # MLflow's own creation, once
    with sqlite3.connect(path) as store:
        store.execute("DELETE FROM experiments")  # its Default experiment names this folder
    return path


def store_in(folder: Path) -> Path:
    """`folder`, holding a copy of empty_store() as its mlflow.db (MLflow adds the Default experiment
    on the first run, as on a new store)."""
    shutil.copyfile(empty_store(), folder / "mlflow.db")
    return folder


def tables_from(template: str) -> None:
    """In the forked child: MLflow creates a new SQLite store's tables by copying `template`'s."""
    import mlflow.store.db.utils as db

    create = db._initialize_tables

    def initialize(engine) -> None:
        if engine.dialect.name != "sqlite":
            return create(engine)
        connection = engine.raw_connection()
        try:
            with sqlite3.connect(template) as source:
                source.backup(connection.driver_connection)
        finally:
            connection.close()

    db._initialize_tables = initialize


def main_in_child(module: str, args: list[str], cwd: str, env: dict[str, str], stdout: str, stderr: str, template: str) -> None:
    """In the forked child: what `python -m MODULE ARGS` in `cwd` with `env` does, output to files."""
    import runpy

    tables_from(template)
    os.chdir(cwd)
    os.environ.clear()
    os.environ.update(env)
    for fd, path in ((1, stdout), (2, stderr)):
        os.dup2(os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC), fd)
    sys.stdout, sys.stderr = open(1, "w", closefd=False), open(2, "w", closefd=False)
    sys.path.insert(0, cwd)  # as `python -m` does
    sys.argv = [module, *args]  # runpy sets argv[0] to the module's file
    try:
        runpy.run_module(module, run_name="__main__", alter_sys=True)
    finally:
        atexit._run_exitfuncs()  # multiprocessing ends its children with os._exit, which skips them
        sys.stdout.flush()
        sys.stderr.flush()


def run_cli(args, cwd: Path, timeout: float = 300, env: dict | None = None, module: str = "bench") -> subprocess.CompletedProcess:
    """`python -m MODULE ARGS` in `cwd`, as a user would type it (in a forked child, see FORKSERVER)."""
    env = {**os.environ, **(env or {})}
    if any(arg.startswith("hydra/launcher=") for arg in args):
        command = [sys.executable, "-m", module, *args]
        return subprocess.run(command, cwd=cwd, capture_output=True, text=True, timeout=timeout, env=env)
    with tempfile.TemporaryDirectory(prefix="bench-cli-") as folder:
        stdout, stderr = os.path.join(folder, "stdout"), os.path.join(folder, "stderr")
        child = FORKSERVER.Process(target=main_in_child, args=(module, list(args), str(cwd), env, stdout, stderr, empty_store()))
        child.start()
        child.join(timeout)
        if child.exitcode is None:
            child.kill()
            child.join()
            raise subprocess.TimeoutExpired([module, *args], timeout)
        return subprocess.CompletedProcess([module, *args], child.exitcode, Path(stdout).read_text(), Path(stderr).read_text())


def assert_same(left: dict, right: dict) -> None:
    """Two dicts of tensors hold the same keys and bit-identical values."""
    assert left.keys() == right.keys()
    for key in left:
        assert torch.equal(left[key], right[key]), key


REQUIRED = os.environ.get("BENCH_REQUIRE_SERVICES") == "1"
SECRET = "s3cret-not-for-params"


def unavailable(service: str, reason: str):
    """Skip a test whose service (PostgreSQL, Chromium, SLURM, Ray) this machine lacks, or fail it
    under BENCH_REQUIRE_SERVICES=1 (.ci/run); the run's last line counts these skips."""
    message = f"{service} unavailable: {reason}"
    if REQUIRED:
        pytest.fail(f"BENCH_REQUIRE_SERVICES=1 but {message}")
    pytest.skip(message)


SKIPPED_SERVICE = re.compile(r"^(?:Skipped: )?(\w+) unavailable: ")


def pytest_unconfigure(config):
    """`make test` runs CI's suite: where a service was missing, its last line (after pytest's
    count) says how many tests that skipped and how to install what CI has."""
    terminalreporter = config.pluginmanager.get_plugin("terminalreporter")
    if terminalreporter is None:
        return
    wanting = collections.Counter()
    for report in terminalreporter.stats.get("skipped", []):
        match = SKIPPED_SERVICE.match(report.longrepr[2] if isinstance(report.longrepr, tuple) else "")
        if match:
            wanting[match.group(1)] += 1
    if wanting:
        counts = ", ".join(f"{service} ({n})" for service, n in wanting.most_common())
        terminalreporter.write_line(
            f"{sum(wanting.values())} tests skipped for want of {counts}: `sudo bash .ci/services.sh` installs them from Debian "
            "as CI does (.ci/run), and BENCH_REQUIRE_SERVICES=1 makes such skips failures", yellow=True, bold=True
        )


def postgres_bin() -> Path | None:
    """The folder holding initdb and pg_ctl: BENCH_PG_BIN, PATH, or Debian's /usr/lib/postgresql/N/bin."""
    candidates = [os.environ.get("BENCH_PG_BIN"), os.path.dirname(shutil.which("initdb") or "")]
    candidates += sorted(glob.glob("/usr/lib/postgresql/*/bin"), key=lambda path: int(Path(path).parent.name), reverse=True)
    for folder in filter(None, candidates):
        if all((Path(folder) / name).is_file() for name in ("initdb", "pg_ctl", "postgres")):
            return Path(folder)
    return None


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@dataclass
class Daemons:
    """Processes started in their own sessions, stopped together; their logs for failure messages."""

    folder: Path
    processes: list = field(default_factory=list)

    def start(self, name: str, command: list[str], env: dict, stop: signal.Signals = signal.SIGTERM) -> None:
        log = open(self.folder / f"{name}.out", "w")
        process = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, env={**os.environ, **env}, start_new_session=True, cwd=self.folder)
        self.processes.append((name, process, log, stop))

    def logs(self) -> str:
        tails = []
        for path in sorted(self.folder.glob("*.out")) + sorted(self.folder.glob("*.log")):
            tails.append(f"--- {path.name}\n" + path.read_text(errors="replace")[-1500:])
        return "\n".join(tails)

    def wait_for(self, what: str, ready, seconds: float = 90) -> None:
        deadline = time.monotonic() + seconds
        while not ready():
            dead = [name for name, process, *_ in self.processes if process.poll() is not None]
            if dead or time.monotonic() > deadline:
                pytest.fail(f"{what} did not come up{' (' + ', '.join(dead) + ' exited)' if dead else ''}:\n{self.logs()}")
            time.sleep(0.3)

    def stop(self) -> None:
        for _, process, _, stop in reversed(self.processes):
            if process.poll() is None:
                os.killpg(process.pid, stop)
        for _, process, log, _ in reversed(self.processes):
            try:
                process.wait(timeout=30)
            except subprocess.TimeoutExpired:
                os.killpg(process.pid, signal.SIGKILL)
                process.wait(timeout=10)
            log.close()


PG_PASSWORD = "alices-password"  # of the role `alice` in the postgres fixture's cluster


@pytest.fixture(scope="session")
def postgres():
    """A PostgreSQL cluster in a temporary folder on a free loopback port: its mlflow database's URI
    (user `bench`, trusted; the role `alice` logs in with PG_PASSWORD).
    PostgreSQL refuses to run as root; as root it runs as BENCH_PG_USER (default `nobody`)."""
    folder_bin = postgres_bin()
    if folder_bin is None:
        unavailable("PostgreSQL", "PostgreSQL is not installed (no initdb/pg_ctl on PATH or in /usr/lib/postgresql/*/bin): apt-get install -y postgresql, or run .ci/services.sh")
    try:
        import psycopg
    except ImportError:
        unavailable("PostgreSQL", "psycopg is not installed: pip install -e '.[server]'")
    folder = Path(tempfile.mkdtemp(prefix="bench-pg-"))
    as_user: list[str] = []
    if os.geteuid() == 0:
        user = os.environ.get("BENCH_PG_USER", "nobody")
        shutil.chown(folder, user)
        as_user = ["runuser", "-u", user, "--"]
    port, data = free_port(), folder / "data"

    def pg(*args, timeout=120):
        return subprocess.run([*as_user, *args], cwd=folder, capture_output=True, text=True, timeout=timeout, check=True)

    try:
        pg(str(folder_bin / "initdb"), "-D", str(data), "-U", "bench", "-A", "trust", "-E", "UTF8", "--no-sync")
        hba = data / "pg_hba.conf"  # its first matching line decides: `alice` logs in by password (tests of a refused login)
        hba.write_text(f"host all alice 127.0.0.1/32 scram-sha-256\n{hba.read_text()}")
        options = f"-p {port} -k {folder} -c listen_addresses=127.0.0.1 -c fsync=off -c full_page_writes=off"
        pg(str(folder_bin / "pg_ctl"), "-D", str(data), "-o", options, "-l", str(folder / "postgres.log"), "-w", "-t", "60", "start")
    except subprocess.CalledProcessError as error:
        shutil.rmtree(folder, ignore_errors=True)
        unavailable("PostgreSQL", f"PostgreSQL would not start: {error.stderr.strip()[-500:]}")
    try:
        with psycopg.connect(f"postgresql://bench@127.0.0.1:{port}/postgres", autocommit=True) as connection:
            connection.execute("CREATE DATABASE mlflow")
            connection.execute(f"CREATE ROLE alice LOGIN PASSWORD '{PG_PASSWORD}'")
        yield f"postgresql://bench@127.0.0.1:{port}/mlflow"
    finally:
        subprocess.run([*as_user, str(folder_bin / "pg_ctl"), "-D", str(data), "-m", "immediate", "-w", "stop"], cwd=folder, capture_output=True, timeout=60)
        shutil.rmtree(folder, ignore_errors=True)


# `mlflow server` without its job runner (MLflow 3's server jobs, which bench does not use): with it,
# each server starts 7 Huey consumer processes: 47 s of CPU by 20 s after /health here, against 11 s.
MLFLOW_SERVER_ENV = {"MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false"}


@pytest.fixture(scope="session")
def server(postgres, tmp_path_factory):
    """`mlflow server` on PostgreSQL, listening on loopback, artifacts proxied to a folder: (url, artifacts)."""
    folder = tmp_path_factory.mktemp("mlflow-server")
    artifacts, port = folder / "artifacts", free_port()
    command = [sys.executable, "-m", "mlflow", "server", "--backend-store-uri", postgres, "--artifacts-destination", str(artifacts)]
    command += ["--host", "127.0.0.1", "--port", str(port), "--workers", "1"]
    url = f"http://127.0.0.1:{port}"
    daemons = Daemons(folder)
    try:
        daemons.start("server", command, MLFLOW_SERVER_ENV, stop=signal.SIGKILL)  # its data is thrown away; SIGTERM takes ~10 s
        daemons.wait_for("mlflow server", lambda: healthy(url), seconds=180)  # the first start creates the schema: ~30 s here
        yield url, artifacts
    finally:
        daemons.stop()


def healthy(url: str) -> bool:
    try:
        urllib.request.urlopen(url + "/health", timeout=2).close()
        return True
    except OSError:
        return False


def rest(url: str, endpoint: str, body: dict | None = None, **query) -> dict:
    """One call to MLflow's REST API (GET with a query, or POST with a JSON body)."""
    address = f"{url}/api/2.0/mlflow/{endpoint}" + (f"?{urllib.parse.urlencode(query)}" if query else "")
    data = None if body is None else json.dumps(body).encode()
    request = urllib.request.Request(address, data=data, headers={"Content-Type": "application/json"})
    with urllib.request.urlopen(request, timeout=30) as response:
        return json.load(response)


def sweep_on_server(url: str, stdout: str, expected: int, artifacts: Path | None = None, experiment: str = "bench") -> tuple[str, list[dict]]:
    """The sweep a CLI run printed, as the server has it: (sweep id, its job runs). Checks the parent
    run, each job's parent link, its tracking.uri param, that no credential reached a param or tag,
    and, with `artifacts` (the server's --artifacts-destination), each FINISHED run's curves and
    artifacts, which went through the server and to no local file."""
    sweep_id = next(line.split()[1].rstrip(":") for line in stdout.splitlines() if line.startswith("sweep "))
    experiment = rest(url, "experiments/get-by-name", experiment_name=experiment)["experiment"]["experiment_id"]
    runs = rest(url, "runs/search", {"experiment_ids": [experiment], "filter": f"tags.sweep_id = '{sweep_id}'"})["runs"]
    tags = {run["info"]["run_id"]: {tag["key"]: tag["value"] for tag in run["data"].get("tags", [])} for run in runs}
    (parent,) = [run for run in runs if tags[run["info"]["run_id"]].get("sweep_parent") == "true"]
    jobs = [run for run in runs if run is not parent]
    assert len(jobs) == expected, [tags[run["info"]["run_id"]] for run in jobs]
    with initialize_config_dir(config_dir=config_dir(), version_base="1.3"):
        cfg = compose(config_name="config")
    steps, horizon = list(range(1, cfg.data.seq_len)), list(range(1, cfg.eval.horizon + 1))
    for run in jobs:
        run_id = run["info"]["run_id"]
        run["data"]["params"] = params = {param["key"]: param["value"] for param in run["data"]["params"]}
        assert tags[run_id]["mlflow.parentRunId"] == parent["info"]["run_id"] and params["tracking.uri"] == url
        assert not [key for key, value in {**params, **tags[run_id]}.items() if SECRET in value], "a credential reached MLflow"
        if artifacts is None or run["info"]["status"] != "FINISHED":
            continue
        curve = rest(url, "metrics/get-history", run_id=run_id, metric_key="test/mse_t")["metrics"]
        assert sorted(point["step"] for point in curve) == steps
        assert sorted(point["step"] for point in rest(url, "metrics/get-history", run_id=run_id, metric_key="rollout/mse_h")["metrics"]) == horizon
        listed = {item["path"] for item in rest(url, "artifacts/list", run_id=run_id, path="curves")["files"]}
        assert "curves/mse_t.csv" in listed
        assert (artifacts / experiment / run_id / "artifacts" / "curves" / "mse_t.csv").is_file()
    return sweep_id, jobs
