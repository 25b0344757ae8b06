"""A run's training and scoring: Lightning's fit with the harness's callbacks, the test split on the
best checkpoint, how training ended, and what the run logs of it (scalars, curves, figures)."""

from __future__ import annotations

import logging
import sys
from pathlib import Path

import lightning as L
import torch
from lightning.fabric.utilities.throughput import measure_flops
from lightning.pytorch.callbacks import ModelCheckpoint, Timer
from mlflow.entities import Param, RunTag
from omegaconf import OmegaConf

from bench.config.components import build
from bench.config.identity import resolved_config
from bench.run import figures, ranks
from bench.run.callbacks import EpochLines, PlateauStopping, TrainThroughput, ValidateAtMaxSteps, stopping_reason
from bench.run.cores import SharedCores
from bench.run.job import choice
from bench.run.task import PredictionTask
from bench.tracking import lineage
from bench.tracking.store import RetryingClient, RunLogger, log_config, log_results

log = logging.getLogger("bench")


@torch.no_grad()
def flops_per_frame(model, batch: dict) -> float:
    """Lightning's measure_flops (torch's FlopCounterMode) of one forward pass, per frame."""
    frames, actions = batch["frames"], batch["actions"]
    return measure_flops(model, lambda: model(frames, actions)) / (frames.shape[0] * frames.shape[1])


def fit(cfg, datamodule, task: PredictionTask, checkpoints: Path, resume: Path | None, logger, cores: SharedCores):
    """Lightning's fit (from `resume` if given) with the harness's callbacks: (trainer, its
    ModelCheckpoint, its PlateauStopping or None, its TrainThroughput, training seconds)."""
    throughput = TrainThroughput()
    # best.ckpt at each new best val/loss, the weights a run is evaluated with; last.ckpt at every
    # validation, so that a killed run resumes from its last validated epoch (Lightning's save_last
    # writes last.ckpt only beside a new best: a run killed after a long plateau trained it again).
    checkpoint = ModelCheckpoint(dirpath=checkpoints, filename="best", monitor="val/loss")
    last = ModelCheckpoint(dirpath=checkpoints, filename="last", enable_version_counter=False)  # no monitor, top 1: the newest
    plateau = PlateauStopping(cfg.train.patience, cfg.train.min_delta) if cfg.train.patience is not None else None
    # Lightning's Timer keeps the training time in every checkpoint, so a resumed run counts the
    # time before its kill too; trainer.max_time brings Lightning's own Timer instead.
    timers = [Timer()] if cfg.trainer.get("max_time") is None else []
    callbacks = [cores, throughput, checkpoint, last, ValidateAtMaxSteps(), *timers, *([plateau] if plateau else []), *([] if progress_bar(cfg) else [EpochLines()])]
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
        stateful = [callback for callback in trainer.callbacks if isinstance(callback, (SharedCores, ModelCheckpoint, PlateauStopping))]  # whose states best.ckpt holds
        trainer = tester(cfg, logger=logger, callbacks=stateful, enable_progress_bar=progress_bar(cfg))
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
    client.set_tag(run_id, "torch_threads", cores.used_tag)
    log_artifacts(client, run_id, task.model, datamodule, curves, with_figures=cfg.tracking.log_figures)
    if cfg.tracking.log_model:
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


def log_artifacts(client: RetryingClient, run_id: str, model, datamodule, curves: dict[str, list[float]], with_figures: bool = True) -> None:
    """The per-step curves as CSV, and the run's figures unless with_figures=False (tracking.log_figures)."""
    import pandas as pd

    table = pd.DataFrame({"t": range(1, len(curves["test/mse_t"]) + 1), "mse": curves["test/mse_t"], "copylast_mse": curves["baseline/copylast_mse_t"]})
    client.log_text(run_id, table.to_csv(index=False), "curves/mse_t.csv")
    rollout = pd.DataFrame({"h": range(1, len(curves["rollout/mse_h"]) + 1), "mse": curves["rollout/mse_h"]})
    client.log_text(run_id, rollout.to_csv(index=False), "curves/rollout_mse_h.csv")
    if with_figures:
        log_figures(client, run_id, model, datamodule, curves)


def log_figures(client: RetryingClient, run_id: str, model, datamodule, curves: dict[str, list[float]]) -> None:
    import matplotlib.pyplot as plt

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
