"""`python -m bench`: compose the config, train, evaluate, log to MLflow, print the results."""

from __future__ import annotations

import contextlib
import logging
import os
import shutil
import sys
import time
from pathlib import Path

import hydra
import lightning as L
from filelock import FileLock, Timeout
from hydra.utils import instantiate
from omegaconf import DictConfig

from bench import quiet
from bench.config import trainer_args  # also registers the trainer/lightning config
from bench.config.components import build, check_run_keys, check_settings, set_up
from bench.config.identity import config_hash, seeded_params
from bench.config.paths import config_dir
from bench.config.presets import accept_presets
from bench.errors import ConfigError
from bench.run import job, ranks
from bench.run.cores import SharedCores
from bench.run.fitting import fit, fit_and_evaluate, print_results
from bench.run.metrics import Evaluation
from bench.run.task import PredictionTask
from bench.tracking import lineage
from bench.tracking.provenance import code_changed, code_of, run_modules, same_code, source_tags
from bench.tracking.store import RetryingClient, ensure_experiment, latest_run, log_config
from bench.tracking.uris import check_uri, where_to_view
from models.prednet import CLOSED_LOOP_MODES

log = logging.getLogger("bench")


def run_tags(cfg: DictConfig) -> dict[str, str]:
    """The tags of a run that need no data: what it is, which code, and its sweep (bench.run.job)."""
    tags = {"model": job.choice("model"), "data": job.choice("data"), "seed": str(cfg.seed), "config_hash": config_hash(cfg)}
    tags |= {"seeded_params": ",".join(seeded)} if (seeded := seeded_params(cfg)) else {}
    return tags | source_tags(run_modules(cfg)) | job.job_tags()


def run_name(tags: dict[str, str]) -> str:
    return f"{tags['model']}-{tags['data']}-s{tags['seed']}"


def prepare(cfg: DictConfig):
    """(datamodule set up, model), or ConfigError naming the key of the first bad setting.

    Every check comes before anything is written: the tracking URI (a database gets one connection
    try), the trainer.* values (against Lightning's signature and its own checks), then each component's own
    checks when it is constructed (src/models, src/data raise their SettingError naming the key), then
    the settings that involve several (check_settings); only then the data is generated (or read
    from its cache), and MLflow is not touched at all."""
    check_uri(cfg.tracking.uri)
    for key in ("log_figures", "log_model"):
        if not isinstance(cfg.tracking[key], bool):
            raise ConfigError(f"tracking.{key}={cfg.tracking[key]!r} is invalid: use tracking.{key}=true or tracking.{key}=false")
    trainer_args.check(cfg.trainer)
    if note := trainer_args.precision_note(cfg.trainer):
        log.warning(note)
    if cfg.eval.closed_loop not in CLOSED_LOOP_MODES:  # before the model, which would name its copy model.closed_loop
        raise ConfigError(f"eval.closed_loop={cfg.eval.closed_loop!r} is unknown: use one of {', '.join(CLOSED_LOOP_MODES)}")
    datamodule = build("data", cfg.data)
    model = build("model", cfg.model, action_dim=datamodule.action_dim)
    check_settings(cfg, datamodule, model)
    set_up(datamodule)
    return datamodule, model


@contextlib.contextmanager
def config_lock(checkpoints: Path):
    """Hold an exclusive lock on one configuration while it runs, so that two processes with the same
    config_hash (two sweeps at once) never train into one checkpoint folder: the second waits, then
    finds the first's run FINISHED and skips it. The kernel drops the lock when its holder dies
    (kill -9), so a RUNNING run whose lock is free was killed, and is resumed."""
    checkpoints.parent.mkdir(parents=True, exist_ok=True)
    lock = FileLock(checkpoints.parent / f"{checkpoints.name}.lock", fallback_to_soft=False, preserve_lock_file=True)  # flock(2): no soft lock a dead process would keep
    try:
        lock.acquire(blocking=False)
    except Timeout:
        log.info("config_hash %s is running in another process; waiting for it", checkpoints.name)
        ranks.publish(checkpoints, None, None, waiting=True)  # this launch's other ranks wait along
        lock.acquire()
    try:
        yield
    finally:
        lock.release()


