"""One run trained by several processes (`trainer.strategy=ddp trainer.devices=N`, or one SLURM
task per device): rank zero is the run, the other ranks only help it train.

Lightning starts ranks 1..N-1 by running the command again (its subprocess launcher), or a cluster
starts every rank at once (srun, torchrun). Either way each rank goes through the harness's
start-up, and only rank zero may: take the configuration's lock, decide whether to skip, resume or
start the run, open it in MLflow, write checkpoints, evaluate and log. It writes that decision to
a plan file beside the checkpoints, and the other ranks wait for it, then train along (Lightning's
DistributedSampler gives each rank its share of every batch) from the same checkpoint, and exit.
The plan names its launch (launch_token), so that a relaunch of the same command never reads the
plan of the launch before it, and rank zero removes it once the ranks have read it.
"""

from __future__ import annotations

import contextlib
import functools
import json
import logging
import math
import os
import sys
import time
import uuid
from datetime import timedelta
from pathlib import Path

from hydra.core.hydra_config import HydraConfig

from bench.errors import ConfigError
from data import cache

log = logging.getLogger("bench")

LAUNCH = "BENCH_LAUNCH"  # the token rank zero hands to the ranks Lightning starts (they inherit its environment); set by hand for another launcher
WAIT = "BENCH_PLAN_WAIT_S"  # how long a rank waits for rank zero of its launch to show itself (seconds)
WAIT_S = 1800.0  # rank zero sets up the data too (a first run generates it) before it publishes


def rank() -> int:
    """This process's global rank as its launcher set it, before any process group exists (as
    Lightning's rank_zero_only reads it, plus the node rank of a multi-node launch)."""
    for key in ("RANK", "SLURM_PROCID", "JSM_NAMESPACE_RANK"):
        if os.environ.get(key):
            return int(os.environ[key])
    node, local = int(os.environ.get("NODE_RANK", 0)), int(os.environ.get("LOCAL_RANK", 0))
    return node * int(os.environ.get("LOCAL_WORLD_SIZE", 1)) + local if node else local


def is_leader() -> bool:
    return rank() == 0


def wait_s() -> float:
    return float(os.environ.get(WAIT, WAIT_S))


def launch_token() -> str:
    """What names this launch on every rank, and no other launch (a relaunch of the same command,
    a requeued job): a plan of another launch is never taken for this one's.

    SLURM: the job step and its restart count (a requeue keeps the job id and counts up).
    torchrun: a token rank zero draws and shares through torchrun's own store (TORCHELASTIC_RUN_ID
    is `none` on every launch without --rdzv-id). Lightning's own launcher: the token rank zero put
    in the environment its ranks inherit. Any other launcher: BENCH_LAUNCH, set by hand."""
    if all(os.environ.get(key) for key in ("SLURM_JOB_ID", "SLURM_STEP_ID")) and int(os.environ.get("SLURM_NTASKS", 2)) > 1:
        return f"slurm-{os.environ['SLURM_JOB_ID']}.{os.environ['SLURM_STEP_ID']}.{os.environ.get('SLURM_RESTART_COUNT', '0')}"
    if os.environ.get("TORCHELASTIC_RUN_ID"):  # before BENCH_LAUNCH, which a torchrun's caller may have left in its environment
        return torchrun_token(os.environ.get("MASTER_ADDR", ""), os.environ.get("MASTER_PORT", ""), os.environ.get("TORCHELASTIC_RESTART_COUNT", "0"))
    if os.environ.get(LAUNCH):
        return os.environ[LAUNCH]
    if not is_leader():
        raise ConfigError(
            f"rank {rank()} was started by a launcher that names no launch (no SLURM job step, no torchrun): set {LAUNCH} "
            "to one value per launch, the same on every rank (e.g. BENCH_LAUNCH=$JOB_ID-$(date +%s) in the job script)"
        )
    os.environ[LAUNCH] = uuid.uuid4().hex  # rank zero of a one-process run, or of Lightning's launch
    return os.environ[LAUNCH]


