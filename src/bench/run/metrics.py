"""Evaluation metrics, per docs/contract.md: per-pixel means over t >= 1, every model scored on the same batches.

`StepErrors` accumulates squared and absolute error per time step so that one pass gives both the
mean and the per-step curve. PSNR is computed from the pooled MSE (10 log10(1 / mse), data range
1); SSIM uses torchmetrics' Gaussian window (11 x 11, sigma 1.5, reflect padding), averaged over
frames. On 8 x 12 frames the window covers the whole frame, so SSIM there is a global score:
a one-pixel shift scores about 0.28.
"""

from __future__ import annotations

import torch
from torch import Tensor
from torchmetrics import Metric
from torchmetrics.image import StructuralSimilarityIndexMeasure

from models.prednet import CLOSED_LOOP_MODES, autocast_off

SSIM_WINDOW = {"gaussian_kernel": True, "kernel_size": 11, "sigma": 1.5, "data_range": 1.0}


class StepErrors(Metric):
    """Sum of squared / absolute error and pixel count per step; optional mask of steps [B, S]."""

    full_state_update = False

    def __init__(self, num_steps: int):
        super().__init__()
        for name in ("sq", "abs", "count"):
            self.add_state(name, default=torch.zeros(num_steps, dtype=torch.float64), dist_reduce_fx="sum")

    def update(self, prediction: Tensor, target: Tensor, mask: Tensor | None = None) -> None:
        diff = (prediction - target).double().flatten(2)  # [B, S, pixels]
        weight = torch.ones(diff.shape[:2], dtype=diff.dtype, device=diff.device) if mask is None else mask.to(diff.dtype)
        self.sq += (diff.pow(2).sum(-1) * weight).sum(0)
        self.abs += (diff.abs().sum(-1) * weight).sum(0)
        self.count += weight.sum(0) * diff.shape[-1]

    def compute(self) -> dict[str, Tensor]:
        count = self.count.clamp(min=1)
        total = self.count.sum().clamp(min=1)
        return {
            "mse": self.sq.sum() / total,
            "mae": self.abs.sum() / total,
            "mse_t": self.sq / count,
        }


def psnr_from_mse(mse: Tensor) -> Tensor:
    return 10 * torch.log10(1.0 / mse.clamp(min=1e-12))


class Evaluation(torch.nn.Module):
    """Every test metric of one run; `update` per test batch, `compute` once at the end.

    One-step:        x̂_t from the true x_0..x_{t-1}, t = 1..T-1, against copy-last on the same frames.
    Closed loop:     x_0..x_{context-1} true, then own predictions; rollout/mse_h, h = 1..horizon,
                     scores x̂_{context+h-1}. h = 1 is still a one-step prediction from true frames;
                     rollout/mse_closed averages h >= 2 only, the steps made on own predictions.
                     Models with several closed loops (the PredNet family's `closed_loop`: lotter,
                     zero_error) are also scored in each, as rollout_<mode>/mse_h; rollout/ is the
                     model's own setting (eval.closed_loop).
    Counterfactual:  a_{T-2} replaced by the world's other action; x̂_{T-1} against the true frame
                     that action produces (cf/mse) and against the factual prediction
                     (cf/sensitivity, mean absolute change).
    """

    def __init__(self, seq_len: int, context: int, horizon: int, subsets: tuple[str, ...] = ()):
        super().__init__()
        self.context, self.horizon = context, horizon
        self.one_step = StepErrors(seq_len - 1)
        self.copylast = StepErrors(seq_len - 1)
        self.rollout = StepErrors(horizon)
        self.modes = torch.nn.ModuleDict({mode: StepErrors(horizon) for mode in CLOSED_LOOP_MODES})
        self.cf = StepErrors(1)
        self.cf_change = StepErrors(1)
        self.ssim = StructuralSimilarityIndexMeasure(**SSIM_WINDOW)
        self.subsets = torch.nn.ModuleDict({name: StepErrors(seq_len - 1) for name in subsets})
        self.subsets_copylast = torch.nn.ModuleDict({name: StepErrors(seq_len - 1) for name in subsets})

    def update(self, model, batch: dict[str, Tensor]) -> None:
        frames, actions = batch["frames"], batch["actions"]
        predictions = model(frames, actions)
        target = frames[:, 1:]
        self.one_step.update(predictions[:, 1:], target)
        self.copylast.update(frames[:, :-1], target)
        with autocast_off(frames.device.type):  # SSIM's convolutions in fp32 under bf16-mixed too
            self.ssim.update(predictions[:, 1:].flatten(0, 1).float(), target.flatten(0, 1))
        for name, metric in self.subsets.items():
            metric.update(predictions[:, 1:], target, batch[f"subset/{name}"][:, 1:])
            self.subsets_copylast[name].update(frames[:, :-1], target, batch[f"subset/{name}"][:, 1:])
        end = self.context + self.horizon
        target = frames[:, self.context : end]
        if isinstance(getattr(model, "closed_loop", None), str):  # the PredNet family: each loop once
            for mode, metric in self.modes.items():
                closed = model(frames[:, :end], actions[:, :end], extrap_start=self.context, closed_loop=mode)[:, self.context :]
                metric.update(closed, target)
                if mode == model.closed_loop:
                    self.rollout.update(closed, target)
        else:
            self.rollout.update(model(frames[:, :end], actions[:, :end], extrap_start=self.context)[:, self.context :], target)
        if "cf_actions" in batch:
            cf_actions = actions.clone()
            cf_actions[:, -2] = batch["cf_actions"]
            cf_prediction = model(frames, cf_actions)[:, -1:]
            self.cf.update(cf_prediction, batch["cf_frames"][:, None])
            self.cf_change.update(cf_prediction, predictions[:, -1:])

    def compute(self) -> tuple[dict[str, float], dict[str, list[float]]]:
        """(scalars, curves): curves are per-step lists, index 0 is t = 1 (or h = 1)."""
        one_step, copylast, rollout = self.one_step.compute(), self.copylast.compute(), self.rollout.compute()
        scalars = {
            "test/mse": one_step["mse"],
            "test/mae": one_step["mae"],
            "test/psnr": psnr_from_mse(one_step["mse"]),
            "test/ssim": self.ssim.compute(),
            "baseline/copylast_mse": copylast["mse"],
            "rollout/mse": rollout["mse"],
        }
        rollouts = {"rollout": rollout} | {f"rollout_{mode}": m.compute() for mode, m in self.modes.items() if m.count.sum() > 0}
        for name, result in rollouts.items():
            if self.horizon > 1:
                scalars[f"{name}/mse_closed"] = result["mse_t"][1:].mean()
        for name, metric in self.subsets.items():
            if metric.count.sum() > 0:  # a subset the test split never visits has no score
                scalars[f"test/mse_{name}"] = metric.compute()["mse"]
                scalars[f"baseline/copylast_mse_{name}"] = self.subsets_copylast[name].compute()["mse"]
        if self.cf.count.sum() > 0:
            scalars["cf/mse"] = self.cf.compute()["mse"]
            scalars["cf/sensitivity"] = self.cf_change.compute()["mae"]
        curves = {
            "test/mse_t": one_step["mse_t"],
            "baseline/copylast_mse_t": copylast["mse_t"],
        } | {f"{name}/mse_h": result["mse_t"] for name, result in rollouts.items()}
        return {k: float(v) for k, v in scalars.items()}, {k: v.tolist() for k, v in curves.items()}
