"""Every trainable model learns: a short training on the minimal world beats the blank frame, and
AFA-PredNet goes below the floor that no model blind to the action can pass.

A model that predicts a blank frame scores 1/96 there, half of copy-last's 2/96; the action-blind
floor is 0.5/96 and a model that uses the action goes below it. ConvLSTM with a sigmoid readout
sat at exactly 1/96 in every seed (blank is a stationary point of the pixel MSE through a saturated
sigmoid); this is the test that would have caught it.
"""

from __future__ import annotations

import pytest
import torch
from hydra.utils import instantiate

from bench.run.app import prepare
from bench.run.metrics import Evaluation
from bench.run.task import PredictionTask

BLANK = 1 / 96
BLIND_FLOOR = 0.5 / 96  # the best a model that ignores the action can do on random right/down moves
STEPS = 60  # Adam steps at the default lr per epoch; every model is below 0.8/96 after one
# 16, not the default 32: the same margins below each bar after the same steps, at two thirds of
# the CPU (a step here is mostly fixed cost, not arithmetic)
BATCH = 16


TRAINED: dict[tuple, dict] = {}  # (overrides, bf16, epochs) -> test metrics: the bf16 test reuses fp32's run


def short_training(make_cfg, overrides: list[str], bf16: bool = False, epochs: int = 1) -> dict[str, float]:
    """The test metrics after `epochs` x STEPS training steps through the harness's objective, on the
    real config; `bf16`: every forward under torch.autocast(bfloat16), as
    lightning.Trainer(precision="bf16-mixed") runs it."""
    key = (tuple(overrides), bf16, epochs)
    if key in TRAINED:
        return TRAINED[key]
    cfg = make_cfg([*overrides, f"data.batch_size={BATCH}", f"data.num_sequences.train={STEPS * BATCH}", "data.num_sequences.val=32", "data.num_sequences.test=128"])
    torch.manual_seed(0)
    datamodule, model = prepare(cfg)
    task = PredictionTask(model, instantiate(cfg.optim), None)
    optimizer = task.configure_optimizers()
    for batch in (batch for _ in range(epochs) for batch in datamodule.train_dataloader()):  # STEPS batches an epoch
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            loss, _ = task.objective(batch)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    evaluation = Evaluation(datamodule.seq_len, cfg.eval.context, cfg.eval.horizon)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
        for batch in datamodule.test_dataloader():
            evaluation.update(model, batch)
    TRAINED[key] = evaluation.compute()[0]
    return TRAINED[key]


@pytest.mark.parametrize("model", ["prednet", "afa", "concat", "convlstm", "convlstm_concat", "predrnn", "predrnn_action", "simvp", "simvp_action"])
def test_every_trainable_model_beats_the_blank_frame(make_cfg, model):
    # PredRNN starts slowly: its decoupling term (0.1 |cos|) outweighs the pixel MSE at first, and
    # four ST-LSTM layers deep, the default run leaves the blank frame after about 250 steps (700
    # with the action). One layer without the term shows in 60 steps that cell and readout learn.
    settings = ["model.hidden_sizes=[8]", "model.decouple_beta=0"] if model.startswith("predrnn") else []
    mse = short_training(make_cfg, [f"model={model}", *settings])["test/mse"]
    assert mse < 0.9 * BLANK, f"{model}: test/mse {mse:.5f} after {STEPS} steps, blank frame {BLANK:.5f}"


@pytest.mark.parametrize("model", ["afa"])
def test_bf16_mixed_learns_as_fp32_does(make_cfg, model):
    """bf16-mixed trains to within 20% of fp32's test/mse after the same steps (and below the blank frame)."""
    fp32, bf16 = (short_training(make_cfg, [f"model={model}"], bf16=bf16)["test/mse"] for bf16 in (False, True))
    assert bf16 < 0.9 * BLANK and abs(bf16 - fp32) < 0.2 * fp32, f"{model}: bf16 test/mse {bf16:.5f}, fp32 {fp32:.5f}"


def test_afa_uses_the_action(make_cfg):
    """Below the blank frame is not enough: prednet gets there, and so would an AFA whose action
    path learned nothing. After 2 x STEPS steps AFA is below the action-blind floor (0.0019 here
    against 0.0052) and its prediction changes with the action (cf/sensitivity 0.016; exactly 0
    for an action-blind model)."""
    metrics = short_training(make_cfg, ["model=afa"], epochs=2)
    assert metrics["test/mse"] < BLIND_FLOOR, f"afa: test/mse {metrics['test/mse']:.5f} after {2 * STEPS} steps, action-blind floor {BLIND_FLOOR:.5f}"
    assert metrics["cf/sensitivity"] > 1e-3
