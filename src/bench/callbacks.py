"""Lightning callbacks the harness adds to every Trainer."""

from __future__ import annotations

import logging
import time

import lightning as L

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

    def on_train_epoch_start(self, trainer, module):
        self._start = time.perf_counter()

    def on_train_epoch_end(self, trainer, module):  # Lightning calls it after the epoch's validation
        figures = "  ".join(f"{name} {float(value):.6g}" for name, value in trainer.progress_bar_metrics.items())
        epochs = f"/{trainer.max_epochs}" if trainer.max_epochs and trainer.max_epochs > 0 else ""  # none: max_steps ends it
        steps, seconds = trainer.estimated_stepping_batches, time.perf_counter() - self._start
        log.info("epoch %d%s  step %d/%d  %s  (%.1f s)", trainer.current_epoch + 1, epochs, trainer.global_step, steps, figures, seconds)