def train(cfg: DictConfig) -> dict[str, float]:
    """One run: returns the logged scalars. Raises ConfigError before anything is written."""
    check_run_keys(cfg)
    with SharedCores(cfg.threads) as cores:  # its slot of the machine's cores (bench.run.cores), for the whole run
        return train_sharing(cfg, cores)


def task_of(cfg: DictConfig, datamodule, model) -> PredictionTask:
    """The LightningModule that trains and scores `model` on `datamodule` by cfg's optim, train and eval."""
    evaluation = Evaluation(datamodule.seq_len, cfg.eval.context, cfg.eval.horizon, datamodule.subsets)
    return PredictionTask(model, instantiate(cfg.optim), evaluation, cfg.train.extrap_start, cfg.train.extrap_from_epoch)


def train_sharing(cfg: DictConfig, cores: SharedCores) -> dict[str, float]:
    """train() with its share of the cores: set up, then follow rank zero or be the run."""
    uri = cfg.tracking.uri
    L.seed_everything(cfg.seed, workers=True, verbose=False)
    datamodule, model = prepare(cfg)
    task = task_of(cfg, datamodule, model)
    if not ranks.is_leader():
        return follow(cfg, datamodule, task, cores)
    log.info("torch threads %d: %s", cores.threads, cores.why)

    client = RetryingClient(uri)
    experiment_id = ensure_experiment(uri, cfg.tracking.experiment)
    tags = {**run_tags(cfg), "data_hash": datamodule.data_hash, "torch_threads": str(cores.threads), "torch_threads_why": cores.why}
    checkpoints = Path(cfg.checkpoint_dir) / tags["config_hash"]
    with config_lock(checkpoints):
        return train_locked(cfg, datamodule, task, client, experiment_id, tags, checkpoints, cores)


def train_locked(cfg, datamodule, task, client: RetryingClient, experiment_id: str, tags: dict[str, str], checkpoints: Path, cores: SharedCores):
    """Skip to the configuration's newest run if it is FINISHED, resume it from last.ckpt if it is
    not, or train a new run; with reuse=same_code (the default) only a run of this code_version is
    skipped to or resumed, and one of other code is left as it is and retrained as a new run."""
    uri = cfg.tracking.uri
    previous = latest_run(client, experiment_id, tags["config_hash"])
    if code_changed(previous, cfg, checkpoints / "last.ckpt", tags["code_version"]):
        print(retraining_line(previous, tags), flush=True)
        previous = None  # a new run, from scratch
    if previous is not None and previous.info.status == "FINISHED" and not cfg.force:
        ranks.publish(checkpoints, None, None)  # nothing to train: ranks beside this one exit
        job.reuse(client, previous)
        # threads stay out of config_hash (like the CPU model, they change sums in the 4th digit, not
        # the configuration), but a skip that hides another thread count says so
        before = previous.data.tags.get("torch_threads")
        threads = f"; it ran with {before} torch threads, this run would use {tags['torch_threads']}" if before and before != tags["torch_threads"] else ""
        code = "" if same_code(previous, tags["code_version"]) else f", of other code, accepted by reuse=any_code: it ran {code_of(previous)}, this is code_version {tags['code_version']}"
        # tracking.* is not in config_hash: a run that logged no model is still this configuration's run
        model = "; it has no logged model (it ran with tracking.log_model=false)" if cfg.tracking.log_model and lineage.model_left_out(previous) else ""
        print(
            f"skipped: config_hash {tags['config_hash']} already has FINISHED run {previous.info.run_id} "
            f"(force=true reruns it{threads}){code}{model}; view it: {where_to_view(uri, experiment_id, previous.info.run_id)}",
            flush=True,
        )
        return previous.data.metrics
    resume = checkpoints / "last.ckpt"
    if previous is not None and previous.info.status != "FINISHED" and resume.is_file():
        run_id = previous.info.run_id  # a killed or failed run goes on where its checkpoint left it
        client.update_run(run_id, status="RUNNING")
        if not same_code(previous, tags["code_version"]):  # reuse=any_code: a run of two codes matches neither
            mixed = f"{previous.data.tags.get('code_version', 'none')}+{tags['code_version']}"
            client.set_tag(run_id, "code_version", mixed)
            log.info("resuming a run of code %s with code_version %s (reuse=any_code): its code_version is now %s", code_of(previous), tags["code_version"], mixed)
        log.info("resuming MLflow run %s from %s", run_id, resume)
    else:
        shutil.rmtree(checkpoints, ignore_errors=True)  # a forced rerun, or a run of other code, starts from scratch
        resume = None
        run_id = client.create_run(experiment_id, run_name=run_name(tags), tags=tags).info.run_id
        log.info("MLflow run %s (experiment %s)", run_id, cfg.tracking.experiment)
    ranks.publish(checkpoints, run_id, resume)
    try:
        scalars = fit_and_evaluate(cfg, datamodule, task, client, run_id, checkpoints, resume, cores)
    except KeyboardInterrupt:
        client.set_terminated(run_id, "KILLED")
        raise
    except BaseException:
        client.set_terminated(run_id, "FAILED")
        raise
    finally:
        ranks.withdraw(checkpoints)
    client.set_terminated(run_id, "FINISHED")
    print_results(scalars, tags, where_to_view(uri, experiment_id, run_id))
    return scalars


