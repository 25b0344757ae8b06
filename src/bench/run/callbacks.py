"""Lightning callbacks the harness adds to every Trainer."""

from __future__ import annotations

import logging
import time

import lightning as L
import torch
from lightning.pytorch.callbacks import EarlyStopping, Timer
from lightning.pytorch.callbacks.early_stopping import EarlyStoppingReason

log = logging.getLogger("bench")


class TrainThroughput(L.Callback):
    """Sequences per second over training batches only (forward, backward, optimizer)."""

    def __init__(self):
        self.seconds, self.sequences = 0.0, 0

    def on_train_batch_start(self, trainer, module, batch, batch_idx):
        self._start = time.perf_counter()

    def on_train_batch_end(self, trainer, module, outputs, batch, batch_idx):
        self.seconds += time.perf_counter() - self._start
        self.sequences += len(batch["frames"])

    @property
    def per_second(self) -> float:
        return self.sequences / self.seconds if self.seconds else 0.0


class ValidateAtMaxSteps(L.Callback):
    """A run that `trainer.max_steps` stops mid-epoch still ends with a validation, so that best.ckpt
    exists and has seen the last weights. Lightning validates on a stop it is asked for
    (`should_stop`), not when max_steps ends the loop, so the stop is asked for one batch early."""

    def on_train_batch_end(self, trainer, module, outputs, batch, batch_idx):
        if 0 < trainer.max_steps <= trainer.global_step:
            trainer.should_stop = True


class EpochLines(L.Callback):
    """One log line per epoch with the figures the progress bar shows, for logs without a terminal
    (a sweep job's log, CI), where the bar would write a carriage-return update per batch."""

    def on_train_start(self, trainer, module):  # a run resumed from a mid-epoch checkpoint starts no epoch first
        self._start = time.perf_counter()

    def on_train_epoch_start(self, trainer, module):
        self._start = time.perf_counter()

    def on_train_epoch_end(self, trainer, module):  # Lightning calls it after the epoch's validation
        if not trainer.is_global_zero:  # several processes train one run: rank zero speaks for it
            return
        figures = "  ".join(f"{name} {float(value):.6g}" for name, value in trainer.progress_bar_metrics.items())
        epochs = f"/{trainer.max_epochs}" if trainer.max_epochs and trainer.max_epochs > 0 else ""  # none: max_steps ends it
        steps, seconds = trainer.estimated_stepping_batches, time.perf_counter() - self._start
        log.info("epoch %d%s  step %d/%d  %s  (%.1f s)", trainer.current_epoch + 1, epochs, trainer.global_step, steps, figures, seconds)


class PlateauStopping(EarlyStopping):
    """Lightning's EarlyStopping on val/loss with a relative `min_delta`: a validation improves only
    if it is at least `min_delta` (e.g. 0.01 = 1%) of the best's size below the best so far, whatever the loss's scale
    (PredNet's error units and a ConvLSTM's pixel MSE differ by orders of magnitude). After
    `patience` validations in a row without one, training stops: the run reached a plateau.
    bench.report.stats.plateau_at replays the same rule on a logged val/loss curve."""

    def __init__(self, patience: int, min_delta: float):
        super().__init__(monitor="val/loss", mode="min", patience=patience, min_delta=0.0, check_finite=False)
        self.relative_delta = min_delta

    def _evaluate_stopping_criteria(self, current):
        if torch.isfinite(self.best_score):  # Lightning's min mode improves when current - min_delta < best
            self.min_delta = -self.relative_delta * abs(float(self.best_score))  # a negative loss (an NLL) too: bench.report.stats.improves
        return super()._evaluate_stopping_criteria(current)

    @property
    def plateaued(self) -> bool:
        return self.stopping_reason == EarlyStoppingReason.PATIENCE_EXHAUSTED


def stopping_reason(trainer: L.Trainer, plateau: PlateauStopping | None) -> str:
    """How training ended: `plateau` (early stopping), `max_time` (Lightning's Timer) or `budget`
    (max_steps or max_epochs, still improving by the stopping rule)."""
    if plateau is not None and plateau.plateaued:
        return "plateau"
    timer = next((callback for callback in trainer.callbacks if isinstance(callback, Timer)), None)
    if timer is not None and timer.time_remaining() is not None and timer.time_remaining() <= 0:
        return "max_time"
    return "budget"
