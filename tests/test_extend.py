"""bench.extend: a finished sweep's runs continued under another stopping rule or budget."""

from __future__ import annotations

import pytest
import torch
from mlflow.entities import Metric
from mlflow.tracking import MlflowClient

from bench.extend import continued_state, seen
from conftest import QUICK, run_cli

TWO_EPOCHS = [arg for arg in QUICK if not arg.startswith("trainer.max_epochs")] + ["trainer.max_epochs=2", "threads=1", "model=prednet"]


def runs(folder):
    client = MlflowClient(tracking_uri=f"sqlite:///{folder / 'mlflow.db'}")
    return client, client.search_runs([client.get_experiment_by_name("bench").experiment_id])


def test_the_rules_state_is_replayed_and_the_best_checkpoint_moves(tmp_path):
    old, new = tmp_path / "aaa", tmp_path / "bbb"
    checkpoint = {
        "global_step": 40,
        "callbacks": {
            "PlateauStopping{'monitor': 'val/loss', 'mode': 'min'}": {"wait_count": 5, "stopped_epoch": 4, "best_score": torch.tensor(0.99), "patience": 5, "stopping_reason": 1, "stopping_reason_message": "x"},
            "ModelCheckpoint{'monitor': 'val/loss'}": {"best_model_path": str(old / "best.ckpt"), "dirpath": str(old), "best_k_models": {str(old / "best.ckpt"): torch.tensor(0.5)}, "kth_value": torch.tensor(0.5)},
            "Timer": {"time_elapsed": {"train": 12.0}},
        },
    }  # fmt: skip
    # 0.499 is not 0.2% below 0.5: the new rule's best stays 0.5, and one validation has waited
    state = continued_state(checkpoint, old, new, 10, 0.002, [1.0, 0.995, 0.99, 0.5, 0.499])["callbacks"]
    plateau = state["PlateauStopping{'monitor': 'val/loss', 'mode': 'min'}"]
    assert (plateau["patience"], plateau["wait_count"], float(plateau["best_score"]), plateau["stopping_reason"]) == (10, 1, 0.5, 0)
    kept = state["ModelCheckpoint{'monitor': 'val/loss'}"]
    assert kept["best_model_path"] == str(new / "best.ckpt") and kept["dirpath"] == str(new) and list(kept["best_k_models"]) == [str(new / "best.ckpt")]
    assert state["Timer"] == {"time_elapsed": {"train": 12.0}}  # the training time so far goes on counting
    assert "PlateauStopping{'monitor': 'val/loss', 'mode': 'min'}" not in continued_state(checkpoint, old, new, None, 0.002, [1.0])["callbacks"]


def test_the_rule_is_replayed_on_the_validations_the_checkpoint_has_seen():
    """Lightning writes last.ckpt with each new best: a run that stopped at step 576 may resume from
    step 256, and the validations after it are trained again, not counted twice."""
    history = [Metric("val/loss", value, 0, step) for step, value in zip(range(63, 576, 64), [9, 8, 7, 6, 6.1, 6.2, 6.3, 6.2, 6.4])]
    assert seen(reversed(history), 256) == [9, 8, 7, 6]  # logged at steps 63, 127, 191, 255


def test_a_sweep_continued_to_a_larger_budget_equals_one_trained_straight_through(tmp_path):
    """Two epochs, continued to three by bench.extend and that continuation to four, give the test
    error of four epochs in one run: each continuation resumes the run before it from its last.ckpt,
    holds its validations and says which run it extends; a setting that changes what is trained is
    refused in one line."""
    sweep_dir, straight_dir = tmp_path / "sweep", tmp_path / "straight"
    sweep_dir.mkdir(), straight_dir.mkdir()
    first = run_cli(["-m", *TWO_EPOCHS], sweep_dir)
    assert first.returncode == 0, first.stderr[-2000:]
    straight = run_cli([*TWO_EPOCHS, "trainer.max_epochs=4"], straight_dir)
    assert straight.returncode == 0, straight.stderr[-2000:]

    refused = run_cli(["model_comparison", "model.num_gu=4"], sweep_dir, module="bench.extend")
    assert refused.returncode == 2 and refused.stderr.count("\n") == 1 and "'model.num_gu=4'" in refused.stderr, refused.stderr

    client, found = runs(sweep_dir)
    (old,) = [run for run in found if run.data.tags.get("sweep_parent") != "true"]
    sweep_id = old.data.tags["sweep_id"]
    extended = run_cli([sweep_id, "trainer.max_epochs=3"], sweep_dir, module="bench.extend")
    assert extended.returncode == 0, extended.stderr[-2000:]
    assert f"{old.info.run_id}: continued as run" in extended.stdout and "resuming MLflow run" in extended.stdout + extended.stderr
    (middle,) = [r for r in runs(sweep_dir)[1] if r.data.tags.get("extends_run") == old.info.run_id]
    assert middle.info.status == "FINISHED" and middle.data.tags["extends_step"] == old.data.tags["stopped_step"]
    assert middle.data.tags["sweep_id"] != sweep_id  # the continuation is a sweep of its own, reported as one

    # and that sweep continued in turn (a budget raised twice), its own budget override replaced
    again = run_cli([middle.data.tags["sweep_id"], "trainer.max_epochs=4"], sweep_dir, module="bench.extend")
    assert again.returncode == 0, again.stderr[-2000:]
    assert f"{middle.info.run_id}: continued as run" in again.stdout and f"{old.info.run_id}:" not in again.stdout
    (new,) = [r for r in runs(sweep_dir)[1] if r.data.tags.get("extends_run") == middle.info.run_id]
    assert new.info.status == "FINISHED" and new.data.tags["extends_step"] == middle.data.tags["stopped_step"]
    assert int(new.data.tags["stopped_step"]) == 2 * int(old.data.tags["stopped_step"]) and new.data.params["trainer.max_epochs"] == "4"
    old_val, new_val = ([m.value for m in sorted(client.get_metric_history(r.info.run_id, "val/loss"), key=lambda m: m.step)] for r in (old, new))
    assert len(new_val) == 4 and new_val[:2] == old_val
    (reference,) = runs(straight_dir)[1]
    assert new.data.metrics["test/mse"] == pytest.approx(reference.data.metrics["test/mse"], abs=1e-6)
    assert old.info.status == "FINISHED" and int(old.data.tags["stopped_step"]) * 2 == int(reference.data.tags["stopped_step"])
