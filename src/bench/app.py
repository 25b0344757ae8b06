"""`python -m bench`: compose the config, train, evaluate, log to MLflow, print the results."""

from __future__ import annotations

import contextlib
import logging
import os
import sys
import shutil
import time
from pathlib import Path

import hydra
import lightning as L
import torch
from filelock import FileLock, Timeout
from hydra.core.hydra_config import HydraConfig
from hydra.utils import instantiate
from lightning.fabric.utilities.throughput import measure_flops
from lightning.pytorch.callbacks import ModelCheckpoint, Timer
from mlflow.entities import Param, RunTag
from omegaconf import DictConfig, OmegaConf

from bench import figures, lineage, quiet, ranks, sweep, trainer_args  # trainer_args also registers the trainer/lightning config
from bench.callbacks import EpochLines, PlateauStopping, TrainThroughput, ValidateAtMaxSteps, stopping_reason
from bench.components import build, check_run_keys, check_settings, set_up
from bench.cores import SharedCores
from bench.errors import ConfigError
from bench.metrics import Evaluation
from bench.provenance import code_changed, code_of, same_code, source_tags
from bench.task import PredictionTask
from bench.tracking import (
    RunLogger, RetryingClient, check_uri, config_hash, ensure_experiment, latest_run, log_config, log_results, resolved_config, seeded_params, where_to_view,
)  # fmt: skip
from models.prednet import CLOSED_LOOP_MODES

log = logging.getLogger("bench")


def config_dir() -> str:
    """conf/ at the repository root (source or editable install), else the copy in the wheel."""
    here = Path(__file__).resolve().parent
    checkout = here.parents[1] / "conf"
    return str(checkout if (checkout / "config.yaml").is_file() else here / "conf")


@torch.no_grad()
def flops_per_frame(model, batch: dict) -> float:
    """Lightning's measure_flops (torch's FlopCounterMode) of one forward pass, per frame."""
    frames, actions = batch["frames"], batch["actions"]
    return measure_flops(model, lambda: model(frames, actions)) / (frames.shape[0] * frames.shape[1])


def choice(group: str) -> str:
    return HydraConfig.get().runtime.choices.get(group, "?") if HydraConfig.initialized() else "?"


def run_tags(cfg: DictConfig) -> dict[str, str]:
    """The tags of a run that need no data: what it is, which code, and its sweep (bench.sweep)."""
    tags = {"model": choice("model"), "data": choice("data"), "seed": str(cfg.seed), "config_hash": config_hash(cfg)}
    tags |= {"seeded_params": ",".join(seeded)} if (seeded := seeded_params(cfg)) else {}
    return tags | source_tags() | sweep.job_tags()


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
    trainer_args.check(cfg.trainer)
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
        lock.acquire()
    try:
        yield
    finally:
        lock.release()


