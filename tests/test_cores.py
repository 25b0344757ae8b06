"""Runs that share a machine share its cores (bench.run.cores): the slot count and the share."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from conftest import QUICK, store_in
from mlflow import MlflowClient

from bench.errors import ConfigError
from bench.run import cores
from bench.run.cores import SharedCores, held, live_runs


def test_runs_beside_each_other_split_torchs_threads_and_take_them_back(tmp_path, monkeypatch):
    """Alone a run keeps torch's default; with a second slot each takes half, a third rounds down to
    one at least; when the others end the run takes its threads back (within RECOUNT_S)."""
    monkeypatch.setattr(cores, "DEFAULT_THREADS", 4)
    monkeypatch.setattr(cores, "RECOUNT_S", 0.0)
    before = torch.get_num_threads()
    try:
        with SharedCores(None, tmp_path) as first:
            assert (first.threads, first.runs) == (4, 1) and "no other bench run" in first.why
            with SharedCores(None, tmp_path) as second:
                assert (second.threads, second.runs) == (2, 2)
                first.recount()
                assert first.threads == 2 and torch.get_num_threads() == 2 and "divided among 2 bench runs" in first.why
                with SharedCores(None, tmp_path), SharedCores(None, tmp_path), SharedCores(None, tmp_path):
                    first.recount()
                    assert first.threads == 1  # 4 // 5 rounds down to zero: at least one
                with SharedCores(3, tmp_path) as fixed:
                    assert fixed.threads == 3 and fixed.why == "threads=3"  # threads=N wins, and counts for the others
                    first.recount()
                    assert first.runs == 3
            first.recount()
            assert first.threads == 4 and first.used == {1, 2, 4}
        assert live_runs(tmp_path) == 0 and not list(tmp_path.iterdir())
    finally:
        torch.set_num_threads(before)


def test_the_slot_of_a_killed_run_is_not_counted(tmp_path):
    """kill -9 skips the release: the kernel drops the flock, and the next count removes the file."""
    code = f"from bench.run.cores import SharedCores; import time; s = SharedCores(None, __import__('pathlib').Path({str(tmp_path)!r})).__enter__(); print('held', flush=True); time.sleep(60)"
    child = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    assert child.stdout.readline().strip() == "held"
    assert live_runs(tmp_path) == 1
    os.kill(child.pid, signal.SIGKILL)
    child.wait()
    assert len(list(tmp_path.glob("*.run"))) == 1 and live_runs(tmp_path) == 0 and not list(tmp_path.glob("*.run"))


def test_a_run_beside_another_takes_its_share_and_says_why(workdir):
    """A real run while this test holds a slot takes half of torch's default threads (the machine's
    cores: OMP_NUM_THREADS set to them, not to a test worker's share), and its tags and log say so;
    threads=3 wins over the share."""
    machine = len(os.sched_getaffinity(0))
    env = {**os.environ, "OMP_NUM_THREADS": str(machine)}
    store_in(workdir)
    with SharedCores(None):
        shared = subprocess.run([sys.executable, "-m", "bench", *QUICK, "tracking.uri=sqlite:///mlflow.db"], cwd=workdir, env=env, capture_output=True, text=True, timeout=300)
        fixed = subprocess.run([sys.executable, "-m", "bench", *QUICK, "seed=1", "threads=3", "tracking.uri=sqlite:///mlflow.db"], cwd=workdir, env=env, capture_output=True, text=True, timeout=300)
    assert shared.returncode == 0 and fixed.returncode == 0, shared.stderr[-2000:] + fixed.stderr[-2000:]
    client = MlflowClient(f"sqlite:///{workdir / 'mlflow.db'}")  # absolute: MLflow caches a store by its URI
    tags = {run.data.params["seed"]: run.data.tags for run in client.search_runs([client.get_experiment_by_name("bench").experiment_id])}
    # another bench run elsewhere on this machine (a sweep beside the tests) only lowers the share
    assert max(map(int, tags["0"]["torch_threads"].split(","))) <= max(1, machine // 2) and "bench runs on this machine" in tags["0"]["torch_threads_why"]
    assert tags["1"]["torch_threads"] == "3" and tags["1"]["torch_threads_why"] == "threads=3"
    assert "bench runs on this machine" in shared.stdout  # the run's log line says it too


def test_runs_under_other_tmpdirs_count_each_other(tmp_path):
    """SLURM gives each job a TMPDIR of its own, and a slot folder per TMPDIR (or per user) saw no
    other run: the folder is the machine's, so a run started under another TMPDIR is counted here.
    The child's own slot is checked, not a count of the machine's runs: other runs (a parallel
    test, a sweep beside the suite) may start or end meanwhile."""
    (tmp_path / "job").mkdir()
    code = "from bench.run.cores import SharedCores; import time; held = SharedCores(None).__enter__(); print(held.path, flush=True); time.sleep(60)"
    child = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, env={**os.environ, "TMPDIR": str(tmp_path / "job")})
    try:
        slot = Path(child.stdout.readline().strip())
        assert slot.parent == cores.FOLDER and held(slot)  # in this machine's folder, locked: live_runs() here counts it
    finally:
        child.kill()
        child.wait()
    live_runs()
    assert not slot.exists()  # its holder is gone: the next count removes it
    assert cores.FOLDER.stat().st_mode & 0o1777 == 0o1777  # every user may add a slot, only its owner remove it


def test_runs_of_another_user_count_each_other(tmp_path):
    """Another user's run (uid 12345) adds its slot to the machine's folder, which this user's runs
    count, and it counts theirs: a slot folder per user saw none of them. The child imports what
    bench.run.cores needs as root (this interpreter may live where only root reads, as under
    /root/.pyenv), becomes the other user, and only then imports bench.run.cores, so its slot
    folder is chosen, and its slot made, locked and counted, as that user."""
    if os.geteuid() != 0:
        pytest.skip("becoming another user needs root (CI runs the suite as root)")
    code = (
        "import contextlib, fcntl, logging, os, stat, time, uuid, pathlib, lightning, torch, bench.errors; "
        "os.setgroups([]); os.setgid(12345); os.setuid(12345); "
        "from bench.run.cores import FOLDER, SharedCores; held = SharedCores(None).__enter__(); "
        "print(FOLDER, held.path.name, held.runs, flush=True); time.sleep(60)"
    )
    tmp_path.chmod(0o777)  # the other user's TMPDIR
    with SharedCores(None) as mine:
        child = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env={**os.environ, "TMPDIR": str(tmp_path)})
        try:
            line = child.stdout.readline().split()
            assert len(line) == 3, child.stderr.read()[-2000:]
            folder, theirs, counted = line
            assert folder == str(cores.FOLDER) and (cores.FOLDER / theirs).stat().st_uid == 12345  # one folder, their slot in it
            assert int(counted) >= 2  # theirs and this test's at least (other bench runs on the machine count too)
            mine.checked = 0.0
            mine.recount()
            assert mine.runs >= 2
        finally:
            child.kill()
            child.wait()


def test_a_slot_folder_that_cannot_count_the_machine_is_refused(tmp_path, monkeypatch):
    """On a network filesystem flock is emulated per process (a run could remove its own slot), and
    a folder of another user's without the sticky bit lets that user remove everyone's: one line each."""
    monkeypatch.setattr(cores, "filesystem", lambda folder: "nfs4")
    with pytest.raises(ConfigError, match=r"^the shared-cores folder .*/slots is on nfs4, where flock does not lock across processes: run with threads=N"):
        SharedCores(None, tmp_path / "slots").__enter__()
    monkeypatch.setattr(cores, "filesystem", lambda folder: "ext4")
    foreign = tmp_path / "foreign"
    foreign.mkdir(mode=0o777)
    os.chown(foreign, 12345, 12345)
    with pytest.raises(ConfigError, match=r"belongs to uid 12345 and is not sticky: remove it"):
        SharedCores(None, foreign).__enter__()
    foreign.chmod(0o1777)
    with SharedCores(None, foreign) as held:
        assert held.runs == 1
