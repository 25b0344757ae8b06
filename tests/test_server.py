"""A shared MLflow server on PostgreSQL, for real: a throwaway PostgreSQL cluster and `mlflow server`
on loopback, a parallel sweep with tracking=server, and every run and curve checked through
MLflow's REST API (not through the client the harness used to write them).

Needs PostgreSQL's binaries (initdb, pg_ctl: Debian's `postgresql` package, which .ci/services.sh
installs) and psycopg (`.[server]`, also in `.[test]`). Without them the tests are skipped with the
reason, unless BENCH_REQUIRE_SERVICES=1 (set by .ci/run): then they fail.
"""

from __future__ import annotations

import glob
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.parse
import urllib.request
from pathlib import Path

import pytest

from bench.app import config_dir
from bench.errors import ConfigError
from bench.tracking import check_uri
from conftest import QUICK, run_cli

REQUIRED = os.environ.get("BENCH_REQUIRE_SERVICES") == "1"
SECRET = "s3cret-not-for-params"
JOB_QUICK = [*QUICK, "trainer.limit_train_batches=1", "data.num_sequences.test=32"]


def unavailable(reason: str):
    if REQUIRED:
        pytest.fail(f"BENCH_REQUIRE_SERVICES=1 but {reason}")
    pytest.skip(reason)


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


@pytest.fixture(scope="module")
def postgres():
    """A PostgreSQL cluster in a temporary folder on a free loopback port: its mlflow database's URI.
    PostgreSQL refuses to run as root; as root it runs as BENCH_PG_USER (default `nobody`)."""
    folder_bin = postgres_bin()
    if folder_bin is None:
        unavailable("PostgreSQL is not installed (no initdb/pg_ctl on PATH or in /usr/lib/postgresql/*/bin): apt-get install -y postgresql, or run .ci/services.sh")
    try:
        import psycopg
    except ImportError:
        unavailable("psycopg is not installed: pip install -e '.[server]'")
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
        options = f"-p {port} -k {folder} -c listen_addresses=127.0.0.1 -c fsync=off -c full_page_writes=off"
        pg(str(folder_bin / "pg_ctl"), "-D", str(data), "-o", options, "-l", str(folder / "postgres.log"), "-w", "-t", "60", "start")
    except subprocess.CalledProcessError as error:
        shutil.rmtree(folder, ignore_errors=True)
        unavailable(f"PostgreSQL would not start: {error.stderr.strip()[-500:]}")
    try:
        with psycopg.connect(f"postgresql://bench@127.0.0.1:{port}/postgres", autocommit=True) as connection:
            connection.execute("CREATE DATABASE mlflow")
        yield f"postgresql://bench@127.0.0.1:{port}/mlflow"
    finally:
        subprocess.run([*as_user, str(folder_bin / "pg_ctl"), "-D", str(data), "-m", "immediate", "-w", "stop"], cwd=folder, capture_output=True, timeout=60)
        shutil.rmtree(folder, ignore_errors=True)


@pytest.fixture(scope="module")
def server(postgres, tmp_path_factory):
    """`mlflow server` on PostgreSQL, listening on loopback, artifacts proxied to a folder: (url, artifacts)."""
    folder = tmp_path_factory.mktemp("mlflow-server")
    artifacts, port = folder / "artifacts", free_port()
    command = [sys.executable, "-m", "mlflow", "server", "--backend-store-uri", postgres, "--artifacts-destination", str(artifacts)]
    command += ["--host", "127.0.0.1", "--port", str(port), "--workers", "1"]
    log = open(folder / "server.log", "w")
    process = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 180  # the first start creates the schema: ~30 s here, not a fixed sleep
        while True:
            try:
                urllib.request.urlopen(url + "/health", timeout=2).close()
                break
            except OSError:
                if process.poll() is not None or time.monotonic() > deadline:
                    pytest.fail(f"mlflow server did not come up: {(folder / 'server.log').read_text()[-3000:]}")
                time.sleep(0.5)
        yield url, artifacts
    finally:
        os.killpg(process.pid, signal.SIGTERM)  # the server and its workers; its data is thrown away
        try:
            process.wait(timeout=3)
        except subprocess.TimeoutExpired:
            os.killpg(process.pid, signal.SIGKILL)
            process.wait(timeout=10)
        log.close()


def rest(url: str, endpoint: str, body: dict | None = None, **query) -> dict:
    """One call to MLflow's REST API (GET with a query, or POST with a JSON body)."""
    address = f"{url}/api/2.0/mlflow/{endpoint}" + (f"?{urllib.parse.urlencode(query)}" if query else "")
    data = None if body is None else json.dumps(body).encode()
    request = urllib.request.Request(address, data=data, headers={"Content-Type": "application/json"})
    with urllib.request.urlopen(request, timeout=30) as response:
        return json.load(response)


@pytest.fixture(scope="module")
def server_sweep(server, tmp_path_factory):
    """Two jobs, two at a time, with tracking=server and the URI and credentials from the environment."""
    url, _ = server
    workdir = tmp_path_factory.mktemp("server-sweep")
    env = {"MLFLOW_TRACKING_URI": url, "MLFLOW_TRACKING_USERNAME": "alice", "MLFLOW_TRACKING_PASSWORD": SECRET}
    args = ["-m", "tracking=server", "model=afa", "model.num_gu=1,2", "seed=0", "hydra/launcher=joblib", "hydra.launcher.n_jobs=2", *JOB_QUICK]
    started = time.perf_counter()
    result = run_cli(args, workdir, timeout=300, env=env)
    return workdir, result, time.perf_counter() - started