def retraining_line(previous, tags: dict[str, str]) -> str:
    """What a rerun says when it trains anew because the configuration's newest run ran other code."""
    status, run_id = previous.info.status, previous.info.run_id
    what = "" if status == "FINISHED" else ", not resumed from its checkpoint"
    this = f"{tags['git_sha'][:7]}{'-dirty' if tags['git_sha'].endswith('-dirty') else ''} (code_version {tags['code_version']})"
    return (
        f"retraining: config_hash {tags['config_hash']} has {status} run {run_id} from code {code_of(previous)}{what}, "
        f"this code is {this}; the old run stays as it is (reuse=any_code would {'reuse' if status == 'FINISHED' else 'resume'} it)"
    )


def follow(cfg: DictConfig, datamodule, task: PredictionTask, cores: SharedCores) -> dict[str, float]:
    """A rank beside rank zero (bench.run.ranks): trains along from rank zero's plan and logs nothing;
    rank zero alone evaluates and logs the run."""
    checkpoints = Path(cfg.checkpoint_dir) / config_hash(cfg)
    plan = ranks.await_plan(checkpoints)
    if plan["run_id"] is not None:
        fit(cfg, datamodule, task, checkpoints, Path(plan["resume"]) if plan["resume"] else None, False, cores)
    return {}


def sweep_job(cfg: DictConfig) -> float | None:
    """One job of a multirun. Its run joins the sweep (a run that train() reused is counted in it),
    and an error is recorded on a FAILED run instead of raised, so that the other jobs still run;
    the sweep exits non-zero at its end (bench.sweep)."""
    started_ms = int(time.time() * 1000)
    client = RetryingClient(cfg.tracking.uri)
    experiment_id = ensure_experiment(cfg.tracking.uri, cfg.tracking.experiment)
    tags = run_tags(cfg)
    try:
        result, error = train(cfg)["test/mse"], None
    except Exception as caught:
        result, error = None, caught
        job.log_failure(error)
    run = latest_run(client, experiment_id, tags["config_hash"])
    if error is not None and not (run and run.info.status == "FAILED" and run.info.end_time >= started_ms):
        run = client.create_run(experiment_id, run_name=run_name(tags), tags=tags)  # train() failed before it opened a run
        log_config(client, run.info.run_id, cfg)
        client.set_terminated(run.info.run_id, "FAILED")
    job.join(client, run, error)
    return result


@accept_presets(config_dir())
@hydra.main(version_base="1.3", config_path=config_dir(), config_name="config")
def main(cfg: DictConfig) -> float | None:
    quiet.install()
    if job.in_multirun() and ranks.is_leader():
        return sweep_job(cfg)
    try:
        return train(cfg).get("test/mse")  # None on a rank beside rank zero (bench.run.ranks)
    except ConfigError as error:
        if os.environ.get("HYDRA_FULL_ERROR") == "1":
            raise
        print(f"error: {error}", file=sys.stderr, flush=True)
        raise SystemExit(2) from None
