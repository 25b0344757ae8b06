"""The one LightningModule that trains and evaluates every model.

A model is any nn.Module with `forward(frames, actions, extrap_start=None) -> predictions`
(SPEC's shapes). If it also has `loss(frames, actions) -> (loss, predictions)`, that is its
training objective (PredNet's weighted error units); otherwise the objective is the pixel MSE
over t >= 1.
"""

from __future__ import annotations

from functools import partial

import lightning as L
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from bench.metrics import Evaluation


class NonFiniteLoss(FloatingPointError):
    pass


class PredictionTask(L.LightningModule):
    def __init__(self, model: nn.Module, optimizer: partial, evaluation: Evaluation):
        super().__init__()
        self.model = model
        self.make_optimizer = optimizer
        self.evaluation = evaluation
        self.results: tuple[dict, dict] | None = None

    def objective(self, batch: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        frames, actions = batch["frames"], batch["actions"]
        if hasattr(self.model, "loss"):
            return self.model.loss(frames, actions)
        predictions = self.model(frames, actions)
        return F.mse_loss(predictions[:, 1:], frames[:, 1:]), predictions

    def training_step(self, batch: dict[str, Tensor], batch_idx: int) -> Tensor:
        loss, _ = self.objective(batch)
        if not torch.isfinite(loss):
            raise NonFiniteLoss(
                f"train/loss is {loss.item()} at step {self.global_step} (epoch {self.current_epoch}): "
                "lower optim.lr or check the data"
            )
        self.log("train/loss", loss, prog_bar=True)
        return loss

    def validation_step(self, batch: dict[str, Tensor], batch_idx: int) -> None:
        loss, predictions = self.objective(batch)
        mse = F.mse_loss(predictions[:, 1:], batch["frames"][:, 1:])
        self.log_dict({"val/loss": loss, "val/mse": mse}, prog_bar=True, batch_size=len(predictions))

    def test_step(self, batch: dict[str, Tensor], batch_idx: int) -> None:
        self.evaluation.update(self.model, batch)

    def on_test_epoch_end(self) -> None:
        self.results = self.evaluation.compute()

    def configure_optimizers(self):
        return self.make_optimizer(self.model.parameters())
