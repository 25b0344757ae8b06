"""Early stopping on a plateau of val/loss, and the tags that say how each run ended."""

from __future__ import annotations

import re

import pytest
from mlflow.tracking import MlflowClient

from bench.run.app import prepare
from bench.errors import ConfigError
from conftest import QUICK, run_cli

# Two training batches an epoch, up to four epochs: a run that stops at step 4 stopped early.
EPOCHS = [arg for arg in QUICK if not arg.startswith(("trainer.max_epochs", "trainer.limit_train_batches"))]
EPOCHS += ["trainer.max_epochs=4", "trainer.limit_train_batches=2"]


def tags_of(workdir) -> dict[str, str]:
    client = MlflowClient(tracking_uri=f"sqlite:///{workdir / 'mlflow.db'}")
    (run,) = client.search_runs([client.get_experiment_by_name("bench").experiment_id])
    return run.data.tags


def test_a_plateau_stops_the_run_and_is_tagged(workdir):
    """min_delta=0.99 counts nothing short of a 99% drop as an improvement, so with patience 2 the
    third validation ends training. At lr 1e-30 no weight changes, so val/loss never falls below
    the first (best.ckpt, step 2), whose callback states the test split reloads: the tags must say
    plateau all the same (they said budget when they were read after the test)."""
    result = run_cli(["model=afa", "train.patience=2", "train.min_delta=0.99", "optim.lr=1e-30", *EPOCHS], workdir)
    assert result.returncode == 0, result.stderr[-2000:]
    tags = tags_of(workdir)
    assert (tags["stopping_reason"], tags["converged"], tags["stopped_step"]) == ("plateau", "true", "6")
    assert tags["best_step"] == "2" and "best.ckpt (step 2," in tags["evaluated_checkpoint"]
    assert "training ended at step 6 (plateau); best.ckpt is step 2" in result.stderr + result.stdout


def test_a_run_without_early_stopping_ends_on_its_budget(workdir):
    result = run_cli(["model=afa", "train.patience=null", *EPOCHS], workdir)
    assert result.returncode == 0, result.stderr[-2000:]
    tags = tags_of(workdir)
    assert (tags["stopping_reason"], tags["converged"], tags["stopped_step"]) == ("budget", "false", "8")


def test_copy_last_has_nothing_to_stop(workdir):
    assert run_cli(["model=copylast", *EPOCHS], workdir).returncode == 0
    assert "stopping_reason" not in tags_of(workdir)


@pytest.mark.parametrize(
    "override, message",
    [
        ("train.patience=0", "train.patience=0 is invalid: use a whole number of validations (1 or more), or null for no early stopping"),
        ("train.patience=1.5", "train.patience=1.5 is invalid"),
        ("train.min_delta=2", "train.min_delta=2 is invalid: use a relative improvement in [0, 1), e.g. 0.01 for 1%"),
        ("train.min_delta=-0.1", "train.min_delta=-0.1 is invalid"),
    ],
)
def test_bad_stopping_settings_are_refused_before_anything_runs(make_cfg, override, message):
    with pytest.raises(ConfigError, match=re.escape(message)):
        prepare(make_cfg([override]))


def test_epoch_lines_of_a_run_resumed_mid_epoch(caplog):
    """A run resumed from a checkpoint saved mid-epoch (a killed DDP launch's rank 0) starts training
    with no epoch start: its first epoch line still comes (it raised AttributeError '_start')."""
    from types import SimpleNamespace

    from bench.run.callbacks import EpochLines

    trainer = SimpleNamespace(is_global_zero=True, progress_bar_metrics={"train/loss": 0.5}, max_epochs=8, current_epoch=2, global_step=70, estimated_stepping_batches=256)
    lines = EpochLines()
    lines.on_train_start(trainer, None)
    with caplog.at_level("INFO", logger="bench"):
        lines.on_train_epoch_end(trainer, None)
    assert [record.getMessage().split("  (")[0] for record in caplog.records] == ["epoch 3/8  step 70/256  train/loss 0.5"]
