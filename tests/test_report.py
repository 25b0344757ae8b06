"""bench.report on an MLflow store prepared by hand: rows, numbers, order, failures, files."""

from __future__ import annotations

import math
import time

import pandas as pd
import pytest
from mlflow.entities import Metric, Param
from mlflow.tracking import MlflowClient

from bench import report

T_975_2DOF = 4.302652729911275  # scipy.stats.t.ppf(0.975, 2): three seeds
CLEAN = {"git_sha": "abc123"}  # one commit, no uncommitted changes


def add_run(client, experiment_id, params: dict, tags: dict, test_mse: float | None, status: str = "FINISHED") -> str:
    """A run as the harness leaves it: flattened params, tags, scalars and per-step curves."""
    run_id = client.create_run(experiment_id, run_name=f"{tags['model']}-minimal-s{params['seed']}", tags=tags).info.run_id
    params = {"data.seed": params["seed"], "tracking.uri": "sqlite:///x.db", "threads": None, "trainer.max_epochs": 1, **params}
    metrics = []
    if test_mse is not None:
        now = int(time.time() * 1000)
        scalars = {"test/mse": test_mse, "baseline/copylast_mse": 2 / 96, "test/psnr": 20.0, "params": 1000.0, "train_time_s": 1.5}
        metrics = [Metric(key, value, now, 0) for key, value in scalars.items()]
        metrics += [Metric("test/mse_t", test_mse * (1 + step / 10), now, step) for step in range(1, 10)]
        metrics += [Metric("baseline/copylast_mse_t", 2 / 96, now, step) for step in range(1, 10)]
        metrics += [Metric("rollout/mse_h", test_mse * step, now, step) for step in range(1, 9)]
    client.log_batch(run_id, metrics=metrics, params=[Param(key, str(value)) for key, value in params.items()])
    client.set_terminated(run_id, status)
    return run_id


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    """Experiment `bench`: a sweep of num_gu 1, 2, 10 over seeds 0-2 (one num_gu=10 job failed)
    under a parent run. Experiment `comparison`: prednet and afa, two seeds each, no sweep."""
    tmp_path = tmp_path_factory.mktemp("store")
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    client = MlflowClient(tracking_uri=uri)
    experiment_id = client.create_experiment("bench")
    parent = client.create_run(experiment_id, run_name="s1", tags={"sweep_id": "s1", "sweep_parent": "true", "preset": "gu_ablation", "command": "python -m bench -m x"})
    values = {"1": [0.010, 0.011, 0.012], "2": [0.004, 0.005, 0.006], "10": [0.009, 0.010]}
    for num_gu, mses in values.items():  # written out of order on purpose
        for seed, mse in enumerate(mses):
            tags = {"model": "afa", "data": "minimal", "seed": str(seed), "sweep_id": "s1", "mlflow.parentRunId": parent.info.run_id, **CLEAN}
            tags["config_hash"] = f"h{num_gu}s{seed}"
            add_run(client, experiment_id, {"seed": seed, "model.num_gu": num_gu}, tags, mse)
    # another sweep's run, reused by sweep "s11": an id that contains "s1" must not pull it into s1
    other = {"model": "afa", "data": "minimal", "seed": "0", "sweep_id": "s11-source", report.REUSED_IN_TAG: "s11", **CLEAN}
    add_run(client, experiment_id, {"seed": 0, "model.num_gu": "2"}, other, 0.5)
    failed = {"model": "afa", "data": "minimal", "seed": "2", "sweep_id": "s1", "mlflow.parentRunId": parent.info.run_id, **CLEAN}
    failed_id = add_run(client, experiment_id, {"seed": 2, "model.num_gu": "10"}, failed, None, status="FAILED")
    client.set_tag(failed_id, "error", "RuntimeError: out of memory")

    comparison = client.create_experiment("comparison")
    for model, extra in (("prednet", {}), ("afa", {"model.num_gu": 2})):
        for seed in (0, 1):
            code = {"git_sha": "abc123-dirty" if model == "afa" else "abc123"}  # one run set from uncommitted code
            add_run(client, comparison, {"seed": seed, "model._target_": model, **extra}, {"model": model, "data": "minimal", "seed": str(seed), **code}, 0.01)
    single = client.create_experiment("single-seed")  # one seed: every setting that is 0 equals the seed
    add_run(client, single, {"seed": 0, "train.extrap_from_epoch": 0, "model.num_gu": 2}, {"model": "afa", "data": "minimal", "seed": "0", **CLEAN}, 0.01)
    return uri, client, parent.info.run_id, tmp_path


