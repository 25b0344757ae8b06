"""MLflow wiring that needs no training: URI checks, redaction, config hashing."""

from __future__ import annotations

import pytest
from omegaconf import OmegaConf, open_dict

from bench.errors import ConfigError
from bench.tracking import check_uri, config_hash, redact, ui_command


def test_credentials_never_reach_the_params():
    assert redact("http://alice:secret@mlflow.lab:5000/") == "http://mlflow.lab:5000/"
    assert redact("sqlite:///mlflow.db") == "sqlite:///mlflow.db"


@pytest.mark.parametrize("uri", ["file:./mlruns", "./mlruns", "http://127.0.0.1:9", "sqlite:///no/such/folder/mlflow.db"])
def test_unusable_uris_are_refused_with_the_key(uri, monkeypatch):
    monkeypatch.delenv("MLFLOW_ALLOW_FILE_STORE", raising=False)
    with pytest.raises(ConfigError, match="tracking.uri="):
        check_uri(uri)


def test_file_store_allowed_when_asked(monkeypatch):
    monkeypatch.setenv("MLFLOW_ALLOW_FILE_STORE", "true")
    check_uri("file:./mlruns")


def test_config_hash_ignores_where_results_go():
    base = {"seed": 0, "model": {"num_gu": 2}, "tracking": {"uri": "sqlite:///a.db"}, "force": False, "trainer": {"max_epochs": 8}}
    moved = {**base, "tracking": {"uri": "sqlite:///b.db"}, "force": True, "trainer": {"max_epochs": 8, "enable_progress_bar": False}}
    for changed in ({**base, "model": {"num_gu": 4}}, {**base, "trainer": {"max_epochs": 9}}):
        assert config_hash(OmegaConf.create(base)) != config_hash(OmegaConf.create(changed))
    assert config_hash(OmegaConf.create(base)) == config_hash(OmegaConf.create(moved))


def test_trainer_arguments_at_lightnings_default_stay_out_of_the_hash(make_cfg):
    """Every Trainer argument is a key (no `+`), and one left at Lightning's default changes no
    config_hash, so a Lightning release that adds an argument does not orphan every run."""

    def hashed(overrides, without=()):
        cfg = make_cfg(overrides)
        with open_dict(cfg):
            del cfg["hydra"]  # as hydra.main hands it to the app
            for key in without:  # as if this Lightning had no such argument
                del cfg.trainer[key]
        return config_hash(cfg)

    base = make_cfg([])
    assert base.trainer.max_steps == -1 and base.trainer.gradient_clip_val is None
    assert hashed([]) == hashed([], without=["max_steps", "gradient_clip_val", "model_registry"])
    assert hashed(["trainer.max_steps=100"]) != hashed([]) != hashed(["trainer.precision=bf16-mixed"])


def test_ui_command_is_absolute(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert ui_command("sqlite:///mlflow.db") == f"mlflow ui --backend-store-uri sqlite:///{tmp_path / 'mlflow.db'}"
