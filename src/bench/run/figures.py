"""Figures logged with every run: predicted vs true frames, per-step error curves, unit outputs."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402


def _show(axis, image, title: str | None = None) -> None:
    """A [H, W] map in grey, or a [C, H, W] frame: in colour if it has 3 channels, else their mean."""
    if image.dim() == 3:
        image = image.permute(1, 2, 0) if image.shape[0] == 3 else image.mean(0)
    axis.imshow(image.detach().clamp(0, 1).cpu().numpy(), cmap="gray", vmin=0.0, vmax=1.0, interpolation="nearest")
    axis.set_xticks([])
    axis.set_yticks([])
    if title:
        axis.set_title(title, fontsize=8)


@torch.no_grad()
def prediction_strips(model, examples: dict[str, dict]):
    """Paper Fig. 2-5 (and 9-10): per example, a row of true frames over a row of predictions.

    An example with `arrows` ([T, 4] pixels: column, row, d column, d row) draws a_t on the true x_t:
    the push world's commanded displacement, from the end effector."""
    rows = [(name, kind) for name in examples for kind in ("true", "predicted")]
    columns = max(len(example["steps"]) for example in examples.values())
    tile = 1.4 if next(iter(examples.values()))["frames"].shape[-1] <= 16 else 2.0  # inches: 32 x 32 frames larger
    figure, axes = plt.subplots(len(rows), columns, figsize=(tile * columns, (tile - 0.2) * len(rows)), squeeze=False)
    for name, example in examples.items():
        predictions = model(example["frames"][None], example["actions"][None])[0]
        for kind, frames in (("true", example["frames"]), ("predicted", predictions)):
            row = rows.index((name, kind))
            for column, (step, label) in enumerate(zip(example["steps"], example["labels"])):
                _show(axes[row, column], frames[step], label if row % 2 == 0 else None)
                if kind == "true" and "arrows" in example:
                    x, y, dx, dy = example["arrows"][step].tolist()
                    axes[row, column].arrow(x, y, dx, dy, color="red", width=0.25, head_width=1.2, head_length=0.8, length_includes_head=True)
            axes[row, 0].set_ylabel(f"{name}\n{kind}", fontsize=8)
            for column in range(len(example["steps"]), columns):
                axes[row, column].axis("off")
    figure.tight_layout()
    return figure


def error_curves(curves: dict[str, list[float]]):
    """One-step error per t against copy-last, and the closed-loop error per horizon step."""
    figure, (one_step, rollout) = plt.subplots(1, 2, figsize=(9, 3.2))
    steps = range(1, len(curves["test/mse_t"]) + 1)
    one_step.plot(steps, curves["test/mse_t"], marker="o", label="model")
    one_step.plot(steps, curves["baseline/copylast_mse_t"], marker="s", linestyle="--", label="copy-last")
    one_step.set(xlabel="t", ylabel="one-step MSE", title="test/mse_t", yscale="log")
    one_step.legend()
    horizon = range(1, len(curves["rollout/mse_h"]) + 1)
    # The PredNet family is scored in each closed loop (rollout_<mode>/mse_h); other models in their one.
    modes = {key.split("/")[0].removeprefix("rollout_"): key for key in curves if key.startswith("rollout_")} or {"model": "rollout/mse_h"}
    for label, key in modes.items():
        rollout.plot(horizon, curves[key], marker="o", label=label)
    rollout.set(xlabel="h (step after the context; h = 1 from true frames)", ylabel="MSE", title="closed loop, mse_h", yscale="log")
    rollout.legend()
    figure.tight_layout()
    return figure


@torch.no_grad()
def unit_outputs(model, example: dict, step: int):
    """Paper Fig. 6-7: each generative unit's output and their modulated mix, per layer.

    Shows the channel mean of each unit of every layer at `step`, for a model with generative
    units to mix (the PredNet family's `mix_units`, whose `run` returns states with `units`);
    returns None for other models.
    """
    if not hasattr(model, "mix_units"):
        return None
    _, _, states = model.run(example["frames"][None], example["actions"][None])
    state = states[step]
    layers = len(state["units"])
    units = state["units"][0].shape[1]
    figure, axes = plt.subplots(layers, units + 1, figsize=(1.8 * (units + 1), 1.6 * layers), squeeze=False)
    for layer in range(layers):
        maps = [state["units"][layer][0, unit].mean(0) for unit in range(units)] + [state["R"][layer][0].mean(0)]
        low, high = min(m.min() for m in maps), max(m.max() for m in maps)
        for column, image in enumerate(maps):
            title = f"GU {column + 1}, layer {layer}" if column < units else f"mix R, layer {layer}"
            _show(axes[layer, column], (image - low) / (high - low + 1e-8), title)
    figure.tight_layout()
    return figure


def control_strips(shown: list[tuple[str, dict]], space):
    """bench.control: per episode (an `act` result) a row of the goal, the context frames and the
    frames the model's plan produced, each executed frame titled with the action that led to it
    (`space.describe`)."""
    columns = max(1 + len(result["frames"]) for _, result in shown)
    figure, axes = plt.subplots(len(shown), columns, figsize=(1.4 * columns, 1.5 * len(shown)), squeeze=False)
    for row, (title, result) in enumerate(shown):
        context = len(result["frames"]) - len(result["actions"])
        _show(axes[row, 0], result["goal"], "goal")
        for t, frame in enumerate(result["frames"]):
            label = f"x{t} (context)" if t < context else f"x{t} after {space.describe(result['actions'][t - context])}"
            _show(axes[row, 1 + t], frame, label)
        for column in range(1 + len(result["frames"]), columns):
            axes[row, column].axis("off")
        axes[row, 0].set_ylabel(title, fontsize=8)
    figure.tight_layout()
    return figure
