"""Beyond one machine, for real: a one-node SLURM cluster and a Ray head on loopback, each running a
sweep through its Hydra launcher into the PostgreSQL-backed `mlflow server` of conftest, checked
through MLflow's REST API. SLURM also kills a job at its time limit, and the rerun resumes it.

The SLURM cluster is what a lab runs, on this machine's CPUs: munge for authentication, slurmctld,
one slurmd, and slurmdbd on MariaDB so that `sacct` answers (submitit polls job states with it).
Everything lives in a temporary folder on free ports and is stopped afterwards. It needs Debian's
munge, slurmctld, slurmd, slurm-client, slurmdbd and mariadb-server (.ci/services.sh installs them)
and root (slurmd starts each job as its user). Ray comes from `.[test]`. Without them these tests
skip with the reason, unless BENCH_REQUIRE_SERVICES=1 (set by .ci/run): then they fail.
"""

from __future__ import annotations

import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest
from mlflow.tracking import MlflowClient

from conftest import JOB_QUICK, QUICK, SECRET, Daemons, free_port, rest, run_cli, sweep_on_server, unavailable

pytestmark = pytest.mark.xdist_group("server")  # the session's PostgreSQL and MLflow server (and this file's SLURM cluster): one worker starts them for this file and test_server.py

SEARCH = os.pathsep.join([os.environ.get("PATH", ""), "/usr/sbin", "/sbin"])
SLURM_BINARIES = ("munged", "mariadb-install-db", "mariadbd", "slurmdbd", "slurmctld", "slurmd", "sbatch", "sacct", "sacctmgr", "sinfo")
CREDENTIALS = {"MLFLOW_TRACKING_USERNAME": "alice", "MLFLOW_TRACKING_PASSWORD": SECRET}
ONE_THREAD = [*JOB_QUICK, "threads=1"]  # two 1-CPU jobs at once on the 2-CPU node
# The job SLURM kills trains for 90 s of training time (Lightning's max_time, which its checkpoints
# carry, so the resumed job trains only what is left) in epochs of one batch, each with a checkpoint.
# Its USR2 comes 50 s after it starts, or up to 30 s later (slurmctld checks time limits every 30 s):
# past its first checkpoint whatever the machine's speed, and before it could end on its own (with
# 45 s of training a job that started fast on a busy machine finished first).
LONG = ["trainer.max_epochs=100000", "trainer.max_time=00:00:01:30"]


def command(args: list[str], env: dict, check: bool = False) -> subprocess.CompletedProcess:
    """A cluster's command-line tool with its environment (SLURM_CONF, RAY_ADDRESS) on top of ours."""
    return subprocess.run(args, env={**os.environ, **env}, capture_output=True, text=True, check=check, timeout=30)


def succeeds(args: list[str], env: dict) -> bool:
    return command(args, env).returncode == 0


def listening(port: int) -> bool:
    with socket.socket() as sock:
        return sock.connect_ex(("127.0.0.1", port)) == 0


SLURM_CONF = """\
ClusterName=bench
SlurmctldHost={host}(127.0.0.1)
SlurmctldPort={ctld_port}
SlurmdPort={slurmd_port}
SlurmUser=root
AuthType=auth/munge
CredType=cred/munge
AuthInfo=socket={folder}/munge.socket
StateSaveLocation={folder}/state
SlurmdSpoolDir={folder}/spool
SlurmctldPidFile={folder}/slurmctld.pid
SlurmdPidFile={folder}/slurmd.pid
SlurmctldLogFile={folder}/slurmctld.log
SlurmdLogFile={folder}/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/slurmdbd
AccountingStorageHost=127.0.0.1
AccountingStoragePort={dbd_port}
AccountingStoragePass={folder}/munge.socket
MpiDefault=none
ReturnToService=2
KillWait=10
MinJobAge=600
NodeName={host} NodeAddr=127.0.0.1 CPUs={cpus} RealMemory={memory_mb} State=UNKNOWN
PartitionName=debug Nodes={host} Default=YES MaxTime=INFINITE State=UP
"""

