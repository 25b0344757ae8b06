"""The one LightningModule that trains and evaluates every model.

A model is any nn.Module with `forward(frames, actions, extrap_start=None) -> predictions`
(docs/contract.md's shapes). If it also has `loss(frames, actions, extrap_start=None) -> (loss, predictions)`,
that is its training objective (PredNet's weighted error units); otherwise the objective is the
pixel MSE over t >= 1.

Closed-loop training (`extrap_start`, conf/train/): from epoch `extrap_from_epoch` on, the
objective is computed with the model's own predictions fed back from step `extrap_start`. The
validation loss is that closed-loop objective in every epoch, so best.ckpt is the checkpoint
that extrapolates best, whichever phase it comes from.
"""

from __future__ import annotations

from functools import partial

import lightning as L
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from bench.run.metrics import Evaluation


class NonFiniteLoss(FloatingPointError):
    pass


def objective(model: nn.Module, frames: Tensor, actions: Tensor, extrap_start: int | None = None) -> tuple[Tensor, Tensor]:
    """(training loss, predictions): the model's own loss if it has one, else pixel MSE over t >= 1."""
    if hasattr(model, "loss"):
        return model.loss(frames, actions, extrap_start)
    predictions = model(frames, actions, extrap_start)
    return F.mse_loss(predictions[:, 1:], frames[:, 1:]), predictions


class PredictionTask(L.LightningModule):
    def __init__(self, model: nn.Module, optimizer: partial, evaluation: Evaluation, extrap_start: int | None = None, extrap_from_epoch: int = 0):
        super().__init__()
        self.model = model
        self.make_optimizer = optimizer
        self.evaluation = evaluation
        self.extrap_start, self.extrap_from_epoch = extrap_start, extrap_from_epoch
        self.results: tuple[dict, dict] | None = None

    def objective(self, batch: dict[str, Tensor], extrap_start: int | None = None) -> tuple[Tensor, Tensor]:
        return objective(self.model, batch["frames"], batch["actions"], extrap_start)

    def training_step(self, batch: dict[str, Tensor], batch_idx: int) -> Tensor:
        closed_loop = self.extrap_start is not None and self.current_epoch >= self.extrap_from_epoch
        loss, _ = self.objective(batch, self.extrap_start if closed_loop else None)
        if not torch.isfinite(loss):
            raise NonFiniteLoss(
                f"train/loss is {loss.item()} at step {self.global_step} (epoch {self.current_epoch}): "
                "lower optim.lr or check the data"
            )
        self.log("train/loss", loss, prog_bar=True)
        return loss

    def validation_step(self, batch: dict[str, Tensor], batch_idx: int) -> None:
        loss, predictions = self.objective(batch, self.extrap_start)
        if self.extrap_start is not None:  # val/mse stays the one-step error
            predictions = self.model(batch["frames"], batch["actions"])
        mse = F.mse_loss(predictions[:, 1:], batch["frames"][:, 1:])
        # sync_dist: under several processes every rank sees its share of val, and early stopping and
        # best.ckpt must judge the mean over all of it (a no-op in one process)
        self.log_dict({"val/loss": loss, "val/mse": mse}, prog_bar=True, batch_size=len(predictions), sync_dist=True)

    def test_step(self, batch: dict[str, Tensor], batch_idx: int) -> None:
        self.evaluation.update(self.model, batch)

    def on_test_epoch_end(self) -> None:
        self.results = self.evaluation.compute()

    def configure_optimizers(self):
        return self.make_optimizer(self.model.parameters())