def test_report_rows_numbers_and_files(store):
    uri, client, parent_id, tmp_path = store
    folder = report.write_report(uri, "s1", tmp_path / "reports")
    table = pd.read_csv(folder / "results.csv")
    assert list(table.configuration) == ["num_gu=1", "num_gu=2", "num_gu=10", "copy-last (reference)"]  # 2 before 10
    assert list(table.n) == [3, 3, 2, 3]  # copy-last: one value per seed
    assert list(table.failed) == [0, 0, 1, 0]
    row = table.set_index("configuration").loc["num_gu=2"]
    assert row["test/mse_mean"] == pytest.approx(0.005)
    assert row["test/mse_ci95"] == pytest.approx(T_975_2DOF * 0.001 / math.sqrt(3))
    assert row["params_mean"] == 1000 and math.isnan(row["test/ssim_mean"])  # never logged: empty, not zero
    assert row["git_sha"] == "abc123" and row["config_hash"] == "h2s0 h2s1 h2s2" and len(row["run_id"].split()) == 3
    assert table.set_index("configuration").loc["copy-last (reference)", "test/mse_mean"] == pytest.approx(2 / 96)

    markdown = (folder / "report.md").read_text()
    assert "Code: one clean commit, `abc123`, for all 9 runs" in markdown
    assert "`model.num_gu`: 1, 2, 10" in markdown and "`seed`: 0, 1, 2" in markdown
    assert "Lowest test/mse: **num_gu=2**" in markdown
    assert "`num_gu=1` vs `num_gu=2`: +0.006 (+120%); **larger than the seed spread**" in markdown
    assert "RuntimeError: out of memory" in markdown and "![per-step error curves](curves.png)" in markdown
    page = (folder / "report.html").read_text()
    assert page.count('src="data:image/png;base64,') == 2 and "curves.png" not in page  # self-contained
    assert {"curves.png", "headline.png"} <= {path.name for path in folder.iterdir()}
    logged = {artifact.path for artifact in client.list_artifacts(parent_id, "report")}
    assert {"report/report.md", "report/report.html", "report/results.csv"} <= logged


def test_report_by_preset_or_experiment_and_unknown_target(store, capsys):
    uri, _, _, tmp_path = store
    by_preset = pd.read_csv(report.write_report(uri, "gu_ablation", tmp_path / "reports") / "results.csv")
    by_experiment = pd.read_csv(report.write_report(uri, "bench", tmp_path / "reports") / "results.csv")
    assert list(by_preset.configuration) == list(by_experiment.configuration) == ["num_gu=1", "num_gu=2", "num_gu=10", "copy-last (reference)"]
    assert report.main(["nothing-here", "--tracking-uri", uri, "--out", str(tmp_path)]) == 2
    assert capsys.readouterr().err.startswith("error: 'nothing-here' is no sweep id")


def test_settings_that_follow_the_model_are_not_swept(store):
    """A model comparison: num_gu exists only for afa, so `model` alone names the configurations."""
    uri, _, _, tmp_path = store
    table = pd.read_csv(report.write_report(uri, "comparison", tmp_path / "reports") / "results.csv")
    assert list(table.configuration) == ["afa", "prednet", "copy-last (reference)"]
    assert "model.num_gu" not in table.columns


def test_a_reference_report_needs_one_clean_commit(store, capsys):
    """--require-clean writes a report of runs from one clean commit and refuses one with runs from
    uncommitted code (exit 2, one line), which without the flag says so in its header."""
    uri, _, _, tmp_path = store
    assert report.main(["s1", "--tracking-uri", uri, "--out", str(tmp_path / "clean"), "--require-clean"]) == 0
    assert report.main(["comparison", "--tracking-uri", uri, "--out", str(tmp_path / "mixed"), "--require-clean"]) == 2
    error = capsys.readouterr().err.strip()
    assert error.startswith("error: comparison: not a reference report: **MIXED**: the runs come from 2 code versions") and "\n" not in error
    assert not (tmp_path / "mixed").exists()
    markdown = (report.write_report(uri, "comparison", tmp_path / "reports") / "report.md").read_text()
    assert "Code: **MIXED**: the runs come from 2 code versions (`abc123`, `abc123-dirty`)" in markdown


def test_a_setting_equal_to_the_seed_is_still_a_setting(store):
    """With one seed (0), train.extrap_from_epoch=0 equals the seed in every run: it stays listed."""
    uri, _, _, tmp_path = store
    markdown = (report.write_report(uri, "single-seed", tmp_path / "reports") / "report.md").read_text()
    assert "train.extrap_from_epoch" in markdown and "data.seed" not in markdown