@functools.cache
def torchrun_token(master_addr: str, master_port: str, restart: str) -> str:
    """Rank zero of this torchrun launch draws a token into the agent's store (the TCPStore at
    MASTER_ADDR:MASTER_PORT that init_process_group joins too), every rank reads it back: one per
    launch, and per restart of it (TORCHELASTIC_RESTART_COUNT). Drawn once per process and launch."""
    run_id = os.environ["TORCHELASTIC_RUN_ID"]
    if os.environ.get("TORCHELASTIC_USE_AGENT_STORE") != "True":  # TORCH_DISABLE_SHARE_RDZV_TCP_STORE=1: no store to share
        if os.environ.get(LAUNCH):
            return os.environ[LAUNCH]
        if run_id == "none":
            raise ConfigError(
                f"rank {rank()}: torchrun gives this launch no name (TORCHELASTIC_RUN_ID=none, no agent store): "
                f"pass --rdzv-id with a value unique to the launch, or set {LAUNCH} to one on every rank"
            )
        return f"torchrun-{run_id}.{restart}"
    from torch.distributed import TCPStore

    address, key = f"{master_addr}:{master_port}", f"bench/launch/{restart}"
    try:
        store = TCPStore(master_addr, int(master_port), is_master=False, timeout=timedelta(seconds=wait_s()))
        if is_leader():
            store.set(key, uuid.uuid4().hex)
        return f"torchrun-{store.get(key).decode()}"
    except (RuntimeError, OSError) as error:  # a store that never answers, or rank zero that never wrote
        raise ConfigError(
            f"rank {rank()}: no launch token from torchrun's store at {address} within {wait_s():.0f} s ({str(error).splitlines()[0]}): "
            f"check that rank 0 of this launch runs, or give it longer with {WAIT}=SECONDS"
        ) from None


def plan_file(checkpoints: Path) -> Path:
    return checkpoints.parent / f"{checkpoints.name}.plan.json"


def publish(checkpoints: Path, run_id: str | None, resume: Path | None, waiting: bool = False) -> None:
    """Rank zero's decision for this launch, written atomically: run_id None means skip (nothing
    to train); resume is the checkpoint every rank starts from, or None for a fresh run. `waiting`:
    no decision yet, rank zero waits for the configuration's lock (another process runs it)."""
    plan = {"token": launch_token(), "waiting": True} if waiting else {"token": launch_token(), "run_id": run_id, "resume": str(resume) if resume else None}
    path = plan_file(checkpoints)
    path.parent.mkdir(parents=True, exist_ok=True)
    cache.write_atomic(path, json.dumps(plan).encode())


def withdraw(checkpoints: Path) -> None:
    """Remove this launch's plan once its ranks have all read it (they joined the process group)."""
    path = plan_file(checkpoints)
    with contextlib.suppress(FileNotFoundError, json.JSONDecodeError):
        if json.loads(path.read_text()).get("token") == launch_token():
            path.unlink()


def await_plan(checkpoints: Path, poll_s: float = 0.2) -> dict:
    """The plan rank zero published for this launch (it may first wait for the configuration's
    lock, saying so, or train nothing: {"run_id": None}). Rank zero must show itself within
    BENCH_PLAN_WAIT_S (else a one-line error); while it says it waits for the lock, so does this rank."""
    token, path, said = launch_token(), plan_file(checkpoints), False
    deadline = time.monotonic() + wait_s()
    while True:
        with contextlib.suppress(FileNotFoundError, json.JSONDecodeError):
            plan = json.loads(path.read_text())
            if plan["token"] == token:
                if not plan.get("waiting"):
                    return plan
                deadline = math.inf  # rank zero is there, waiting for the configuration's lock
        if time.monotonic() > deadline:
            raise ConfigError(
                f"rank {rank()} waited {wait_s():.0f} s for rank 0's plan for config_hash {checkpoints.name} (launch {token}) in {path}: "
                f"rank 0 of this launch never wrote one; check that it runs with the same checkpoint_dir, or give it longer with {WAIT}=SECONDS"
            )
        if not said:
            log.info("rank %d waits for rank 0's plan for config_hash %s", rank(), checkpoints.name)
            said = True
        time.sleep(poll_s)


@contextlib.contextmanager
def launching():
    """Around one fit: what Lightning's launcher of the other ranks reads and changes in this process.
    It starts them by running sys.argv again (with hydra.run.dir added); in a multirun job that
    would be the whole sweep, so sys.argv is the job's own command meanwhile (its overrides, in run
    mode). It leaves LOCAL_RANK, WORLD_SIZE, MASTER_PORT, ... in os.environ, and the next fit in
    this process (the sweep's next job) would take them for an external launch and start no ranks:
    they are put back as they were."""
    saved_argv, saved_env = sys.argv, dict(os.environ)
    if HydraConfig.initialized() and HydraConfig.get().mode.name == "MULTIRUN":
        sys.argv = [saved_argv[0], *HydraConfig.get().overrides.task, "hydra.mode=RUN"]
    try:
        yield
    finally:
        sys.argv = saved_argv
        for key in set(os.environ) - set(saved_env):
            del os.environ[key]
        os.environ.update(saved_env)
