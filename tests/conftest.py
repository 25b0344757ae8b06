"""Shared fixtures: real configs composed from conf/, runs in a temporary working directory."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir

from bench.app import config_dir

# A training short enough for tests: a few batches of the real default config.
QUICK = [
    "trainer.max_epochs=1",
    "trainer.limit_train_batches=4",
    "trainer.limit_val_batches=1",
    "trainer.enable_progress_bar=false",
    "trainer.log_every_n_steps=1",
    "data.num_sequences.train=128",
    "data.num_sequences.val=32",
    "data.num_sequences.test=64",
]


@pytest.fixture
def workdir(tmp_path, monkeypatch):
    """An empty working directory holding this test's mlflow.db."""
    monkeypatch.chdir(tmp_path)
    return tmp_path


@pytest.fixture
def make_cfg():
    """compose(overrides) of the real conf/ tree, as `python -m bench` would see it."""

    def make(overrides=()):
        with initialize_config_dir(config_dir=config_dir(), version_base="1.3"):
            return compose(config_name="config", overrides=list(overrides), return_hydra_config=True)

    return make


def run_cli(args, cwd: Path, timeout: float = 300, env: dict | None = None) -> subprocess.CompletedProcess:
    """`python -m bench ARGS` in `cwd`, as a user would type it."""
    return subprocess.run(
        [sys.executable, "-m", "bench", *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=timeout,
        env={**os.environ, **(env or {})},
    )


def assert_same(left: dict, right: dict) -> None:
    """Two dicts of tensors hold the same keys and bit-identical values."""
    assert left.keys() == right.keys()
    for key in left:
        assert torch.equal(left[key], right[key]), key
