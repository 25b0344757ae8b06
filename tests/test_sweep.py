"""Sweeps end to end: parent and child runs, a failing job, parallel jobs, the report, presets."""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd
import pytest
from mlflow.tracking import MlflowClient

from bench import sweep
from bench.config.paths import config_dir
from bench.config.presets import normalise_preset
from bench.tracking import selection
from conftest import QUICK, run_cli, store_in

pytestmark = pytest.mark.xdist_group("test_sweep")  # its module fixtures are made once: one pytest-xdist worker runs the whole file

# QUICK with one training batch and one test batch per job: these tests are about the sweep.
SWEEP_QUICK = [*QUICK, "trainer.limit_train_batches=1", "data.num_sequences.test=32"]


def sweep_runs(workdir, sweep_id: str):
    """(parent run, child runs by run id) of sweep `sweep_id` in the test's mlflow.db."""
    client = MlflowClient(tracking_uri=f"sqlite:///{workdir / 'mlflow.db'}")
    runs = client.search_runs([client.get_experiment_by_name("bench").experiment_id], f"tags.sweep_id = '{sweep_id}'")
    (parent,) = [run for run in runs if run.data.tags.get("sweep_parent") == "true"]
    children = {run.info.run_id: run for run in runs if run is not parent}
    assert all(run.data.tags["mlflow.parentRunId"] == parent.info.run_id for run in children.values())
    return parent, children


def sweep_id_of(stdout: str) -> str:
    return next(line.split()[1].rstrip(":") for line in stdout.splitlines() if line.startswith("sweep "))


def results(workdir, sweep_id: str) -> pd.DataFrame:
    return pd.read_csv(workdir / "reports" / sweep_id / "summary.csv").set_index("configuration")


@pytest.fixture(scope="module")
def parallel_sweep(tmp_path_factory):
    """A preset's sweep of two AFA-PredNets, two jobs at a time, on an empty database: (workdir, result).
    `+experiment=gu_ablation` is a multirun by itself; its num_gu list is overridden here."""
    workdir = store_in(tmp_path_factory.mktemp("sweep"))
    args = ["+experiment=gu_ablation", "model.num_gu=1,2", "seed=0", "hydra/launcher=joblib", "hydra.launcher.n_jobs=2", *SWEEP_QUICK]
    return workdir, run_cli(args, workdir)


def test_parallel_sweep_from_a_preset(parallel_sweep):
    workdir, result = parallel_sweep
    assert result.returncode == 0, result.stderr[-3000:]
    sweep_id = sweep_id_of(result.stdout)
    assert sweep_id.startswith("gu_ablation-")
    parent, children = sweep_runs(workdir, sweep_id)
    assert parent.info.status == "FINISHED" and parent.data.tags["preset"] == "gu_ablation"
    assert sorted(run.data.params["model.num_gu"] for run in children.values()) == ["1", "2"]
    assert all(run.info.status == "FINISHED" for run in children.values())
    assert list(results(workdir, sweep_id).index) == ["num_gu=1", "num_gu=2", "copy-last (reference)"]
    assert json.loads(parent.data.tags["contrasts"])[0] == "num_gu=1 / num_gu=2"  # the preset's, recorded for bench.report
    contrasts = pd.read_csv(workdir / "reports" / sweep_id / "contrasts.csv")
    assert ("num_gu=1", "num_gu=2") in set(zip(contrasts.A, contrasts.B))  # num_gu=4 and 8 were not swept here
    client = MlflowClient(tracking_uri=f"sqlite:///{workdir / 'mlflow.db'}")
    assert "report/report.html" in {artifact.path for artifact in client.list_artifacts(parent.info.run_id, "report")}


def test_a_failing_job_does_not_stop_the_sweep(parallel_sweep):
    """num_gu=0 fails. num_gu=1 is a configuration the parallel sweep ran (run after it, in its
    folder): its FINISHED run is reused, not retrained, and counts in both sweeps' reports."""
    workdir, _ = parallel_sweep
    first_sweep = sweep_id_of(parallel_sweep[1].stdout)
    result = run_cli(["-m", "model.num_gu=0,1", *SWEEP_QUICK], workdir)
    assert result.returncode == 1, result.stderr[-3000:]
    assert "1 of 2 jobs failed" in result.stderr and "model.num_gu=0 is invalid" in result.stderr.splitlines()[-1]
    assert "Traceback" not in result.stderr and "skipped: config_hash" in result.stdout
    sweep_id = sweep_id_of(result.stdout)
    parent, children = sweep_runs(workdir, sweep_id)
    assert parent.info.status == "FAILED"
    (failed,) = children.values()
    assert failed.info.status == "FAILED" and failed.data.tags["error"].startswith("model.num_gu=0 is invalid")
    assert failed.data.params["model.num_gu"] == "0"  # its config is there to see what failed
    _, first_children = sweep_runs(workdir, first_sweep)
    (reused,) = [run for run in first_children.values() if run.data.params["model.num_gu"] == "1"]
    assert reused.data.tags[selection.REUSED_IN_TAG] == sweep_id  # still the first sweep's, and this one's too
    table = results(workdir, sweep_id)
    assert list(table.index) == ["num_gu=0", "num_gu=1", "copy-last (reference)"]
    assert table.loc["num_gu=0", "failed"] == 1 and table.loc["num_gu=1", "n"] == 1
    assert "model.num_gu=0 is invalid" in (workdir / "reports" / sweep_id / "report.md").read_text()


