"""The metric code: an oracle scores 0, copy-last exactly 2/96 on the 8 x 12 world, t = 0 left out."""

from __future__ import annotations

import pytest
import torch

from bench.run.metrics import Evaluation
from data.minimal import MinimalDataModule
from models.copylast import CopyLast


class Oracle(torch.nn.Module):
    """Returns the true frames (and the true counterfactual cannot be known: it is not tested)."""

    def forward(self, frames, actions, extrap_start=None):
        return frames.clone()


class ActionOracle(torch.nn.Module):
    """The minimal world's law, written out: x̂_t = x_{t-1} with the pixel moved by a_{t-1} (rows
    and columns wrap around), x̂_0 blank. `moves[k]` is (d_row, d_col) for one-hot action k, as the
    world's docstring states them. In closed loop from `extrap_start`, x̂_{t-1} stands in for x_{t-1}
    (x_0..x_{extrap_start-1} are read, nothing later)."""

    MOVES = {"right_down": [(0, 1), (1, 0)], "four": [(0, 1), (1, 0), (0, -1), (-1, 0)]}  # right, down, left, up

    def __init__(self, actions: str = "right_down"):
        super().__init__()
        self.moves = self.MOVES[actions]

    def move(self, frame, action):  # frame [B, C, H, W], action [B, A] one-hot
        assert action.shape[-1] == len(self.moves) and ((action == 0) | (action == 1)).all() and (action.sum(-1) == 1).all()
        shifted = [torch.roll(frame, shifts=move, dims=(-2, -1)) for move in self.moves]
        return sum(action[:, k, None, None, None] * shifted[k] for k in range(len(self.moves)))

    def forward(self, frames, actions, extrap_start=None):
        predictions = [torch.zeros_like(frames[:, 0])]
        for t in range(1, frames.shape[1]):
            closed_loop = extrap_start is not None and t - 1 >= extrap_start
            previous = predictions[-1] if closed_loop else frames[:, t - 1]
            predictions.append(self.move(previous, actions[:, t - 1]))
        return torch.stack(predictions, dim=1)


def minimal_world(**settings):
    return MinimalDataModule(height=8, width=12, seq_len=10, batch_size=16, num_sequences={"train": 16, "val": 16, "test": 64}, **settings)


def evaluate(model, **settings):
    world = minimal_world(**settings)
    evaluation = Evaluation(seq_len=10, context=2, horizon=8, subsets=world.subsets)
    for batch in world.test_dataloader():
        evaluation.update(model, batch)
    return evaluation.compute()


def test_oracle_scores_zero():
    scalars, curves = evaluate(Oracle())
    assert scalars["test/mse"] == 0 and scalars["test/mae"] == 0 and scalars["rollout/mse"] == 0
    assert scalars["test/ssim"] == pytest.approx(1.0)
    assert scalars["baseline/copylast_mse"] == pytest.approx(2 / 96, abs=1e-12)
    assert len(curves["test/mse_t"]) == 9  # t = 1..9; t = 0 is never scored


def test_copylast_is_exactly_two_pixels_in_96():
    scalars, curves = evaluate(CopyLast())
    assert scalars["test/mse"] == pytest.approx(2 / 96, abs=1e-12)
    assert scalars["test/mse"] == scalars["baseline/copylast_mse"]
    assert all(value == pytest.approx(2 / 96, abs=1e-12) for value in curves["test/mse_t"])
    assert scalars["cf/sensitivity"] == 0  # it ignores the action
    assert scalars["cf/mse"] == pytest.approx(2 / 96, abs=1e-12)
    assert scalars["test/psnr"] == pytest.approx(10 * torch.log10(torch.tensor(96 / 2)).item(), rel=1e-6)


@pytest.mark.parametrize("name", ["prednet", "convlstm"])
def test_action_blind_models_are_insensitive_to_counterfactual_actions(name):
    """Sensitivity exactly 0, and the other action's frame is predicted no better than the true one."""
    from models.convlstm import ConvLSTMPredictor
    from models.prednet import PredNet

    torch.manual_seed(0)
    model = PredNet(stack_sizes=[1, 8], r_stack_sizes=[8, 8]) if name == "prednet" else ConvLSTMPredictor(hidden_sizes=[8, 8])
    with torch.no_grad():
        scalars, curves = evaluate(model)
    assert scalars["cf/sensitivity"] == 0
    assert scalars["cf/mse"] >= 0.9 * curves["test/mse_t"][-1]


@pytest.mark.parametrize("actions", ["right_down", "four"])
def test_action_aware_oracle_scores_zero_and_moves_two_pixels_per_counterfactual(actions):
    """x̂_t = x_{t-1} moved by a_{t-1}: zero error one step ahead, in closed loop (on its own
    predictions) and against the counterfactual frame; the other action puts the pixel elsewhere,
    so the prediction changes in exactly two of 96 pixels (cf/sensitivity = 2/96)."""
    oracle = ActionOracle(actions)
    batch = next(iter(minimal_world(actions=actions).test_dataloader()))
    frames, context = batch["frames"], 2
    garbage = frames.clone()
    garbage[:, context:] = torch.rand_like(frames[:, context:])  # the closed loop must not read these
    assert torch.equal(oracle(garbage, batch["actions"], extrap_start=context), oracle(frames, batch["actions"], extrap_start=context))

    scalars, curves = evaluate(oracle, actions=actions)
    for key in ("test/mse", "test/mae", "test/mse_wrap", "rollout/mse", "rollout/mse_closed", "cf/mse"):
        assert scalars[key] == 0, f"{key} = {scalars[key]}"  # test/mse_wrap: steps where the pixel wrapped around a border
    assert all(value == 0 for value in curves["test/mse_t"]) and len(curves["test/mse_t"]) == 9
    assert all(value == 0 for value in curves["rollout/mse_h"]) and len(curves["rollout/mse_h"]) == 8
    assert scalars["cf/sensitivity"] == pytest.approx(2 / 96, abs=1e-12)
    assert scalars["baseline/copylast_mse"] == pytest.approx(2 / 96, abs=1e-12)


def test_metrics_stay_fp32_under_bf16_mixed():
    """Lightning runs test_step under autocast with bf16-mixed: the scores must not change with it
    (torchmetrics' SSIM convolves, and autocast would run that in bf16)."""
    datamodule = minimal_world(seed=0)
    datamodule.setup()
    scores = []
    for autocast in (False, True):
        evaluation = Evaluation(datamodule.seq_len, context=4, horizon=4)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):
            for batch in datamodule.test_dataloader():
                evaluation.update(CopyLast(), batch)
        scores.append(evaluation.compute()[0])
    assert scores[1] == pytest.approx(scores[0], rel=1e-6)
