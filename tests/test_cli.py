"""`python -m bench` end to end: a short real training, MLflow contents, bad input, failures."""

from __future__ import annotations

import pytest
from mlflow.tracking import MlflowClient

from conftest import QUICK, run_cli


def only_run(workdir):
    client = MlflowClient(tracking_uri=f"sqlite:///{workdir / 'mlflow.db'}")
    runs = client.search_runs([client.get_experiment_by_name("bench").experiment_id])
    assert len(runs) == 1
    return client, runs[0]


def test_afa_run_logs_everything(workdir):
    result = run_cli(["model=afa", "data=minimal", *QUICK], workdir)
    assert result.returncode == 0, result.stderr[-3000:]
    assert "test/mse" in result.stdout and "mlflow ui --backend-store-uri sqlite:///" in result.stdout
    client, run = only_run(workdir)
    assert run.info.status == "FINISHED"
    tags = run.data.tags
    assert tags["model"] == "afa" and tags["data"] == "minimal" and tags["seed"] == "0"
    assert len(tags["config_hash"]) == 12 and tags["data_hash"] and tags["git_sha"]
    metrics = run.data.metrics
    for key in ("test/mse", "test/mae", "test/psnr", "test/ssim", "baseline/copylast_mse", "rollout/mse",
                "cf/mse", "cf/sensitivity", "params", "flops_per_frame", "perf/train_seq_per_s", "train/loss", "val/loss"):  # fmt: skip
        assert key in metrics, key
    assert metrics["baseline/copylast_mse"] == pytest.approx(2 / 96)
    curve = client.get_metric_history(run.info.run_id, "test/mse_t")
    assert sorted(point.step for point in curve) == list(range(1, 10))
    assert len(client.get_metric_history(run.info.run_id, "rollout/mse_h")) == 8
    assert run.data.params["model.num_gu"] == "2"
    artifacts = {a.path for folder in ("", "curves", "frames") for a in client.list_artifacts(run.info.run_id, folder)}
    assert {"config.yaml", "curves/mse_t.csv", "curves/error_curves.png", "frames/predictions.png", "frames/units.png"} <= artifacts


def test_copylast_run_is_the_zero_line(workdir):
    result = run_cli(["model=copylast", *QUICK], workdir)
    assert result.returncode == 0, result.stderr[-3000:]
    _, run = only_run(workdir)
    assert run.data.metrics["test/mse"] == pytest.approx(2 / 96, abs=1e-9)
    assert run.data.metrics["params"] == 0


@pytest.mark.parametrize(
    "overrides, key",
    [
        (["model.num_gu=0"], "model.num_gu=0"),
        (["data.height=9"], "model.height=9"),
        (["model.stack_sizes=[1,16,32]"], "model.stack_sizes"),
        (["data.seq_len=1"], "data.seq_len=1"),
        (["tracking.uri=http://127.0.0.1:9"], "tracking.uri=http://127.0.0.1:9"),
        (["optim.lr=0"], "optim.lr=0"),
        (["eval.context=10"], "eval.context=10"),
        (["model.stack_sizes=[3,16]"], "model.stack_sizes[0]=3"),
        (["tracking.uri=file:./mlruns"], "tracking.uri=file:./mlruns"),
    ],
)
def test_bad_input_is_one_line_naming_the_key(workdir, overrides, key):
    result = run_cli(overrides, workdir, timeout=120)  # a guard against hanging, not a timing
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert lines[-1].startswith("error: ") and key in lines[-1], result.stderr[-2000:]
    assert "Traceback" not in result.stderr
    assert not (workdir / "mlflow.db").exists() or "tracking.uri" in key  # nothing half-written