@pytest.mark.parametrize("name", ["gu_ablation", "gu_ablation_matched", "model_comparison", "paper_minimal", "paper_linetracer"])
def test_presets_compose(make_cfg, name):
    cfg = make_cfg([f"experiment={name}"])
    sweeps = cfg.hydra.sweeper.params or {}
    expected = {
        "gu_ablation": {"model.num_gu": "1,2,4,8", "seed": "0,1,2,3,4"},
        "gu_ablation_matched": {"model.num_gu": "1,2,4,8", "seed": "0,1,2,3,4"},
        "model_comparison": {"model": "prednet,afa,concat,convlstm,convlstm_concat,predrnn,predrnn_action,simvp,simvp_action,copylast", "seed": "0,1,2,3,4"},
    }
    assert dict(sweeps) == expected.get(name, {})
    assert "* / copy-last" in cfg.report.contrasts  # every preset declares its contrasts
    if name.startswith("paper_"):
        assert cfg.model.mlp_hidden == 4 and cfg.optim.lr == 0.001 and (cfg.data.height, cfg.data.width) == (8, 12)
        assert len(cfg.model.stack_sizes) == {"paper_minimal": 2, "paper_linetracer": 3}[name]
        assert cfg.model.kernel_size == 3 and cfg.model.num_gu == 2
        # "the maximum iteration was set to be 100,000": optimizer steps, with no epoch limit
        assert cfg.trainer.max_steps == 100_000 and cfg.trainer.max_epochs is None
        assert cfg.model.error_power == 1  # PredNet's loss; the default's 2 is this project's deviation


def test_paper_presets_differ_from_the_default_run(make_cfg):
    """A paper preset is not the default AFA run under another name (it once had its config_hash)."""
    from bench.config.identity import config_hash
    from omegaconf import open_dict

    def hashed(overrides):
        cfg = make_cfg(overrides)
        with open_dict(cfg):
            del cfg["hydra"]
        return config_hash(cfg)

    assert hashed(["experiment=paper_minimal"]) != hashed(["model=afa", "data=minimal"])
    assert hashed(["experiment=paper_linetracer"]) != hashed(["model=afa", "data=linetracer"])


def test_preset_forms_and_unknown_preset(capsys):
    """Both spellings reach Hydra as `experiment=NAME` (the CLI form runs in the parallel test)."""
    presets = Path(config_dir()) / "experiment"
    assert normalise_preset("+experiment=gu_ablation", presets) == "experiment=gu_ablation"
    assert normalise_preset("experiment=gu_ablation", presets) == "experiment=gu_ablation"
    assert normalise_preset("model.num_gu=1,2", presets) == "model.num_gu=1,2"
    with pytest.raises(SystemExit) as exit_:
        normalise_preset("+experiment=nope", presets)
    assert exit_.value.code == 2
    assert capsys.readouterr().err.strip().startswith("error: experiment=nope: no such preset")


def test_gu_ablation_matched_varies_units_not_parameters(make_cfg):
    """Every configuration of the matched form is within 10% of num_gu=2's parameter count; the
    units-added form grows with the units (so there the two move together)."""
    from hydra.utils import instantiate

    def count(overrides):
        model = instantiate(make_cfg(overrides).model, action_dim=2)
        return sum(p.numel() for p in model.parameters())

    reference = count(["experiment=gu_ablation_matched", "model.num_gu=2"])
    assert reference == count(["model=afa"])  # num_gu=2 is the default afa
    for units in (1, 4, 8):
        assert abs(count(["experiment=gu_ablation_matched", f"model.num_gu={units}"]) / reference - 1) < 0.10, units
    assert count(["experiment=gu_ablation", "model.num_gu=8"]) > 3 * reference


@pytest.mark.parametrize(
    "overrides, count",
    [
        (["experiment=gu_ablation", "model.num_gu=1,2", "seed=0,1,2"], 6),
        (["experiment=model_comparison", "data=linetracer", "data.workers=1", "seed=0,1"], 20),
        (["model=copylast,prednet", "seed=0", "trainer.precision=32-true,bf16-mixed", "trainer.max_steps=5", "+model.nonexistent=1"], 4),
    ],
)
def test_the_sweeps_jobs_are_known_at_its_start(overrides, count):
    """What the sweep's first line counts: each job's config as the job will see it, from Hydra's
    own split of a multirun into jobs; the shared composition per choice of config groups (0.2 s
    each) gives the configs that composing every job does, and so the same config_hash."""
    from hydra import initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra
    from hydra.types import RunMode
    from omegaconf import OmegaConf

    from bench.config.identity import config_hash

    with initialize_config_dir(config_dir=config_dir(), version_base="1.3"):
        config = GlobalHydra.instance().config_loader().load_configuration(config_name="config", overrides=overrides, run_mode=RunMode.MULTIRUN)
        fast, each = sweep.job_configs(config), sweep.job_configs(config, compose_each=True)
    assert len(fast) == len(each) == count
    assert [OmegaConf.to_container(cfg, resolve=True) for cfg in fast] == [OmegaConf.to_container(cfg, resolve=True) for cfg in each]
    assert [config_hash(cfg) for cfg in fast] == [config_hash(cfg) for cfg in each]
    assert len({config_hash(cfg) for cfg in fast}) == count
