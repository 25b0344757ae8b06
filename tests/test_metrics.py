"""The metric code: an oracle scores 0, copy-last exactly 2/96 on the 8 x 12 world, t = 0 left out."""

from __future__ import annotations

import pytest
import torch

from bench.metrics import Evaluation
from data.minimal import MinimalDataModule
from models.copylast import CopyLast


class Oracle(torch.nn.Module):
    """Returns the true frames (and the true counterfactual cannot be known: it is not tested)."""

    def forward(self, frames, actions, extrap_start=None):
        return frames.clone()


def evaluate(model):
    world = MinimalDataModule(height=8, width=12, seq_len=10, batch_size=16, num_sequences={"train": 16, "val": 16, "test": 64})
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
