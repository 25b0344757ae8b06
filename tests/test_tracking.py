"""MLflow wiring that needs no training: URI checks, redaction, config hashing."""

from __future__ import annotations

import pytest
from omegaconf import OmegaConf, open_dict

from bench.errors import ConfigError
from bench.config.identity import config_hash, redact, seeded_params
from bench.tracking.uris import check_uri, ui_command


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


def hashed(make_cfg, overrides):
    """config_hash of the composed config, as a job computes it (hydra.main hands it without `hydra`)."""
    cfg = make_cfg(overrides)
    with open_dict(cfg):
        del cfg["hydra"]
    return config_hash(cfg)


def test_reuse_and_data_workers_stay_out_of_the_hash(make_cfg):
    """reuse says which old run may stand in, and report how to report it, not what is trained;
    data.workers is the number of generator processes, whose data are the same bytes for any number
    (a dotted UNHASHED_KEYS path)."""
    assert hashed(make_cfg, ["reuse=any_code"]) == hashed(make_cfg, [])
    # a preset's report settings (report.contrasts) say how to report, not what is trained: its job
    # is the same configuration as the same job on the command line (with the preset's budget), and
    # a sweep of either reuses it; gu_ablation's paper default (2 units) is model_comparison's afa
    assert hashed(make_cfg, ["experiment=gu_ablation", "model.num_gu=2", "seed=0"]) == hashed(make_cfg, ["model=afa", "model.num_gu=2", "seed=0", "trainer.max_epochs=400"])
    assert hashed(make_cfg, ["experiment=gu_ablation", "model.num_gu=2", "seed=0"]) == hashed(make_cfg, ["experiment=model_comparison", "model=afa", "seed=0"])
    for world in ("linetracer", "push"):
        assert hashed(make_cfg, [f"data={world}", "data.workers=1"]) == hashed(make_cfg, [f"data={world}", "data.workers=2"])
        assert hashed(make_cfg, [f"data={world}", "data.stride=4"]) != hashed(make_cfg, [f"data={world}"])  # its other keys still count


def test_data_workers_change_neither_the_data_nor_the_cache_entry(make_cfg, tmp_path):
    """A small line-tracer world built from the composed config with 1 and with 2 workers: the same
    bytes (data_hash), the same cache entry name (its key holds no workers), the same config_hash."""
    from hydra.utils import instantiate

    tiny = ["data=linetracer", "data.episodes={train:2,val:1,test:1}", "data.episode_length=20", "data.batch_size=2", "data.supersample=2"]
    modules, names = [], []
    for workers in (1, 2):
        cfg = make_cfg([*tiny, f"data.workers={workers}", f"data.cache_dir={tmp_path / str(workers)}"])
        module = instantiate(cfg.data)
        module.setup()
        modules.append(module)
        names.append(sorted(path.name for path in (tmp_path / str(workers)).glob("*.pt")))
    assert modules[0].workers == 1 and modules[1].workers == 2
    assert modules[0].data_hash == modules[1].data_hash and names[0] == names[1] and len(names[0]) == 3
    assert hashed(make_cfg, [*tiny, "data.workers=1"]) == hashed(make_cfg, [*tiny, "data.workers=2"])


def test_params_that_follow_the_seed_are_named(make_cfg):
    """Every world's data.seed follows `seed` (${seed}), as does a data.root of one export per seed
    given as an interpolation; a plain data.root and the other keys do not."""
    for overrides, expected in (([], ["data.seed"]), (["data=lerobot", "data.root=exports/push-${seed}"], ["data.root", "data.seed"]), (["data=lerobot", "data.root=push"], ["data.seed"])):
        cfg = make_cfg([*overrides, "seed=3"])
        with open_dict(cfg):
            del cfg["hydra"]
        assert seeded_params(cfg) == expected
