"""One run trained by several processes (bench.run.ranks): Lightning's DDP on CPU with gloo."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest
from mlflow.tracking import MlflowClient

from conftest import JOB_QUICK, QUICK, run_cli

DDP = ["trainer.strategy=ddp", "trainer.devices=2", "trainer.accelerator=cpu", "threads=1"]
EPOCHS = [arg for arg in QUICK if not arg.startswith("trainer.max_epochs")] + ["trainer.max_epochs=3"]  # a kill lands between checkpoints


def runs(workdir):
    client = MlflowClient(tracking_uri=f"sqlite:///{workdir / 'mlflow.db'}")
    return client, client.search_runs([client.get_experiment_by_name("bench").experiment_id])


def test_ddp_trains_one_run_that_rank_zero_logs_resumes_and_scores_once(workdir, tmp_path_factory):
    """Lightning starts rank 1 by running the command again; it must neither wait for the lock rank
    zero holds (the deadlock this guards) nor open a run of its own. kill -9 of rank zero ends rank
    1 too, and the rerun resumes the one run on both ranks. The test split is scored once, whole,
    by rank zero: bench.evaluate of the logged model in one process gives the same figures."""
    command = [sys.executable, "-m", "bench", "model=afa", *EPOCHS, *DDP]
    process = subprocess.Popen(command, cwd=workdir, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.monotonic() + 240
    while not list(workdir.glob("checkpoints/*/last.ckpt")) and time.monotonic() < deadline:
        assert process.poll() is None, "the run ended before it could be killed"
        time.sleep(0.05)
    time.sleep(0.5)  # let the checkpoint write complete
    os.kill(process.pid, signal.SIGKILL)
    process.wait()
    deadline = time.monotonic() + 60  # rank 1 sees gloo's connection close and exits
    while subprocess.run(["pgrep", "-g", str(process.pid)], capture_output=True).returncode == 0 and time.monotonic() < deadline:
        time.sleep(0.2)
    assert subprocess.run(["pgrep", "-g", str(process.pid)], capture_output=True).returncode != 0, "rank 1 outlived rank zero's kill"
    client, (killed,) = runs(workdir)
    assert killed.info.status == "RUNNING"

    result = subprocess.run(command, cwd=workdir, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    output = result.stdout + result.stderr
    assert "resuming MLflow run" in output and output.count("results: model=afa") == 1
    assert "All distributed processes registered. Starting with 2 processes" in output
    _, (run,) = runs(workdir)
    assert run.info.status == "FINISHED" and run.data.tags["train_processes"] == "2" and run.data.tags["stopped_step"] == "6"
    # 128 sequences, 32 a batch: each rank takes 2 of the 4 batches an epoch, 3 epochs are 6 steps of 64 sequences
    (folder,) = (workdir / "checkpoints").glob("*/")
    assert sorted(path.name for path in folder.iterdir()) == ["best.ckpt", "last.ckpt"]

    alone_dir = tmp_path_factory.mktemp("alone")
    alone = run_cli(["model=afa", *QUICK, "threads=1"], alone_dir)
    assert alone.returncode == 0, alone.stderr[-3000:]
    _, (single,) = runs(alone_dir)
    assert single.data.metrics.keys() == run.data.metrics.keys() and single.data.tags["train_processes"] == "1"

    again = run_cli([run.info.run_id], workdir, module="bench.evaluate")
    assert again.returncode == 0, again.stderr[-3000:]
    (evaluated,) = client.search_runs([run.info.experiment_id], f"tags.evaluates_run = '{run.info.run_id}'")
    for key in ("test/mse", "rollout/mse", "cf/mse"):
        assert evaluated.data.metrics[key] == pytest.approx(run.data.metrics[key], rel=1e-5), key


def test_ddp_in_a_multirun_trains_each_job_once(workdir):
    """Lightning's launcher reruns sys.argv, which in a multirun is the whole sweep, and leaves
    LOCAL_RANK in the environment, after which the next job's fit would start no rank 1 and wait
    for it forever (bench.run.ranks.launching)."""
    command = [sys.executable, "-m", "bench", "-m", "model=afa", "seed=0,1", *JOB_QUICK, *DDP]
    result = subprocess.run(command, cwd=workdir, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    _, everything = runs(workdir)
    jobs = [run for run in everything if run.data.tags.get("sweep_parent") != "true"]
    assert sorted(run.data.tags["seed"] for run in jobs) == ["0", "1"] and len(everything) == 3
    assert all(run.info.status == "FINISHED" and run.data.tags["train_processes"] == "2" for run in jobs)
