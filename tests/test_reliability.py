"""Idempotent reruns, resume after kill -9, determinism, non-finite losses."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest
import torch
from filelock import FileLock
from lightning.pytorch.callbacks import Timer
from mlflow.tracking import MlflowClient

from bench.run.app import prepare, task_of
from bench.run.cores import SharedCores
from bench.run.fitting import fit
from bench.tracking import store as tracking
from conftest import JOB_QUICK, QUICK, run_cli, store_in

# Three short epochs, so that a kill can land after a checkpoint and before the end.
EPOCHS = [arg for arg in QUICK if not arg.startswith("trainer.max_epochs")] + ["trainer.max_epochs=3"]


def runs(workdir):
    client = MlflowClient(tracking_uri=f"sqlite:///{workdir / 'mlflow.db'}")
    experiment = client.get_experiment_by_name("bench")
    return client.search_runs([experiment.experiment_id]) if experiment else []


def test_finished_config_is_skipped_unless_forced(workdir):
    first = run_cli(["model=copylast", *QUICK], workdir)
    assert first.returncode == 0, first.stderr[-2000:]
    again = run_cli(["model=copylast", *QUICK], workdir)
    assert again.returncode == 0 and "skipped: config_hash" in again.stdout
    assert len(runs(workdir)) == 1
    forced = run_cli(["model=copylast", "force=true", *QUICK], workdir)
    assert forced.returncode == 0 and "skipped" not in forced.stdout
    assert len(runs(workdir)) == 2


def test_same_seed_same_metrics(workdir):
    """threads=1: the same count both times even beside other runs on the machine (bench.run.cores
    would give a run beside another fewer threads, and sums in another order differ in the 9th digit)."""
    for _ in range(2):
        result = run_cli(["model=afa", "force=true", "threads=1", *QUICK], workdir)
        assert result.returncode == 0, result.stderr[-2000:]
    first, second = runs(workdir)
    for key in ("test/mse", "rollout/mse", "cf/mse"):
        assert first.data.metrics[key] == second.data.metrics[key]


def test_kill_9_then_rerun_resumes_into_the_same_run(workdir, tmp_path_factory):
    reference_dir = tmp_path_factory.mktemp("reference")
    reference = run_cli(["model=afa", *EPOCHS], reference_dir)
    assert reference.returncode == 0, reference.stderr[-2000:]
    expected = runs(reference_dir)[0].data.metrics["test/mse"]

    process = subprocess.Popen([sys.executable, "-m", "bench", "model=afa", *EPOCHS], cwd=store_in(workdir),
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
    deadline = time.monotonic() + 120
    while not list(workdir.glob("checkpoints/*/last.ckpt")) and time.monotonic() < deadline:
        assert process.poll() is None, "the run ended before it could be killed"
        time.sleep(0.05)
    time.sleep(0.5)  # let the checkpoint write complete (Lightning writes it atomically)
    os.kill(process.pid, signal.SIGKILL)
    process.wait()
    assert runs(workdir)[0].info.status == "RUNNING"

    resumed = run_cli(["model=afa", *EPOCHS], workdir)
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert "resuming MLflow run" in resumed.stderr + resumed.stdout
    (run,) = runs(workdir)
    assert run.info.status == "FINISHED"
    assert run.data.metrics["test/mse"] == pytest.approx(expected, abs=1e-6)


def test_a_resumed_run_counts_the_training_time_before_its_kill(make_cfg, workdir):
    """train_time_s is Lightning's Timer, whose elapsed time every checkpoint keeps: a fit resumed
    from last.ckpt adds the seconds the first one trained to its own (it counted its own only)."""
    # two epochs before the kill, one after: the first fit's time outweighs what the resumed fit spends
    # outside its Timer (loading last.ckpt), which one epoch did not always do on a loaded machine
    first_cfg, second_cfg = (make_cfg(["model=afa", *EPOCHS[:-1], f"trainer.max_epochs={epochs}"]) for epochs in (2, 3))
    datamodule, model = prepare(first_cfg)
    with SharedCores(1) as cores:
        fit(first_cfg, datamodule, task_of(first_cfg, datamodule, model), workdir, None, False, cores)
        saved = next(state for key, state in torch.load(workdir / "last.ckpt", weights_only=False)["callbacks"].items() if key.startswith("Timer"))
        before = saved["time_elapsed"]["train"]
        started = time.perf_counter()
        trainer, *_, seconds = fit(second_cfg, datamodule, task_of(second_cfg, datamodule, model), workdir, workdir / "last.ckpt", False, cores)
        wall = time.perf_counter() - started
    assert trainer.current_epoch == 3 and any(isinstance(callback, Timer) for callback in trainer.callbacks)
    assert before > 0 and wall < seconds <= before + wall


def test_last_ckpt_is_the_last_validated_epoch_not_the_last_best(make_cfg, workdir):
    """At lr 1e-30 the weights do not move in float32 and val/loss never improves after the first
    epoch: best.ckpt stays there, and last.ckpt, which a killed run resumes from, is the end of the
    third epoch (Lightning's save_last wrote it only beside a new best, so a kill after a plateau
    trained the whole plateau again)."""
    cfg = make_cfg(["model=afa", *EPOCHS, "optim.lr=1e-30", "train.patience=null"])
    datamodule, model = prepare(cfg)
    with SharedCores(1) as cores:
        trainer, checkpoint, *_ = fit(cfg, datamodule, task_of(cfg, datamodule, model), workdir, None, False, cores)
    step = lambda name: torch.load(workdir / name, map_location="cpu", weights_only=False)["global_step"]  # noqa: E731
    assert trainer.global_step == 12 and step("last.ckpt") == 12  # 3 epochs of QUICK's 4 batches
    assert step("best.ckpt") == 4 and checkpoint.best_model_path == str(workdir / "best.ckpt")
    assert sorted(path.name for path in workdir.glob("*.ckpt")) == ["best.ckpt", "last.ckpt"]


def test_non_finite_loss_fails_the_run(workdir):
    result = run_cli(["model=afa", "optim.lr=1e30", *EPOCHS], workdir)
    assert result.returncode != 0
    assert "train/loss is nan" in result.stderr or "train/loss is inf" in result.stderr
    assert runs(workdir)[0].info.status == "FAILED"


def test_two_sweeps_at_once_into_one_new_database(workdir):
    """Both sweeps start on a database that does not exist yet (MLflow's table creation races
    there without bench.tracking.store.sqlite_init_lock), their jobs write in parallel (SQLite busy
    timeout plus retry_locked), and each configuration is trained once: the job of the other
    sweep waits for it (app.config_lock) and is skipped with the usual line."""
    quick = [*QUICK, "trainer.limit_train_batches=1", "data.num_sequences.test=32"]
    args = ["-m", "model=copylast,prednet", "seed=0", *quick]  # basic launcher: one process a sweep (joblib: the demo in docs/sweeps.md)
    command = [sys.executable, "-m", "bench", *args]
    sweeps = [subprocess.Popen(command, cwd=workdir, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in range(2)]
    outputs = [process.communicate(timeout=300) for process in sweeps]
    for process, (stdout, stderr) in zip(sweeps, outputs):
        assert process.returncode == 0, stderr[-3000:]
    logs = "".join(stdout + stderr for stdout, stderr in outputs)
    logs += "".join(path.read_text() for path in workdir.glob("multirun/**/*.log"))
    assert "database is locked" not in logs and "already exists" not in logs
    assert logs.count("skipped: config_hash") == 2  # the second job of each configuration
    everything = runs(workdir)
    parents = [run for run in everything if run.data.tags.get("sweep_parent") == "true"]
    jobs = [run for run in everything if run not in parents]
    assert len(parents) == 2 and len({run.data.tags["sweep_id"] for run in parents}) == 2
    assert sorted(run.data.tags["model"] for run in jobs) == ["copylast", "prednet"]
    assert all(run.info.status == "FINISHED" for run in everything)
    for parent in parents:  # a run trained by one sweep and reused by the other counts in both reports
        table = pd.read_csv(workdir / "reports" / parent.data.tags["sweep_id"] / "summary.csv").set_index("configuration")
        assert table.loc["copylast", "n"] == 1 and table.loc["prednet", "n"] == 1


def test_sigterm_ends_a_sweep_as_an_interrupt_and_its_parent_run_killed(workdir):
    """SIGTERM (kill, scancel) to a sweep used to end the process at once, its parent run RUNNING
    for good. Now it ends as ^C does: the second of two sweeps of one configuration, waiting for
    the first's lock, exits non-zero with its parent KILLED; the first, stopped mid-fit, too, and
    its job's run is FAILED (Lightning's handler runs first and ends the fit). A joblib sweep's job
    runs in a worker that the interrupted sweep kills with SIGKILL, so no handler of its own runs:
    its run stayed RUNNING; now the sweep marks it FAILED, its lock being free."""
    long = [arg for arg in QUICK if not arg.startswith("trainer.max_epochs")] + ["trainer.max_epochs=100000", "trainer.limit_train_batches=1", "train.patience=null"]  # trains until stopped
    command = [sys.executable, "-m", "bench", "-m", "model=prednet", "seed=0", *long]
    in_workers = [sys.executable, "-m", "bench", "-m", "model=afa", "seed=0", *long, "hydra/launcher=joblib", "hydra.launcher.n_jobs=2"]
    logs = [workdir / f"sweep{i}.log" for i in (1, 2, 3)]

    def start(log, command):
        with open(log, "w") as handle:
            return subprocess.Popen(command, cwd=workdir, stdout=handle, stderr=subprocess.STDOUT, text=True)

    def wait_until(what, ready, process):
        deadline = time.monotonic() + 240
        while not ready():
            assert process.poll() is None and time.monotonic() < deadline, f"{what}: " + "".join(log.read_text()[-2000:] for log in logs if log.exists())
            time.sleep(0.2)

    store_in(workdir)
    first, joblib = start(logs[0], command), start(logs[2], in_workers)
    wait_until("the first sweep's job trains", lambda: "epoch 1/" in logs[0].read_text(), first)
    second = start(logs[1], command)
    wait_until("the second waits for the lock", lambda: "is running in another process; waiting for it" in logs[1].read_text(), second)
    wait_until("the joblib sweep's job trains", lambda: "epoch 1/" in logs[2].read_text(), joblib)
    for process in (second, first, joblib):
        process.send_signal(signal.SIGTERM)  # the sweep's own process only, as `kill PID` does
        assert process.wait(timeout=120) not in (0, -signal.SIGTERM), "".join(log.read_text()[-2000:] for log in logs)
    everything = runs(workdir)
    parents = [run for run in everything if run.data.tags.get("sweep_parent") == "true"]
    jobs = {run.info.run_name.split("-")[0]: run for run in everything if run not in parents}
    assert len(parents) == 3 and all(run.info.status == "KILLED" for run in parents), [run.info.status for run in parents]
    assert sorted(jobs) == ["afa", "prednet"] and {name: run.info.status for name, run in jobs.items()} == {"afa": "FAILED", "prednet": "FAILED"}
    assert f"marked FAILED what its stopped workers were training: run {jobs['afa'].info.run_id}\n" in logs[2].read_text()


def test_the_next_sweep_ends_a_sweep_killed_by_kill_9_and_leaves_a_live_one(workdir):
    """kill -9 (the OOM killer, a restart) runs no handler: the sweep's parent run stayed RUNNING for
    good, and so did its job's run unless that configuration was run again. The next sweep on this
    machine finds the dead sweep's lock free: it marks the parent KILLED and the run FAILED, and
    leaves RUNNING a sweep whose lock a live process holds (here this test)."""
    long = [arg for arg in JOB_QUICK if not arg.startswith("trainer.max_epochs")] + ["trainer.max_epochs=100000", "train.patience=null"]
    log = workdir / "dead.log"
    with open(log, "w") as handle:
        dead = subprocess.Popen([sys.executable, "-m", "bench", "-m", "model=prednet", "seed=0", *long], cwd=store_in(workdir), stdout=handle, stderr=subprocess.STDOUT)
    deadline = time.monotonic() + 240
    while "epoch 1/" not in log.read_text():
        assert dead.poll() is None and time.monotonic() < deadline, log.read_text()[-2000:]
        time.sleep(0.2)
    os.kill(dead.pid, signal.SIGKILL)
    dead.wait()
    (parent,) = [run for run in runs(workdir) if run.data.tags.get("sweep_parent") == "true"]
    (job,) = [run for run in runs(workdir) if run.data.tags.get("sweep_parent") != "true"]
    assert parent.info.status == job.info.status == "RUNNING" and Path(parent.data.tags["sweep_lock"]).is_file()

    client = MlflowClient(tracking_uri=f"sqlite:///{workdir / 'mlflow.db'}")
    held = workdir / "checkpoints" / "sweeps" / "live.lock"
    live_tags = {"sweep_parent": "true", "sweep_id": "live", "sweep_lock": str(held), "sweep_host": socket.gethostname(), "sweep_workers": "local"}
    live = client.create_run(parent.info.experiment_id, run_name="live", tags=live_tags).info.run_id
    with FileLock(held, fallback_to_soft=False):
        after = run_cli(["-m", "model=copylast", "seed=0", *JOB_QUICK], workdir)
    assert after.returncode == 0, after.stderr[-3000:]
    line = f"  marked KILLED sweep {parent.data.tags['sweep_id']}, whose process died without ending it, and FAILED what it was training: run {job.info.run_id}\n"
    assert line in after.stdout and "sweep live" not in after.stdout
    status = {run.info.run_id: run.info.status for run in runs(workdir)}
    assert (status.pop(parent.info.run_id), status.pop(job.info.run_id), status.pop(live)) == ("KILLED", "FAILED", "RUNNING")
    assert set(status.values()) == {"FINISHED"}  # the new sweep and its copylast job
    assert not Path(parent.data.tags["sweep_lock"]).exists() and sorted(path.name for path in held.parent.iterdir()) == ["live.lock"]


def test_database_is_locked_is_retried_once_at_the_outermost_call(monkeypatch):
    monkeypatch.setattr(tracking.time, "sleep", lambda seconds: None)
    calls = []

    def flaky():
        calls.append(1)
        if len(calls) < 3:
            raise RuntimeError("(sqlite3.OperationalError) database is locked")
        return "ok"

    assert tracking.retry_locked(lambda: tracking.retry_locked(flaky)) == "ok" and len(calls) == 3
    with pytest.raises(ValueError):  # anything else is not retried
        tracking.retry_locked(lambda: calls.append(1) or (_ for _ in ()).throw(ValueError("no")))
    assert len(calls) == 4


def test_two_jobs_logging_one_dataset_at_once_both_succeed(tmp_path):
    """Parallel jobs of a sweep log the same dataset input; MLflow's get-or-create of the dataset
    row is not atomic, so the job that loses the race gets a UNIQUE violation, which is retried (seen
    in a submitit sweep: `UNIQUE constraint failed: datasets.experiment_id, datasets.name, ...`)."""
    from mlflow.entities import Dataset, DatasetInput

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    client = tracking.RetryingClient(uri)
    experiment_id = tracking.ensure_experiment(uri, "bench")
    runs = [client.create_run(experiment_id).info.run_id for _ in range(2)]
    dataset = DatasetInput(Dataset(name="minimal", digest="abc", source_type="code", source="{}"))
    client.log_inputs(runs[0], datasets=[dataset])
    original = client._client.log_inputs
    lost = []

    def losing_once(run_id, datasets=None, models=None):  # the other job inserted the row a moment ago
        if not lost:
            lost.append(run_id)
            raise RuntimeError("(sqlite3.IntegrityError) UNIQUE constraint failed: datasets.experiment_id, datasets.name, datasets.digest")
        return original(run_id, datasets=datasets, models=models)

    client._client.log_inputs = losing_once
    client.log_inputs(runs[1], datasets=[dataset])
    assert lost == [runs[1]]
    assert [i.dataset.digest for i in client.get_run(runs[1]).inputs.dataset_inputs] == ["abc"]
