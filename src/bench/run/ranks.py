"""One run trained by several processes (`trainer.strategy=ddp trainer.devices=N`, or one SLURM
task per device): rank zero is the run, the other ranks only help it train.

Lightning starts ranks 1..N-1 by running the command again (its subprocess launcher), or a cluster
starts every rank at once (srun, torchrun). Either way each rank goes through the harness's
start-up, and only rank zero may: take the configuration's lock, decide whether to skip, resume or
start the run, open it in MLflow, write checkpoints, evaluate and log. It writes that decision to
a plan file beside the checkpoints, and the other ranks wait for it, then train along (Lightning's
DistributedSampler gives each rank its share of every batch) from the same checkpoint, and exit.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import sys
import time
import uuid
from pathlib import Path

from hydra.core.hydra_config import HydraConfig

log = logging.getLogger("bench")

LAUNCH = "BENCH_LAUNCH"  # the token rank zero hands to the ranks Lightning starts (they inherit its environment)
# Tokens that every rank of one external launch shares: SLURM's job step, torchrun's run id.
EXTERNAL = (("SLURM_JOB_ID", "SLURM_STEP_ID"), ("TORCHELASTIC_RUN_ID",))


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


def launch_token() -> str:
    """What names this launch on every rank: an external launcher's job (step) id, else the token
    rank zero put in the environment for the ranks Lightning starts."""
    for keys in EXTERNAL:
        if all(os.environ.get(key) for key in keys) and int(os.environ.get("SLURM_NTASKS", 2)) > 1:
            return ".".join(os.environ[key] for key in keys)
    if os.environ.get(LAUNCH):
        return os.environ[LAUNCH]
    os.environ[LAUNCH] = uuid.uuid4().hex  # only rank zero gets here
    return os.environ[LAUNCH]


def plan_file(checkpoints: Path) -> Path:
    return checkpoints.parent / f"{checkpoints.name}.plan.json"


def publish(checkpoints: Path, run_id: str | None, resume: Path | None) -> None:
    """Rank zero's decision for this launch, written atomically: run_id None means skip (nothing
    to train); resume is the checkpoint every rank starts from, or None for a fresh run."""
    plan = {"token": launch_token(), "run_id": run_id, "resume": str(resume) if resume else None}
    path = plan_file(checkpoints)
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_suffix(f".{os.getpid()}.tmp")
    partial.write_text(json.dumps(plan))
    os.replace(partial, path)


def await_plan(checkpoints: Path, poll_s: float = 0.2) -> dict:
    """The plan rank zero published for this launch (it may first wait for the configuration's
    lock, or train nothing: {"run_id": None})."""
    token, path, said = launch_token(), plan_file(checkpoints), False
    while True:
        with contextlib.suppress(FileNotFoundError, json.JSONDecodeError):
            plan = json.loads(path.read_text())
            if plan["token"] == token:
                return plan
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