def train(cfg: DictConfig) -> dict[str, float]:
    """One run: returns the logged scalars. Raises ConfigError before anything is written."""
    check_run_keys(cfg)
    with SharedCores(cfg.threads) as cores:  # its slot of the machine's cores (bench.cores), for the whole run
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
        sweep.reuse(client, previous)
        # threads stay out of config_hash (like the CPU model, they change sums in the 4th digit, not
        # the configuration), but a skip that hides another thread count says so
        before = previous.data.tags.get("torch_threads")
        threads = f"; it ran with {before} torch threads, this run would use {tags['torch_threads']}" if before and before != tags["torch_threads"] else ""
        code = "" if same_code(previous, tags["code_version"]) else f", of other code, accepted by reuse=any_code: it ran {code_of(previous)}, this is code_version {tags['code_version']}"
        print(
            f"skipped: config_hash {tags['config_hash']} already has FINISHED run {previous.info.run_id} "
            f"(force=true reruns it{threads}){code}; view it: {where_to_view(uri, experiment_id, previous.info.run_id)}",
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
    """A rank beside rank zero (bench.ranks): trains along from rank zero's plan and logs nothing;
    rank zero alone evaluates and logs the run."""
    checkpoints = Path(cfg.checkpoint_dir) / config_hash(cfg)
    plan = ranks.await_plan(checkpoints)
    if plan["run_id"] is not None:
        fit(cfg, datamodule, task, checkpoints, Path(plan["resume"]) if plan["resume"] else None, False, cores)
    return {}


def fit(cfg, datamodule, task: PredictionTask, checkpoints: Path, resume: Path | None, logger, cores: SharedCores):
    """Lightning's fit (from `resume` if given) with the harness's callbacks: (trainer, its
    ModelCheckpoint, its PlateauStopping or None, its TrainThroughput, training seconds)."""
    throughput = TrainThroughput()
    # last.ckpt after every validation, so a killed run resumes from its last finished epoch.
    checkpoint = ModelCheckpoint(dirpath=checkpoints, filename="best", monitor="val/loss", save_last=True)
    plateau = PlateauStopping(cfg.train.patience, cfg.train.min_delta) if cfg.train.patience is not None else None
    # Lightning's Timer keeps the training time in every checkpoint, so a resumed run counts the
    # time before its kill too; trainer.max_time brings Lightning's own Timer instead.
    timers = [Timer()] if cfg.trainer.get("max_time") is None else []
    callbacks = [cores, throughput, checkpoint, ValidateAtMaxSteps(), *timers, *([plateau] if plateau else []), *([] if progress_bar(cfg) else [EpochLines()])]
    trainer = build("trainer", cfg.trainer, logger=logger, callbacks=callbacks, enable_progress_bar=progress_bar(cfg))
    if any(p.requires_grad for p in task.model.parameters()):  # copy-last has nothing to train
        with ranks.launching():
            trainer.fit(task, datamodule=datamodule, ckpt_path=resume)
    (timer,) = (callback for callback in trainer.callbacks if isinstance(callback, Timer))
    return trainer, checkpoint, plateau, throughput, timer.time_elapsed("train")  # before test(), which reloads best.ckpt's states


def progress_bar(cfg) -> bool:
    bar = cfg.trainer.enable_progress_bar
    return sys.stderr.isatty() if bar is None else bar


def fit_and_evaluate(cfg, datamodule, task: PredictionTask, client: RetryingClient, run_id: str, checkpoints: Path, resume: Path | None, cores: SharedCores):
    """Train (from `resume` if given), test, log; returns the scalars."""
    logger = RunLogger(tracking_uri=cfg.tracking.uri, run_id=run_id)
    if resume is None:
        log_config(client, run_id, cfg)
        log_deviations(client, run_id, task.model, datamodule)
        client.log_inputs(run_id, datasets=lineage.dataset_inputs(choice("data"), OmegaConf.to_container(cfg.data, resolve=True), datamodule))
    trainer, checkpoint, plateau, throughput, train_seconds = fit(cfg, datamodule, task, checkpoints, resume, logger, cores)
    trainable = any(p.requires_grad for p in task.model.parameters())
    ended = stopping_tags(checkpoint, trainer, plateau) if trainable else {}  # before test(), which reloads best.ckpt's callback states
    client.set_tag(run_id, "evaluated_checkpoint", evaluated_checkpoint(checkpoint, trainer) if trainable else "none (nothing to train)")
    processes = trainer.world_size
    if processes > 1:  # the other ranks have exited: the test split is scored once, whole, here
        trainer = tester(cfg, logger=logger, callbacks=[cores, checkpoint, *([plateau] if plateau else [])], enable_progress_bar=progress_bar(cfg))  # the fit's stateful callbacks, whose states best.ckpt holds
    task.eval()
    # The checkpoint with the lowest val/loss, as a user of ModelCheckpoint expects, not the last weights.
    best = checkpoint.best_model_path if trainable else ""  # none if no validation ran (trainer.limit_val_batches=0)
    scalars, curves = test(trainer, task, datamodule, ckpt_path=best or None)
    if trainable:
        client.log_batch(run_id, tags=[RunTag(key, value) for key, value in (ended | {"train_processes": str(processes)}).items()])
        log.info("training ended at step %s (%s); best.ckpt is step %s", ended["stopped_step"], ended["stopping_reason"], ended["best_step"])
    # every rank trains on its own share of each step's batches: the run's rate is the sum over ranks
    scalars.update({"perf/train_seq_per_s": throughput.per_second * processes, "train_time_s": train_seconds})
    log_results(client, run_id, scalars, curves)
    client.set_tag(run_id, "torch_threads", ",".join(map(str, sorted(cores.used))))  # more than one if runs beside it came or went
    log_artifacts(client, run_id, task.model, datamodule, curves)
    lineage.log_model(cfg.tracking.uri, client.get_run(run_id), task.model, datamodule, resolved_config(cfg))  # after the metrics, which it links
    return scalars


def tester(cfg, **kwargs) -> L.Trainer:
    """A one-process Trainer of cfg.trainer's accelerator and precision, so that the test split is
    scored once, whole, whatever strategy trained the model. After a multi-process fit the process
    group is closed first, so that no metric waits for ranks that are gone."""
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        torch.distributed.destroy_process_group()
    return build("trainer", cfg.trainer, devices=1, num_nodes=1, strategy="auto", **kwargs)


def test(trainer: L.Trainer, task: PredictionTask, datamodule, ckpt_path: str | None = None) -> tuple[dict[str, float], dict[str, list[float]]]:
    """The test split's scalars (with the model's size and cost) and curves."""
    trainer.test(task, datamodule=datamodule, verbose=False, ckpt_path=ckpt_path)
    scalars, curves = task.results
    scalars["params"] = float(sum(p.numel() for p in task.model.parameters()))
    scalars["flops_per_frame"] = flops_per_frame(task.model, next(iter(datamodule.test_dataloader())))
    return scalars, curves


def best_step(checkpoint: ModelCheckpoint, trainer: L.Trainer) -> int:
    """The training step of best.ckpt (the last step where no validation ran)."""
    if not checkpoint.best_model_path:
        return trainer.global_step
    return torch.load(checkpoint.best_model_path, map_location="cpu", weights_only=False)["global_step"]


def evaluated_checkpoint(checkpoint: ModelCheckpoint, trainer: L.Trainer) -> str:
    """Which weights the test split saw, in words: 'best.ckpt (step 448, val/loss 0.0012)'."""
    if not checkpoint.best_model_path:
        return f"final weights (step {trainer.global_step}; no validation ran, so no best.ckpt)"
    return f"{Path(checkpoint.best_model_path).name} (step {best_step(checkpoint, trainer)}, {checkpoint.monitor} {float(checkpoint.best_model_score):.6g})"


def stopping_tags(checkpoint: ModelCheckpoint, trainer: L.Trainer, plateau: PlateauStopping | None) -> dict[str, str]:
    """How training ended (docs/contract.md): best_step, stopped_step, stopping_reason and converged."""
    reason = stopping_reason(trainer, plateau)
    return {
        "best_step": str(best_step(checkpoint, trainer)), "stopped_step": str(trainer.global_step),
        "stopping_reason": reason, "converged": str(reason == "plateau").lower(),
    }  # fmt: skip


def log_deviations(client: RetryingClient, run_id: str, model, datamodule) -> None:
    """The model's departures from its paper (its `deviations()`), one param each: deviation.1, ...;
    the world's from the data it stands in for as deviation.data.1, ..."""
    notes = [(f"deviation.{i}", note) for i, note in enumerate(getattr(model, "deviations", list)(), start=1)]
    notes += [(f"deviation.data.{i}", note) for i, note in enumerate(getattr(datamodule, "deviations", list)(), start=1)]
    if notes:
        client.log_batch(run_id, params=[Param(key, note[:6000]) for key, note in notes])


def log_artifacts(client: RetryingClient, run_id: str, model, datamodule, curves: dict[str, list[float]]) -> None:
    import matplotlib.pyplot as plt
    import pandas as pd

    table = pd.DataFrame({"t": range(1, len(curves["test/mse_t"]) + 1), "mse": curves["test/mse_t"], "copylast_mse": curves["baseline/copylast_mse_t"]})
    client.log_text(run_id, table.to_csv(index=False), "curves/mse_t.csv")
    rollout = pd.DataFrame({"h": range(1, len(curves["rollout/mse_h"]) + 1), "mse": curves["rollout/mse_h"]})
    client.log_text(run_id, rollout.to_csv(index=False), "curves/rollout_mse_h.csv")
    examples = datamodule.example_sequences()
    for name, figure in (
        ("curves/error_curves.png", figures.error_curves(curves)),
        ("frames/predictions.png", figures.prediction_strips(model, examples)),
        ("frames/units.png", figures.unit_outputs(model, next(iter(examples.values())), step=min(3, datamodule.seq_len - 1))),
    ):
        if figure is not None:
            client.log_figure(run_id, figure, name)
            plt.close(figure)


def print_results(scalars: dict[str, float], tags: dict[str, str], view: str) -> None:
    subsets = sorted(name for name in scalars if name.startswith("test/mse_") and name != "test/mse_t")  # _wrap, _contact
    names = [
        "test/mse", "baseline/copylast_mse", *subsets, "test/mae", "test/psnr", "test/ssim", "rollout/mse", "rollout/mse_closed",
        "cf/mse", "cf/sensitivity", "params", "perf/train_seq_per_s", "train_time_s",
    ]  # fmt: skip
    width = max(map(len, names))
    lines = [f"results: model={tags['model']} data={tags['data']} seed={tags['seed']} config_hash={tags['config_hash']}"]
    lines += [f"  {name:<{width}}  {scalars[name]:.6g}" for name in names if name in scalars]
    lines.append(f"view it: {view}")
    print("\n".join(lines), flush=True)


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
        sweep.log_failure(error)
    run = latest_run(client, experiment_id, tags["config_hash"])
    if error is not None and not (run and run.info.status == "FAILED" and run.info.end_time >= started_ms):
        run = client.create_run(experiment_id, run_name=run_name(tags), tags=tags)  # train() failed before it opened a run
        log_config(client, run.info.run_id, cfg)
        client.set_terminated(run.info.run_id, "FAILED")
    sweep.join(client, run, error)
    return result


@sweep.accept_presets(config_dir())
@hydra.main(version_base="1.3", config_path=config_dir(), config_name="config")
def main(cfg: DictConfig) -> float | None:
    quiet.install()
    if sweep.in_multirun() and ranks.is_leader():
        return sweep_job(cfg)
    try:
        return train(cfg).get("test/mse")  # None on a rank beside rank zero (bench.ranks)
    except ConfigError as error:
        if os.environ.get("HYDRA_FULL_ERROR") == "1":
            raise
        print(f"error: {error}", file=sys.stderr, flush=True)
        raise SystemExit(2) from None