SLURMDBD_CONF = """\
AuthType=auth/munge
AuthInfo=socket={folder}/munge.socket
DbdAddr=127.0.0.1
DbdHost=localhost
DbdPort={dbd_port}
SlurmUser=root
StorageType=accounting_storage/mysql
StorageHost=127.0.0.1
StoragePort={db_port}
StorageUser=root
StorageLoc=bench_accounting
PidFile={folder}/slurmdbd.pid
LogFile={folder}/slurmdbd.log
"""


@pytest.fixture(scope="module")
def slurm():
    """A one-node SLURM cluster with accounting: the environment its commands need (SLURM_CONF)."""
    missing = [name for name in SLURM_BINARIES if shutil.which(name, path=SEARCH) is None]
    if missing:
        unavailable("SLURM", f"SLURM is not installed (no {', '.join(missing)}): apt-get install -y munge slurmctld slurmd slurm-client slurmdbd mariadb-server, or run .ci/services.sh")
    if os.geteuid() != 0:
        unavailable("SLURM", "a SLURM cluster needs root: slurmd starts each job as its user")
    folder = Path(tempfile.mkdtemp(prefix="bench-slurm-"))
    folder.chmod(0o755)  # munged wants its socket's folder searchable by all (jobs talk to it)
    for sub in ("state", "spool", "db"):
        (folder / sub).mkdir()
    settings = {"folder": folder, "host": socket.gethostname().split(".")[0], "cpus": os.cpu_count(), "memory_mb": os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE") // 2**20}
    settings.update({name: free_port() for name in ("ctld_port", "slurmd_port", "dbd_port", "db_port")})
    (folder / "slurm.conf").write_text(SLURM_CONF.format(**settings))
    (folder / "slurmdbd.conf").write_text(SLURMDBD_CONF.format(**settings))
    (folder / "slurmdbd.conf").chmod(0o600)  # slurmdbd refuses a config others can read
    (folder / "munge.key").write_bytes(secrets.token_bytes(1024))
    (folder / "munge.key").chmod(0o400)
    env = {"SLURM_CONF": str(folder / "slurm.conf"), "PATH": SEARCH}
    daemons = Daemons(folder)
    try:
        munge = [f"--socket={folder}/munge.socket", f"--key-file={folder}/munge.key", f"--pid-file={folder}/munged.pid", f"--seed-file={folder}/munged.seed", f"--log-file={folder}/munged.log"]
        daemons.start("munged", ["munged", "-F", *munge], env)
        subprocess.run(["mariadb-install-db", "--no-defaults", f"--datadir={folder}/db", "--user=root", "--skip-test-db"], cwd=folder, capture_output=True, check=True, timeout=120)
        database = ["mariadbd", "--no-defaults", f"--datadir={folder}/db", f"--socket={folder}/mariadb.socket", f"--port={settings['db_port']}"]
        daemons.start("mariadbd", [*database, "--bind-address=127.0.0.1", "--user=root", "--skip-grant-tables", f"--log-error={folder}/mariadb.log"], env)
        daemons.wait_for("MariaDB", lambda: listening(settings["db_port"]))
        daemons.start("slurmdbd", ["slurmdbd", "-D"], env)
        daemons.wait_for("slurmdbd", lambda: succeeds(["sacctmgr", "-n", "list", "cluster"], env))
        command(["sacctmgr", "-i", "add", "cluster", "bench"], env, check=True)
        daemons.start("slurmctld", ["slurmctld", "-D", "-i"], env)
        daemons.start("slurmd", ["slurmd", "-D"], env)
        daemons.wait_for("the SLURM node", lambda: command(["sinfo", "-h", "-o", "%T"], env).stdout.strip() == "idle")
        yield env
    finally:
        command(["scancel", "--full", "--user=root"], env)
        daemons.stop()
        shutil.rmtree(folder, ignore_errors=True)


def accounting(env: dict, job: str) -> dict[str, str]:
    """sacct's state of each task of a job array: {'12_0': 'COMPLETED', ...}."""
    out = command(["sacct", "-n", "-X", "-P", "-o", "JobID,State", "-j", job], env, check=True)
    return dict(line.split("|") for line in out.stdout.split())


def loss_steps(url: str, run_id: str) -> list[int]:
    """The steps of a run's train/loss history, as the server has them."""
    return [point["step"] for point in rest(url, "metrics/get-history", run_id=run_id, metric_key="train/loss")["metrics"]]


def test_slurm_job_killed_at_its_time_limit_then_a_sweep_resumes_it_into_the_server(server, slurm, tmp_path):
    """A long job with timeout_min=1 and signal_delay_s=10 gets SLURM's USR2 before its limit (at
    slurmctld's next check, every 30 s), past its first checkpoint: its run ends FAILED. Then a
    two-job sweep (sbatch array, default limit) that holds the same configuration resumes it from
    its checkpoint into the same run, to FINISHED, next to a new 1-epoch job; both reach the server
    with their curves and artifacts. Each cluster test has its own MLflow experiment on the shared
    server: a configuration another test finished there would be skipped, not run."""
    url, artifacts = server
    env = {**slurm, "MLFLOW_TRACKING_URI": url, **CREDENTIALS}
    quick = [arg for arg in ONE_THREAD if not arg.startswith("trainer.max_epochs=")]
    common = ["-m", "tracking=server", "tracking.experiment=slurm", "model=afa", "seed=0", "hydra/launcher=slurm", "hydra.launcher.cpus_per_task=1", "hydra.launcher.mem_gb=1", *quick]
    started = time.perf_counter()
    limited = ["hydra.launcher.timeout_min=1", "hydra.launcher.signal_delay_s=10"]
    first = run_cli([*common, *LONG, *limited], tmp_path, timeout=300, env=env)
    first_s = time.perf_counter() - started
    assert first.returncode == 1 and "timed-out" in first.stderr, first.stdout[-2000:] + first.stderr[-3000:]
    (script,) = tmp_path.glob("multirun/*/*/.submitit/*/*_submission.sh")
    for line in ("#SBATCH --time=1", "#SBATCH --signal=USR2@10", "#SBATCH --cpus-per-task=1", "#SBATCH --mem=1GB", "#SBATCH --ntasks-per-node=1"):
        assert line in script.read_text(), script.read_text()
    first_jobs = accounting(slurm, script.parent.name)
    _, (killed,) = sweep_on_server(url, first.stdout, expected=1, experiment="slurm")
    assert killed["info"]["status"] == "FAILED"
    killed_id = killed["info"]["run_id"]
    stopped_at = max(loss_steps(url, killed_id))
    assert stopped_at > 0  # killed after its first checkpoint

    started = time.perf_counter()
    again = run_cli([*common, "trainer.max_epochs=1,100000", LONG[1]], tmp_path, timeout=300, env=env)
    again_s = time.perf_counter() - started
    assert again.returncode == 0, again.stdout[-2000:] + again.stderr[-3000:]
    scripts = sorted(tmp_path.glob("multirun/*/*/.submitit/*/*_submission.sh"))
    logs = "".join(path.read_text() for path in scripts[-1].parent.parent.glob("*_*/*_log.*"))
    assert f"resuming MLflow run {killed_id}" in logs
    sweep_id, jobs = sweep_on_server(url, again.stdout, expected=2, artifacts=artifacts, experiment="slurm")
    assert killed_id in {run["info"]["run_id"] for run in jobs} and all(run["info"]["status"] == "FINISHED" for run in jobs)
    # one history across the kill, with no gap, on past where the kill stopped it (the steps after
    # the last checkpoint are trained again, so they are logged twice)
    steps = loss_steps(url, killed_id)
    assert set(steps) == set(range(max(steps) + 1)) and max(steps) > stopped_at
    print(f"\nslurm: killed job {first_jobs} after {first_s:.0f} s at step {stopped_at}, run {killed_id} FAILED; "
          f"sweep {sweep_id} {accounting(slurm, scripts[-1].parent.name)} in {again_s:.0f} s resumed it to FINISHED at step {max(steps)}")


# The requeued job's run: 12 epochs of 2 steps of 64 sequences (each task takes 2 of QUICK's 4
# batches), so that SLURM's SIGTERM, which submitit lets pass, and its SIGKILL KillWait (10 s) later
# land while the first launch still trains.
REQUEUED = [*[arg for arg in QUICK if not arg.startswith("trainer.max_epochs=")], "trainer.max_epochs=12", "threads=1"]
DDP = ["trainer.strategy=ddp", "trainer.devices=2", "trainer.accelerator=cpu"]


def test_a_requeued_slurm_job_of_two_tasks_resumes_on_both_into_one_run(server, slurm, tmp_path, tmp_path_factory):
    """hydra.launcher.tasks_per_node=2: srun starts the job's two tasks, each runs the harness, and
    Lightning's SLURM environment joins them into one DDP run (gloo on CPU); task 1 waits for task
    0's plan (bench.run.ranks) and opens no run. `scontrol requeue` after the first checkpoint kills
    both tasks and starts the job again with its job id and a restart count of 1: both tasks of the
    new launch resume the one run (the old launch's plan is not theirs), which ends FINISHED with the
    test error of the same run trained uninterrupted by Lightning's own launcher."""
    url, _ = server
    env = {**slurm, "MLFLOW_TRACKING_URI": url, **CREDENTIALS}
    args = ["-m", "tracking=server", "tracking.experiment=slurm_ddp", "model=afa", "seed=0", "hydra/launcher=slurm", "hydra.launcher.cpus_per_task=1"]
    args += ["hydra.launcher.mem_gb=2", "hydra.launcher.tasks_per_node=2", *DDP, *REQUEUED]
    sweep = subprocess.Popen([sys.executable, "-m", "bench", *args], cwd=tmp_path, env={**os.environ, **env}, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 240
    while not list(tmp_path.glob("checkpoints/*/last.ckpt")) and time.monotonic() < deadline:
        assert sweep.poll() is None, "the sweep ended before its job could be requeued"
        time.sleep(0.1)
    (script,) = tmp_path.glob("multirun/*/*/.submitit/*/*_submission.sh")
    job = script.parent.name
    command(["scontrol", "requeue", job], slurm, check=True)
    deadline = time.monotonic() + 60  # SLURM holds a requeued job back for about 2 minutes: let it start as soon as it is pending
    while command(["squeue", "-h", "-j", job, "-o", "%T"], slurm).stdout.strip() != "PENDING" and time.monotonic() < deadline:
        time.sleep(0.2)
    command(["scontrol", "update", f"JobId={job}", "StartTime=now"], slurm, check=True)
    stdout, stderr = sweep.communicate(timeout=400)
    assert sweep.returncode == 0, stdout[-2000:] + stderr[-3000:]
    assert "#SBATCH --ntasks-per-node=2" in script.read_text()
    assert "Restarts=1" in command(["scontrol", "show", "job", job], slurm).stdout
    logs = "".join(path.read_text() for path in script.parent.glob("*_log.*"))  # both tasks' (JOB_TASK_log.out/err), both launches
    assert "MEMBER: 2/2" in logs and "All distributed processes registered. Starting with 2 processes" in logs
    assert "resuming MLflow run" in logs and logs.count("results: model=afa") == 1
    _, (run,) = sweep_on_server(url, stdout, expected=1, experiment="slurm_ddp")
    tags = {tag["key"]: tag["value"] for tag in run["data"]["tags"]}
    assert run["info"]["status"] == "FINISHED" and tags["train_processes"] == "2"

    alone_dir = tmp_path_factory.mktemp("uninterrupted")
    alone = subprocess.run([sys.executable, "-m", "bench", "model=afa", "seed=0", *DDP, *REQUEUED], cwd=alone_dir, capture_output=True, text=True, timeout=300)
    assert alone.returncode == 0, alone.stderr[-3000:]
    (reference,) = MlflowClient(tracking_uri=f"sqlite:///{alone_dir / 'mlflow.db'}").search_runs(["1"])
    metrics = {metric["key"]: metric["value"] for metric in run["data"]["metrics"]}
    assert tags["stopped_step"] == reference.data.tags["stopped_step"]
    assert metrics["test/mse"] == pytest.approx(reference.data.metrics["test/mse"], abs=1e-6)
    print(f"\nslurm: job {accounting(slurm, job)} of 2 tasks, requeued after its first checkpoint, resumed run {run['info']['run_id']} "
          f"to step {tags['stopped_step']}: test/mse {metrics['test/mse']:.6g}, uninterrupted {reference.data.metrics['test/mse']:.6g}")


@pytest.fixture(scope="module")
def ray_head(tmp_path_factory):
    """`ray start --head` on loopback with a token (Ray 2.5x asks for one): the environment a driver needs."""
    ray = shutil.which("ray", path=str(Path(sys.executable).parent)) or shutil.which("ray")
    if ray is None:
        unavailable("Ray", "Ray is not installed: pip install -e '.[test]' (or '.[ray]')")
    folder = Path(tempfile.mkdtemp(prefix="bench-ray-"))  # short: Ray's socket paths must fit in 107 bytes
    port = free_port()
    env = {"RAY_ADDRESS": f"127.0.0.1:{port}", "RAY_AUTH_TOKEN": secrets.token_hex(16)}
    daemons = Daemons(folder)
    command = [ray, "start", "--head", "--block", "--node-ip-address=127.0.0.1", f"--port={port}", "--num-cpus=2", "--include-dashboard=false"]
    command += ["--disable-usage-stats", f"--temp-dir={folder}", f"--ray-client-server-port={free_port()}", f"--dashboard-agent-listen-port={free_port()}"]
    try:
        # Killed outright at the end: on ^C or SIGTERM `ray start --block` and its gcs_server outlive the
        # other daemons by more than the 30 s Daemons.stop waits (31 s of teardown), then get SIGKILL anyway.
        daemons.start("ray", command, {k: v for k, v in env.items() if k != "RAY_ADDRESS"}, stop=signal.SIGKILL)
        daemons.wait_for("the Ray head", lambda: succeeds([ray, "status", f"--address=127.0.0.1:{port}"], env), seconds=120)
        yield env
    finally:
        daemons.stop()
        shutil.rmtree(folder, ignore_errors=True)


def test_ray_sweep_reaches_the_server(server, ray_head, tmp_path):
    """Two Ray tasks on the head's 2 CPUs with tracking=server; the tracking URI and credentials
    travel from the driver's environment, not from the cluster's."""
    url, artifacts = server
    env = {**ray_head, "MLFLOW_TRACKING_URI": url, **CREDENTIALS}
    args = ["-m", "tracking=server", "tracking.experiment=ray", "model=afa", "model.num_gu=1,2", "seed=0", "hydra/launcher=ray", "hydra.launcher.ray.remote.num_cpus=1", *ONE_THREAD]
    started = time.perf_counter()
    result = run_cli(args, tmp_path, timeout=300, env=env)
    seconds = time.perf_counter() - started
    assert result.returncode == 0, result.stderr[-3000:]
    sweep_id, jobs = sweep_on_server(url, result.stdout, expected=2, artifacts=artifacts, experiment="ray")
    assert all(run["info"]["status"] == "FINISHED" for run in jobs)
    assert ray_head["RAY_AUTH_TOKEN"] not in str(jobs)
    print(f"ray: 2 jobs in {seconds:.0f} s; sweep {sweep_id}")
