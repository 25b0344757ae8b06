"""One run trained by several processes (bench.run.ranks): Lightning's DDP on CPU with gloo."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time

import pytest
from mlflow.tracking import MlflowClient

from bench.errors import ConfigError
from bench.run import ranks
from conftest import JOB_QUICK, LOGGED, QUICK, run_cli, store_in

pytestmark = pytest.mark.xdist_group("test_ddp")  # its module fixtures are made once: one pytest-xdist worker runs the whole file

DDP = ["trainer.strategy=ddp", "trainer.devices=2", "trainer.accelerator=cpu", "threads=1"]
EPOCHS = [arg for arg in QUICK if not arg.startswith("trainer.max_epochs")] + ["trainer.max_epochs=3"]  # a kill lands between checkpoints


def runs(workdir):
    client = MlflowClient(tracking_uri=f"sqlite:///{workdir / 'mlflow.db'}")
    return client, client.search_runs([client.get_experiment_by_name("bench").experiment_id])


LAUNCHER_KEYS = ("SLURM_JOB_ID", "SLURM_STEP_ID", "SLURM_NTASKS", "SLURM_PROCID", "SLURM_RESTART_COUNT", "TORCHELASTIC_RUN_ID",
                 "TORCHELASTIC_USE_AGENT_STORE", "TORCHELASTIC_RESTART_COUNT", "MASTER_ADDR", "MASTER_PORT", "RANK", "LOCAL_RANK",
                 "JSM_NAMESPACE_RANK", "NODE_RANK", ranks.LAUNCH, ranks.WAIT)  # fmt: skip


@pytest.fixture
def launcher(monkeypatch):
    """A clean launcher environment: the test sets what a launcher would."""
    for key in LAUNCHER_KEYS:
        monkeypatch.setenv(key, "")  # recorded, so that teardown restores what launch_token sets too
        monkeypatch.delenv(key)
    return monkeypatch


def test_a_requeued_slurm_job_is_a_new_launch(launcher):
    """A requeue keeps SLURM_JOB_ID and the step id; its restart count names the new launch."""
    for key, value in {"SLURM_JOB_ID": "7", "SLURM_STEP_ID": "0", "SLURM_NTASKS": "2", "SLURM_PROCID": "1"}.items():
        launcher.setenv(key, value)
    first = ranks.launch_token()
    launcher.setenv("SLURM_RESTART_COUNT", "1")
    assert ranks.launch_token() != first


def test_torchrun_ranks_share_a_token_that_each_launch_draws_anew(launcher):
    """torchrun without --rdzv-id says TORCHELASTIC_RUN_ID=none on every launch: rank zero draws the
    token into the agent's store, the other ranks read it; a relaunch (a new agent, a new store)
    draws another. A rank whose rank zero never writes is told so within BENCH_PLAN_WAIT_S."""
    from torch.distributed import TCPStore

    tokens = []
    for _ in range(2):  # two launches of the same command
        agent = TCPStore("127.0.0.1", 0, is_master=True, wait_for_workers=False)  # what torchrun's agent hosts
        for key, value in {"TORCHELASTIC_RUN_ID": "none", "TORCHELASTIC_USE_AGENT_STORE": "True", "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(agent.port)}.items():
            launcher.setenv(key, value)
        seen = []
        for rank in (0, 1):
            launcher.setenv("RANK", str(rank))
            ranks.torchrun_token.cache_clear()  # each rank is its own process
            seen.append(ranks.launch_token())
        assert seen[0] == seen[1]
        tokens.append(seen[0])
    assert tokens[0] != tokens[1]
    agent = TCPStore("127.0.0.1", 0, is_master=True, wait_for_workers=False)
    launcher.setenv("MASTER_PORT", str(agent.port))
    launcher.setenv(ranks.WAIT, "0.5")
    launcher.setenv(ranks.LAUNCH, "left-over")  # a caller's BENCH_LAUNCH does not name a torchrun launch
    with pytest.raises(ConfigError, match="no launch token from torchrun's store .* BENCH_PLAN_WAIT_S"):
        ranks.launch_token()  # rank 1, and no rank zero


def test_torchrun_without_a_store_needs_a_launch_name(launcher):
    """With the agent's store turned off and no --rdzv-id, nothing names the launch: one line naming
    the fix, and BENCH_LAUNCH when given."""
    for key, value in {"TORCHELASTIC_RUN_ID": "none", "TORCHELASTIC_USE_AGENT_STORE": "False", "RANK": "1"}.items():
        launcher.setenv(key, value)
    with pytest.raises(ConfigError, match="pass --rdzv-id with a value unique to the launch, or set BENCH_LAUNCH"):
        ranks.launch_token()
    launcher.setenv(ranks.LAUNCH, "job-42")
    ranks.torchrun_token.cache_clear()
    assert ranks.launch_token() == "job-42"


def test_a_launcher_that_names_no_launch_is_refused_on_the_first_rank_beside_zero(launcher):
    launcher.setenv("JSM_NAMESPACE_RANK", "1")
    with pytest.raises(ConfigError, match="set BENCH_LAUNCH to one value per launch"):
        ranks.launch_token()


def test_a_rank_never_takes_another_launchs_plan_and_waits_for_rank_zero_bounded(launcher, tmp_path):
    """The plan the launch before left (killed before it could withdraw it) is not this launch's:
    the rank waits, at most BENCH_PLAN_WAIT_S for rank zero to show itself, then says so in one
    line; while rank zero says it waits for the configuration's lock, the rank waits along."""
    checkpoints = tmp_path / "checkpoints" / "abc"
    launcher.setenv("RANK", "1")
    launcher.setenv(ranks.WAIT, "0.5")
    launcher.setenv(ranks.LAUNCH, "old")
    ranks.publish(checkpoints, "run-of-the-old-launch", None)
    launcher.setenv(ranks.LAUNCH, "new")
    started = time.monotonic()
    with pytest.raises(ConfigError, match="waited 0 s for rank 0's plan for config_hash abc .* BENCH_PLAN_WAIT_S"):
        ranks.await_plan(checkpoints, poll_s=0.05)
    assert time.monotonic() - started < 5

    ranks.publish(checkpoints, None, None, waiting=True)  # rank zero of the new launch waits for the lock

    def decide():
        time.sleep(1.0)  # past the bound
        ranks.publish(checkpoints, "the-run", None)

    import threading

    threading.Thread(target=decide).start()
    assert ranks.await_plan(checkpoints, poll_s=0.05)["run_id"] == "the-run"
    ranks.withdraw(checkpoints)  # rank zero, once the ranks have read it
    assert not ranks.plan_file(checkpoints).exists()


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    """The run the kill tests below resume, trained by Lightning's launcher without a kill (a first
    run: its ranks start on a new store)."""
    folder = tmp_path_factory.mktemp("uninterrupted")
    result = subprocess.run([sys.executable, "-m", "bench", "model=afa", *EPOCHS, *DDP], cwd=folder, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    _, (run,) = runs(folder)
    return run


def started_until_its_first_checkpoint(command: list[str], workdir) -> subprocess.Popen:
    """`command` started in a session of its own, returned once it has written last.ckpt (a kill then
    lands between checkpoints)."""
    process = subprocess.Popen(command, cwd=workdir, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.monotonic() + 240
    while not list(workdir.glob("checkpoints/*/last.ckpt")) and time.monotonic() < deadline:
        assert process.poll() is None, "the run ended before it could be killed"
        time.sleep(0.05)
    time.sleep(0.5)  # let the checkpoint write complete
    return process


def test_ddp_trains_one_run_that_rank_zero_logs_resumes_and_scores_once(workdir, tmp_path_factory, uninterrupted):
    """Lightning starts rank 1 by running the command again; it must neither wait for the lock rank
    zero holds (the deadlock this guards) nor open a run of its own. kill -9 of rank zero ends rank
    1 too, and the rerun resumes the one run on both ranks, to the test error of the run trained
    without a kill. The test split is scored once, whole, by rank zero: bench.evaluate of the
    logged model in one process gives the same figures."""
    command = [sys.executable, "-m", "bench", "model=afa", *EPOCHS, *DDP, *LOGGED]  # bench.evaluate loads its model
    process = started_until_its_first_checkpoint(command, store_in(workdir))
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
    assert run.data.metrics["test/mse"] == pytest.approx(uninterrupted.data.metrics["test/mse"], abs=1e-6)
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
    result = subprocess.run(command, cwd=store_in(workdir), capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    _, everything = runs(workdir)
    jobs = [run for run in everything if run.data.tags.get("sweep_parent") != "true"]
    assert sorted(run.data.tags["seed"] for run in jobs) == ["0", "1"] and len(everything) == 3
    assert all(run.info.status == "FINISHED" and run.data.tags["train_processes"] == "2" for run in jobs)


def kill_tree(pid: int) -> None:
    """kill -9 of a process and all its descendants (torchrun starts each rank in a session of its own)."""
    tree = [pid]
    for parent in tree:
        tree += [int(child) for child in subprocess.run(["pgrep", "-P", str(parent)], capture_output=True, text=True).stdout.split()]
    for member in tree:
        with contextlib.suppress(ProcessLookupError):
            os.kill(member, signal.SIGKILL)


def test_a_torchrun_launch_killed_and_run_again_resumes_on_every_rank(workdir, uninterrupted):
    """torchrun without --standalone (TORCHELASTIC_RUN_ID=none on every launch): the killed launch
    leaves its plan behind, and the relaunch's rank 1 took it for its own (it started fresh while
    rank 0 resumed, then crashed). Each launch's plan is its own now: the same command again resumes
    the one run on both ranks, to the test error of the run Lightning's launcher trained without a
    kill, and the finished run leaves no plan behind."""
    import socket

    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    command = [sys.executable, "-m", "torch.distributed.run", "--nproc-per-node=2", f"--master-port={port}", "-m", "bench", "model=afa", *EPOCHS, *DDP]
    process = started_until_its_first_checkpoint(command, store_in(workdir))
    kill_tree(process.pid)  # the agent and both ranks, as a node that goes away
    process.wait()
    client, (killed,) = runs(workdir)
    assert killed.info.status == "RUNNING"
    assert list(workdir.glob("checkpoints/*.plan.json")), "the killed launch left its plan"

    relaunch = subprocess.Popen(command, cwd=workdir, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)
    try:
        output, _ = relaunch.communicate(timeout=300)
    except subprocess.TimeoutExpired:
        kill_tree(relaunch.pid)
        output, _ = relaunch.communicate()
        pytest.fail(f"the relaunch hung: {output[-3000:]}")
    assert relaunch.returncode == 0, output[-3000:]
    assert "resuming MLflow run" in output and output.count("results: model=afa") == 1
    _, (run,) = runs(workdir)
    assert run.info.status == "FINISHED" and run.data.tags["train_processes"] == "2" and run.data.tags["stopped_step"] == "6"
    assert run.data.metrics["test/mse"] == pytest.approx(uninterrupted.data.metrics["test/mse"], abs=1e-6)
    assert not list(workdir.glob("checkpoints/*.plan.json"))