def test_parallel_sweep_reaches_the_server(server, server_sweep, make_cfg):
    url, artifacts = server
    workdir, result, seconds = server_sweep
    assert result.returncode == 0, result.stderr[-3000:]
    print(f"server sweep: 2 jobs in {seconds:.1f} s")
    sweep_id = next(line.split()[1].rstrip(":") for line in result.stdout.splitlines() if line.startswith("sweep "))
    experiment = rest(url, "experiments/get-by-name", experiment_name="bench")["experiment"]
    runs = rest(url, "runs/search", {"experiment_ids": [experiment["experiment_id"]], "filter": f"tags.sweep_id = '{sweep_id}'"})["runs"]
    tags = {run["info"]["run_id"]: {tag["key"]: tag["value"] for tag in run["data"].get("tags", [])} for run in runs}
    (parent,) = [run for run in runs if tags[run["info"]["run_id"]].get("sweep_parent") == "true"]
    jobs = [run for run in runs if run is not parent]
    assert parent["info"]["status"] == "FINISHED" and len(jobs) == 2
    cfg = make_cfg(JOB_QUICK)
    steps, horizon = list(range(1, cfg.data.seq_len)), list(range(1, cfg.eval.horizon + 1))
    for run in jobs:
        run_id = run["info"]["run_id"]
        params = {param["key"]: param["value"] for param in run["data"]["params"]}
        assert run["info"]["status"] == "FINISHED" and tags[run_id]["mlflow.parentRunId"] == parent["info"]["run_id"]
        assert params["tracking.uri"] == url
        assert not [key for key, value in {**params, **tags[run_id]}.items() if SECRET in value], "a credential reached MLflow"
        curve = rest(url, "metrics/get-history", run_id=run_id, metric_key="test/mse_t")["metrics"]
        assert sorted(point["step"] for point in curve) == steps
        assert sorted(point["step"] for point in rest(url, "metrics/get-history", run_id=run_id, metric_key="rollout/mse_h")["metrics"]) == horizon
        # Artifacts went through the server to its --artifacts-destination, none to the job's folder.
        listed = {item["path"] for item in rest(url, "artifacts/list", run_id=run_id, path="curves")["files"]}
        assert "curves/mse_t.csv" in listed
        assert (artifacts / experiment["experiment_id"] / run_id / "artifacts" / "curves" / "mse_t.csv").is_file()
    assert not (workdir / "mlflow.db").exists() and not (workdir / "mlruns").exists()
    assert (workdir / "reports" / sweep_id / "report.md").is_file()  # the report is built from the server's runs


def test_credentials_in_the_uri_stay_out_of_messages(server):
    """http://user:password@host works for the reachability check, and its error never shows the password."""
    url, _ = server
    check_uri(url.replace("http://", f"http://alice:{SECRET}@"))
    with pytest.raises(ConfigError) as error:
        check_uri(f"http://alice:{SECRET}@127.0.0.1:{free_port()}")
    assert SECRET not in str(error.value)


def test_committed_tracking_configs_hold_no_credentials():
    """tracking=server takes its URI from MLFLOW_TRACKING_URI (loopback by default), never a password."""
    server_yaml = (Path(config_dir()) / "tracking" / "server.yaml").read_text()
    assert "${oc.env:MLFLOW_TRACKING_URI,http://127.0.0.1:5000}" in server_yaml
    for path in Path(config_dir()).rglob("*.yaml"):
        text = path.read_text()
        assert "PASSWORD=" not in text and not any("://" in word and "@" in word for word in text.split()), path


def test_a_logged_model_is_evaluated_again_from_the_server_alone(server, server_sweep, tmp_path):
    """`python -m bench.evaluate RUN_ID` in another folder, with the training's checkpoints deleted:
    the model comes from the server, and on the same test split it scores the same test/mse."""
    url, _ = server
    workdir, result, _ = server_sweep
    assert result.returncode == 0, result.stderr[-3000:]
    shutil.rmtree(workdir / "checkpoints")
    experiment = rest(url, "experiments/get-by-name", experiment_name="bench")["experiment"]
    assert {tag["key"]: tag["value"] for tag in experiment["tags"]}["mlflow.experimentKind"] == "custom_model_development"
    runs = rest(url, "runs/search", {"experiment_ids": [experiment["experiment_id"]], "filter": "tags.model = 'afa'"})["runs"]
    source = next(run for run in runs if run["info"]["status"] == "FINISHED")
    run_id = source["info"]["run_id"]
    env = {"MLFLOW_TRACKING_URI": url}
    evaluated = subprocess.run([sys.executable, "-m", "bench.evaluate", run_id], cwd=tmp_path, capture_output=True, text=True, timeout=300, env={**os.environ, **env})
    assert evaluated.returncode == 0, evaluated.stderr[-3000:]
    assert not (tmp_path / "checkpoints").exists()
    again = rest(url, "runs/search", {"experiment_ids": [experiment["experiment_id"]], "filter": f"tags.evaluates_run = '{run_id}'"})["runs"]
    assert len(again) == 1 and again[0]["info"]["status"] == "FINISHED"
    metrics = {run["info"]["run_id"]: {m["key"]: m["value"] for m in run["data"]["metrics"]} for run in (source, again[0])}
    first, second = metrics[run_id]["test/mse"], metrics[again[0]["info"]["run_id"]]["test/mse"]
    print(f"test/mse trained {first:.6g}, evaluated again from the server {second:.6g}")
    assert second == pytest.approx(first, rel=1e-6)
    inputs = again[0]["inputs"]["dataset_inputs"]
    assert [i["tags"][0]["value"] for i in inputs] == ["test"] and inputs[0]["dataset"]["name"] == "minimal"
