"""A shared MLflow server on PostgreSQL, for real: a throwaway PostgreSQL cluster and `mlflow server`
on loopback (conftest's fixtures, shared with tests/test_clusters.py), a parallel sweep with
tracking=server, and every run and curve checked through MLflow's REST API (not through the client
the harness used to write them).

Needs PostgreSQL's binaries (initdb, pg_ctl: Debian's `postgresql` package, which .ci/services.sh
installs) and psycopg (`.[server]`, also in `.[test]`). Without them the tests are skipped with the
reason, unless BENCH_REQUIRE_SERVICES=1 (set by .ci/run): then they fail.
"""

from __future__ import annotations

import re
import shutil
import time
from pathlib import Path

import pytest
import sqlalchemy

from bench.config.paths import config_dir
from bench.run.app import prepare
from bench.errors import ConfigError
from bench.tracking.uris import check_uri
from conftest import JOB_QUICK, LOGGED, PG_PASSWORD, SECRET, free_port, rest, run_cli, sweep_on_server

pytestmark = pytest.mark.xdist_group("server")  # the session's PostgreSQL and MLflow server: one worker starts them for this file and test_clusters.py


@pytest.fixture(scope="module")
def server_sweep(server, tmp_path_factory):
    """Two jobs, two at a time, with tracking=server and the URI and credentials from the environment."""
    url, _ = server
    workdir = tmp_path_factory.mktemp("server-sweep")
    env = {"MLFLOW_TRACKING_URI": url, "MLFLOW_TRACKING_USERNAME": "alice", "MLFLOW_TRACKING_PASSWORD": SECRET}
    args = ["-m", "tracking=server", "model=afa", "model.num_gu=1,2", "seed=0", "hydra/launcher=joblib", "hydra.launcher.n_jobs=2", *JOB_QUICK, *LOGGED]
    started = time.perf_counter()
    result = run_cli(args, workdir, timeout=300, env=env)
    return workdir, result, time.perf_counter() - started


def test_parallel_sweep_reaches_the_server(server, server_sweep):
    url, artifacts = server
    workdir, result, seconds = server_sweep
    assert result.returncode == 0, result.stderr[-3000:]
    print(f"server sweep: 2 jobs in {seconds:.1f} s")
    sweep_id, jobs = sweep_on_server(url, result.stdout, expected=2, artifacts=artifacts)
    assert all(run["info"]["status"] == "FINISHED" for run in jobs)
    assert not (workdir / "mlflow.db").exists() and not (workdir / "mlruns").exists()
    assert (workdir / "reports" / sweep_id / "report.md").is_file()  # the report is built from the server's runs


def test_credentials_in_the_uri_stay_out_of_messages(server):
    """http://user:password@host works for the reachability check, and its error never shows the password."""
    url, _ = server
    check_uri(url.replace("http://", f"http://alice:{SECRET}@"))
    with pytest.raises(ConfigError) as error:
        check_uri(f"http://alice:{SECRET}@127.0.0.1:{free_port()}")
    assert SECRET not in str(error.value)


@pytest.mark.parametrize(
    "login, database, line",
    [
        ("alice:wrong", "mlflow", r"the server refused the login \(.*password authentication failed for user \"alice\".*\): check the user and password"),
        ("nobody", "mlflow", r"the server refused the login \(.*role \"nobody\" does not exist.*\): check the user and password"),
        (f"alice:{PG_PASSWORD}", "nosuchdb", r"the server has no database nosuchdb \(.*\): create it \(createdb -h 127.0.0.1 -p \d+ nosuchdb\)"),
    ],
    ids=["wrong password", "unknown role", "no such database"],
)
def test_a_database_that_refuses_says_why_in_one_line(postgres, workdir, make_cfg, login, database, line):
    """A refused login and a missing database: one line naming the URI (password hidden) and the fix,
    quickly, with nothing written; the right login to a database that exists passes."""
    url = sqlalchemy.engine.make_url(postgres)
    host = f"{url.host}:{url.port}"
    check_uri(f"postgresql://alice:{PG_PASSWORD}@{host}/mlflow")
    started = time.monotonic()
    with pytest.raises(ConfigError) as error:
        prepare(make_cfg([f"tracking.uri=postgresql://{login}@{host}/{database}"]))
    message = str(error.value)
    assert re.search(line, message) and "\n" not in message and PG_PASSWORD not in message and "wrong" not in message, message
    assert message.startswith(f"tracking.uri=postgresql://{login.split(':')[0]}{':***' if ':' in login else ''}@{host}/{database}")
    assert time.monotonic() - started < 30
    assert list(workdir.iterdir()) == []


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
    evaluated = run_cli([run_id], tmp_path, env=env, module="bench.evaluate")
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
