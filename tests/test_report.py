"""bench.report on an MLflow store prepared by hand: rows, numbers, contrasts, convergence, files."""

from __future__ import annotations

import json
import math
import time

import numpy as np
import pandas as pd
import pytest
from mlflow.entities import Metric, Param
from mlflow.tracking import MlflowClient
from scipy import stats as scipy_stats

from bench.report import build as report, stats
from bench.tracking import selection
from bench.tracking.selection import EPISODES_ARTIFACT

pytestmark = pytest.mark.xdist_group("test_report")  # its module fixtures are made once: one pytest-xdist worker runs the whole file

CLEAN = {"git_sha": "abc123"}  # one commit, no uncommitted changes
PLATEAU = {"stopping_reason": "plateau", "converged": "true", "evaluated_checkpoint": "best.ckpt (step 8, val/loss 0.1)"}
VALIDATIONS = [0.5, 0.3, 0.2, 0.19, 0.1895, 0.189, 0.1885, 0.1884]  # flat from the 4th on: a plateau at patience 3 that lasts to the end


def add_run(client, experiment_id, params: dict, tags: dict, test_mse: float | None, status: str = "FINISHED", val_loss=VALIDATIONS, copylast=2 / 96) -> str:
    """A run as the harness leaves it: flattened params, tags, scalars and per-step curves."""
    run_id = client.create_run(experiment_id, run_name=f"{tags['model']}-minimal-s{params['seed']}", tags=tags).info.run_id
    params = {"data.seed": params["seed"], "tracking.uri": "sqlite:///x.db", "threads": None, "trainer.max_epochs": 1, **params}
    metrics = []
    if test_mse is not None:
        now = int(time.time() * 1000)
        scalars = {"test/mse": test_mse, "baseline/copylast_mse": copylast, "test/psnr": 20.0, "params": 1000.0, "train_time_s": 1.5, "rollout/mse_closed": 2 * test_mse}
        metrics = [Metric(key, value, now, 0) for key, value in scalars.items()]
        metrics += [Metric("test/mse_t", test_mse * (1 + step / 10), now, step) for step in range(1, 10)]
        metrics += [Metric("baseline/copylast_mse_t", copylast, now, step) for step in range(1, 10)]
        metrics += [Metric("rollout/mse_h", test_mse * step, now, step) for step in range(1, 9)]
        metrics += [Metric("val/loss", loss, now, 10 * (i + 1)) for i, loss in enumerate(val_loss)]
        metrics += [Metric("val/mse", loss / 2, now, 10 * (i + 1)) for i, loss in enumerate(val_loss)]
    client.log_batch(run_id, metrics=metrics, params=[Param(key, str(value)) for key, value in params.items()])
    client.set_terminated(run_id, status)
    return run_id


GU_MSE = {"1": [0.010, 0.011, 0.012, 0.013, 0.014], "2": [0.004, 0.005, 0.006, 0.0045, 0.0055], "10": [0.0041, 0.0052, 0.0059, 0.0046]}
COPY_LAST = [0.02, 0.022, 0.018, 0.021, 0.019]  # per seed: the runs of one seed share it
DECLARED = ["num_gu=1 / num_gu=2", "num_gu=10 / num_gu=2", "* / copy-last"]


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    """Experiment `bench`: a sweep of num_gu 1, 2, 10 over seeds 0-4 (the num_gu=10 job of seed 4
    failed) under a parent run that declares contrasts; num_gu=1's seed 0 ended on its budget;
    one re-evaluation run. Experiment `comparison`: prednet and afa, two seeds each, no sweep, no
    stopping tags (judged from val/loss)."""
    tmp_path = tmp_path_factory.mktemp("store")
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    client = MlflowClient(tracking_uri=uri)
    experiment_id = client.create_experiment("bench")
    parent = client.create_run(experiment_id, run_name="s1", tags={
        "sweep_id": "s1", "sweep_parent": "true", "preset": "gu_ablation", "command": "python -m bench -m x", selection.CONTRASTS_TAG: json.dumps(DECLARED),
    }).info.run_id  # fmt: skip
    ids = {}
    for num_gu, mses in GU_MSE.items():  # written out of order on purpose
        for seed, mse in enumerate(mses):
            tags = {"model": "afa", "data": "minimal", "seed": str(seed), "sweep_id": "s1", "mlflow.parentRunId": parent, "config_hash": f"h{num_gu}s{seed}", **CLEAN, **PLATEAU}
            if (num_gu, seed) == ("1", 0):
                tags |= {"stopping_reason": "budget", "converged": "false"}
            ids[num_gu, seed] = add_run(client, experiment_id, {"seed": seed, "model.num_gu": num_gu}, tags, mse, copylast=COPY_LAST[seed])
    # another sweep's run, reused by sweep "s11": an id that contains "s1" must not pull it into s1
    other = {"model": "afa", "data": "minimal", "seed": "0", "sweep_id": "s11-source", selection.REUSED_IN_TAG: "s11", **CLEAN, **PLATEAU}
    add_run(client, experiment_id, {"seed": 0, "model.num_gu": "2"}, other, 0.5)
    failed = {"model": "afa", "data": "minimal", "seed": "4", "sweep_id": "s1", "mlflow.parentRunId": parent, **CLEAN}
    failed_id = add_run(client, experiment_id, {"seed": 4, "model.num_gu": "10"}, failed, None, status="FAILED")
    client.set_tag(failed_id, "error", "RuntimeError: out of memory")
    evaluation = {"model": "afa", "data": "minimal", "seed": "7", "evaluates_run": ids["2", 0], **CLEAN}  # bench.evaluate, another draw
    add_run(client, experiment_id, {"seed": 0, "model.num_gu": "2", "data.seed": 7}, evaluation, 0.9)

    comparison = client.create_experiment("comparison")
    for model, extra in (("prednet", {}), ("afa", {"model.num_gu": 2})):
        for seed in (0, 1):
            code = {"git_sha": "abc123-dirty" if model == "afa" else "abc123"}  # one run set from uncommitted code
            still_improving = [0.5, 0.4, 0.3, 0.2, 0.1] if (model, seed) == ("afa", 1) else VALIDATIONS
            tags = {"model": model, "data": "minimal", "seed": str(seed), "evaluated_checkpoint": "best.ckpt (step 8, val/loss 0.1)", **code}
            add_run(client, comparison, {"seed": seed, "model._target_": model, "train.patience": 3, "train.min_delta": 0.01, **extra}, tags, 0.01, val_loss=still_improving)
    single = client.create_experiment("single-seed")  # one seed: every setting that is 0 equals the seed
    add_run(client, single, {"seed": 0, "train.extrap_from_epoch": 0, "model.num_gu": 2}, {"model": "afa", "data": "minimal", "seed": "0", **CLEAN, **PLATEAU}, 0.01)
    return uri, client, parent, tmp_path


def test_report_rows_numbers_and_files(store):
    uri, client, parent_id, tmp_path = store
    folder = report.write_report(uri, "s1", tmp_path / "reports")
    summary = pd.read_csv(folder / "summary.csv")
    assert list(summary.configuration) == ["num_gu=1", "num_gu=2", "num_gu=10", "copy-last (reference)"]  # 2 before 10
    assert list(summary.n) == [5, 5, 4, 5]  # copy-last: one value per seed
    assert list(summary.failed[:3]) == [0, 0, 1] and list(summary.at_budget[:3]) == [1, 0, 0]
    row = summary.set_index("configuration").loc["num_gu=2"]
    logs = np.log(GU_MSE["2"])
    half = scipy_stats.t.ppf(0.975, 4) * logs.std(ddof=1) / math.sqrt(5)
    assert row["test/mse_centre"] == pytest.approx(scipy_stats.gmean(GU_MSE["2"]))
    assert (row["test/mse_low"], row["test/mse_high"]) == pytest.approx((math.exp(logs.mean() - half), math.exp(logs.mean() + half)))
    assert row["params_centre"] == 1000 and math.isnan(row["test/ssim_centre"])  # never logged: empty, not zero

    runs = pd.read_csv(folder / "results.csv")  # one row per run, to re-analyse without the database
    assert len(runs) == 15 and {"seed", "run_id", "git_sha", "config_hash", "stopping_reason", "test/mse", "baseline/copylast_mse"} <= set(runs.columns)
    assert "test/mse_t" not in runs.columns  # curves are not scalars
    mine = runs[runs.configuration == "num_gu=2"].sort_values("seed")
    assert list(mine.config_hash) == [f"h2s{seed}" for seed in range(5)] and list(mine["test/mse"]) == GU_MSE["2"]

    markdown = (folder / "report.md").read_text()
    assert "Code: one clean commit, `abc123`, for all 15 runs" in markdown
    assert "`model.num_gu`: 1, 2, 10" in markdown and "`seed`: 0, 1, 2, 3, 4" in markdown
    assert "Convergence: of 14 trained runs, 13 stopped on a plateau of val/loss, 1 hit their budget still improving" in markdown
    assert "5 (1 at budget)" in markdown
    assert "RuntimeError: out of memory" in markdown and "![per-step error curves](curves.png)" in markdown
    page = (folder / "report.html").read_text()
    assert page.count('src="data:image/png;base64,') == 3 and "curves.png" not in page  # self-contained
    assert {"curves.png", "headline.png", "learning.png"} <= {path.name for path in folder.iterdir()}
    logged = {artifact.path for artifact in client.list_artifacts(parent_id, "report")}
    assert {"report/report.md", "report/report.html", "report/results.csv", "report/summary.csv", "report/contrasts.csv"} <= logged


def test_declared_contrasts_paired_and_holm_adjusted(store):
    """The parent run's declared contrasts, each scored seed by seed (num_gu=10 lacks seed 4:
    four pairs), Holm-adjusted over the family of one metric, and the sentences follow the table."""
    uri, _, _, tmp_path = store
    folder = report.write_report(uri, "s1", tmp_path / "reports")
    table = pd.read_csv(folder / "contrasts.csv")
    mse = table[table.metric == "test/mse"].set_index(["A", "B"])
    assert list(mse.index) == [("num_gu=1", "num_gu=2"), ("num_gu=10", "num_gu=2"), ("num_gu=1", "copy-last"), ("num_gu=2", "copy-last"), ("num_gu=10", "copy-last")]
    one = mse.loc[("num_gu=1", "num_gu=2")]
    logs = np.log(np.array(GU_MSE["1"]) / np.array(GU_MSE["2"]))
    assert one.n == 5 and one.a_lower == 0
    assert one.ratio == pytest.approx(math.exp(logs.mean())) and one.p == pytest.approx(scipy_stats.ttest_1samp(logs, 0).pvalue)
    assert one.p_exact == pytest.approx(0.0625)
    assert mse.loc[("num_gu=10", "num_gu=2")].n == 4
    against = mse.loc[("num_gu=2", "copy-last")]  # each seed's own copy-last
    assert against.ratio == pytest.approx(math.exp(np.mean(np.log(np.array(GU_MSE["2"]) / COPY_LAST))))
    np.testing.assert_allclose(mse.holm, stats.holm(mse.p))
    assert set(table.metric) == {"test/mse", "rollout/mse_closed"}  # cf/mse was never logged
    markdown = (folder / "report.md").read_text()
    assert "The contrasts declared by the preset (`report.contrasts`)" in markdown
    assert f"`num_gu=1` / `num_gu=2`: test/mse ratio {one.ratio:.3g}" in markdown and "**num_gu=1 higher**" in markdown
    ten = mse.loc[("num_gu=10", "num_gu=2")]
    assert ten.holm > 0.05 and f"Holm p = {ten.holm:.2g}, lower on {ten.a_lower} of 4 seeds (seed 4 unpaired): no difference shown" in markdown
    assert ten.unpaired == 4 and math.isnan(one.unpaired)  # csv: the seeds not paired (num_gu=10's seed 4 failed), else empty
    assert "Welch" not in markdown and "seed spread" not in markdown


def test_contrasts_given_on_the_command_line_and_unmatched(store, capsys):
    uri, _, _, tmp_path = store
    assert report.main(["s1", "--tracking-uri", uri, "--out", str(tmp_path / "cli"), "--contrast", "num_gu=10 / num_gu=1", "--contrast", "num_gu=3 / num_gu=2"]) == 0
    table = pd.read_csv(tmp_path / "cli" / "s1" / "contrasts.csv")
    assert set(zip(table.A, table.B)) == {("num_gu=10", "num_gu=1")}
    markdown = (tmp_path / "cli" / "s1" / "report.md").read_text()
    assert "`num_gu=3 / num_gu=2` matched no configuration" in markdown and "--contrast 'num_gu=10 / num_gu=1'" in markdown


def test_reevaluations_are_not_seeds(store):
    """An experiment-level report leaves out bench.evaluate's runs (they re-score a trained model,
    here on another draw of the data) and says so; the sweep's reused run of sweep s11 stays out."""
    uri, _, _, tmp_path = store
    summary = pd.read_csv(report.write_report(uri, "bench", tmp_path / "reports") / "summary.csv").set_index("configuration")
    assert summary.loc["num_gu=2", "n"] == 5  # seeds 0-4, not the re-evaluation
    markdown = (tmp_path / "reports" / "bench" / "report.md").read_text()
    assert "Left out: 1 re-evaluations of trained models (`bench.evaluate`, tag `evaluates_run`)" in markdown


def test_a_seed_run_twice_counts_once(store):
    """Seed 0 of num_gu=2 has two finished runs in experiment `bench` (s1's, 0.004, and a later
    sweep's, 0.5): the table, like the contrasts, counts the newest once; counted as two, the
    geometric mean pooled both as if they were two seeds and its interval narrowed."""
    uri, _, _, tmp_path = store
    folder = report.write_report(uri, "bench", tmp_path / "twice")
    summary = pd.read_csv(folder / "summary.csv").set_index("configuration")
    values = [0.5, *GU_MSE["2"][1:]]
    assert summary.loc["num_gu=2", "n"] == 5 and summary.loc["num_gu=2", "test/mse_centre"] == pytest.approx(scipy_stats.gmean(values))
    against = pd.read_csv(folder / "contrasts.csv").set_index(["A", "B", "metric"]).loc[("num_gu=2", "copy-last", "test/mse")]
    assert against.n == 5 and against.ratio == pytest.approx(math.exp(np.mean(np.log(np.array(values) / np.array([2 / 96, *COPY_LAST[1:]])))))
    runs = pd.read_csv(folder / "results.csv")
    older = runs[(runs.status == "FINISHED") & ~runs.counted]
    assert list(older["test/mse"]) == [GU_MSE["2"][0]] and len(runs) == 16  # still listed
    assert "Left out: 1 older finished runs of a configuration's seed" in (folder / "report.md").read_text()


def test_a_validation_logged_again_on_resume_counts_once(tmp_path):
    """A run killed between logging an epoch and writing last.ckpt validates that epoch again
    when it resumes (the push study's concat, seed 0, epoch 18): the same step twice in val/loss.
    Judged from its history, each copy counted as a validation without improvement: two resumes
    made this still-improving run a plateau at patience 2."""
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    client = MlflowClient(tracking_uri=uri)
    experiment_id = client.create_experiment("resumed")
    tags = {"model": "afa", "data": "minimal", "seed": "0", "evaluated_checkpoint": "best.ckpt (step 50, val/loss 0.1)", **CLEAN}
    run_id = add_run(client, experiment_id, {"seed": 0, "train.patience": 2, "train.min_delta": 0.01}, tags, 0.01, val_loss=[0.5, 0.4, 0.3, 0.2, 0.1])
    now = int(time.time() * 1000)
    client.log_batch(run_id, metrics=[Metric("val/loss", 0.1, now + 1000 * i, 50) for i in (1, 2)])  # two resumes, the same last epoch again
    folder = report.write_report(uri, "resumed", tmp_path / "reports")
    assert list(pd.read_csv(folder / "results.csv").stopping_reason) == ["budget (judged)"]


def test_report_by_preset_or_experiment_and_unknown_target(store, capsys):
    uri, _, _, tmp_path = store
    by_preset = pd.read_csv(report.write_report(uri, "gu_ablation", tmp_path / "reports") / "summary.csv")
    by_experiment = pd.read_csv(report.write_report(uri, "bench", tmp_path / "reports") / "summary.csv")
    assert list(by_preset.configuration) == list(by_experiment.configuration) == ["num_gu=1", "num_gu=2", "num_gu=10", "copy-last (reference)"]
    assert report.main(["nothing-here", "--tracking-uri", uri, "--out", str(tmp_path)]) == 2
    assert capsys.readouterr().err.startswith("error: 'nothing-here' is no sweep id")


def test_settings_that_follow_the_model_are_not_swept(store):
    """A model comparison: num_gu exists only for afa, so `model` alone names the configurations;
    without declared contrasts, every configuration against copy-last, then every pair."""
    uri, _, _, tmp_path = store
    folder = report.write_report(uri, "comparison", tmp_path / "reports")
    summary = pd.read_csv(folder / "summary.csv")
    assert list(summary.configuration) == ["afa", "prednet", "copy-last (reference)"]
    assert "model.num_gu" not in summary.columns
    table = pd.read_csv(folder / "contrasts.csv")
    assert list(zip(table.A, table.B))[:3] == [("afa", "copy-last"), ("prednet", "copy-last"), ("afa", "prednet")]


def test_convergence_judged_from_val_loss_and_required(store, capsys):
    """Runs without stopping tags are judged by the early-stopping rule on their val/loss, with
    their own train.patience; --require-converged refuses a report with a run still improving."""
    uri, _, _, tmp_path = store
    markdown = (report.write_report(uri, "comparison", tmp_path / "reports") / "report.md").read_text()
    assert "Convergence: of 4 trained runs, 3 stopped on a plateau of val/loss, 1 hit their budget still improving (4 judged" in markdown
    runs = pd.read_csv(tmp_path / "reports" / "comparison" / "results.csv")
    assert sorted(runs.stopping_reason) == ["budget (judged)"] + ["plateau (judged)"] * 3
    assert report.main(["comparison", "--tracking-uri", uri, "--out", str(tmp_path / "strict"), "--require-converged"]) == 2
    error = capsys.readouterr().err.strip()
    assert error.startswith("error: comparison: not a reference report: 1 trained runs ended still improving (afa-minimal-s1 (budget (judged)))") and "\n" not in error
    assert report.main(["single-seed", "--tracking-uri", uri, "--out", str(tmp_path / "strict"), "--require-converged"]) == 0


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


def test_a_param_that_follows_the_seed_is_part_of_the_seed(tmp_path):
    """A world exported once per seed and read back (data=lerobot data.root=exports/push-${seed})
    beside the same world trained directly: data.root takes one value per seed, and the runs name it
    in their tag seeded_params, so the configurations are the model and data alone (not one per
    seed), the report says what it followed, and 'lerobot / push' pairs each model's two forms."""
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    client = MlflowClient(tracking_uri=uri)
    experiment_id = client.create_experiment("bench")
    for data in ("push", "lerobot"):
        for model in ("afa", "prednet"):
            for seed in range(3):
                params = {"seed": seed} | ({"data.root": f"exports/push-{seed}", "data.camera": "observation.image"} if data == "lerobot" else {"data.objects": 3})
                tags = {"model": model, "data": data, "seed": str(seed), "seeded_params": "data.root,data.seed" if data == "lerobot" else "data.seed", **CLEAN, **PLATEAU}
                copylast = 0.03 * (1.02 if data == "lerobot" else 1) * (1 + seed / 10)  # the codec changes the frames, and so copy-last
                add_run(client, experiment_id, params, tags, (0.01 if model == "afa" else 0.02) * (1.01 if data == "lerobot" else 1) * (1 + seed / 10), copylast=copylast)
    folder = report.write_report(uri, "bench", tmp_path / "reports", contrasts=["lerobot / push"])
    summary = pd.read_csv(folder / "summary.csv").set_index("configuration")
    references = ["copy-last (reference), lerobot", "copy-last (reference), push"]  # one per world, not their pool
    assert list(summary.index) == ["afa, lerobot", "afa, push", "prednet, lerobot", "prednet, push", *references]
    assert list(summary.loc[references, "n"]) == [3, 3]
    assert list(summary.loc[references, "test/mse_centre"]) == pytest.approx([0.03 * 1.02 * scipy_stats.gmean([1, 1.1, 1.2]), 0.03 * scipy_stats.gmean([1, 1.1, 1.2])])
    assert "`data.root` follows the seed: exports/push-0, exports/push-1, exports/push-2" in (folder / "report.md").read_text()
    table = pd.read_csv(folder / "contrasts.csv")
    headline = table[table.metric == "test/mse"]
    assert list(zip(headline.A, headline.B)) == [("afa, lerobot", "afa, push"), ("prednet, lerobot", "prednet, push")]
    assert headline.ratio.tolist() == pytest.approx([1.01, 1.01])


def test_a_metric_one_side_lacks_is_named_not_dropped(tmp_path):
    """Recorded data has no counterfactuals: 'lerobot / push' has test/mse on both sides
    but cf/mse on one, so its cf/mse cannot be scored, and the report says so rather than leaving
    the metric out of the contrast in silence."""
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    client = MlflowClient(tracking_uri=uri)
    experiment_id = client.create_experiment("bench")
    for data in ("push", "lerobot"):
        for seed in range(3):
            run_id = add_run(client, experiment_id, {"seed": seed}, {"model": "afa", "data": data, "seed": str(seed), **CLEAN, **PLATEAU}, 0.01 * (1 + seed / 10))
            if data == "push":
                client.log_metric(run_id, "cf/mse", 0.02)
    folder = report.write_report(uri, "bench", tmp_path / "reports", contrasts=["lerobot / push"])
    assert set(pd.read_csv(folder / "contrasts.csv").metric) == {"test/mse", "rollout/mse_closed"}
    assert "Not scored on cf/mse, which no seed has on both sides: `lerobot` / `push`." in (folder / "report.md").read_text()


def control_run(client, experiment_id, trained: str, tags: dict, share: float, status: str = "FINISHED", split: str = "test", episodes: int = 20) -> str:
    """A bench.control run of `trained`: its control/* metrics, its plan and its episodes (the first
    `share` of them reached by the model, all by the oracle, every other one by random actions)."""
    controlled = client.create_run(experiment_id, tags={**tags, "controls_run": trained}).info.run_id
    reached = round(share * episodes)
    client.log_batch(controlled, metrics=[Metric("control/success", share, 0, 0), Metric("control/random_success", 0.5, 0, 0), Metric("control/oracle_success", 1.0, 0, 0)],
                     params=[Param("plan.episodes", str(episodes)), Param("plan.split", split), Param("plan.cache_dir", "/anywhere")])  # fmt: skip
    rows = [{"episode": i, "planner": "model", "success": i < reached, "final_distance": float(i >= reached), "steps": 5, "tied_steps": 0, "redrawn": 0} for i in range(episodes)]
    rows += [{"episode": i, "planner": planner, "success": planner == "oracle" or i % 2 == 0, "final_distance": 0.0} for planner in ("random", "oracle") for i in range(episodes)]
    client.log_text(controlled, pd.DataFrame(rows).to_csv(index=False), EPISODES_ARTIFACT)
    client.set_terminated(controlled, status)
    time.sleep(0.01)  # start times in order
    return controlled


def test_control_runs_are_columns_of_the_runs_they_control(tmp_path):
    """bench.control's runs are not seeds: each training run carries its latest FINISHED control
    run's control/* metrics (a FAILED one and an older one are not read), and the results table
    and results.csv show them; a sweep report finds them outside the sweep. Success is contrasted
    episode by episode (control_episodes.csv), and a report shows the control runs of one plan."""
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    client = MlflowClient(tracking_uri=uri)
    experiment_id = client.create_experiment("bench")
    parent = client.create_run(experiment_id, run_name="c1", tags={"sweep_id": "c1", "sweep_parent": "true"}).info.run_id
    successes = {"afa": [0.9, 1.0, 0.8], "prednet": [0.2, 0.3, 0.25]}
    latest = None  # the control run whose metrics a training run carries
    for model, shares in successes.items():
        for seed, share in enumerate(shares):
            tags = {"model": model, "data": "minimal", "seed": str(seed), "sweep_id": "c1", "mlflow.parentRunId": parent, **CLEAN, **PLATEAU}
            trained = add_run(client, experiment_id, {"seed": seed}, tags, 0.01 if model == "afa" else 0.02)
            mine = {"model": model, "data": "minimal", "seed": str(seed), **CLEAN}
            for status, value in (("FINISHED", 0.0), ("FINISHED", share), ("FAILED", 0.5)):  # oldest first
                controlled = control_run(client, experiment_id, trained, mine, value, status)
                latest = controlled if (status, value) == ("FINISHED", share) else latest
            if (model, seed) == ("afa", 0):  # a newer plan on the validation episodes, for one model only
                tuning = control_run(client, experiment_id, trained, mine, 0.0, split="val")
    folder = report.write_report(uri, "c1", tmp_path / "reports")
    summary = pd.read_csv(folder / "summary.csv").set_index("configuration")
    assert summary.loc["afa", "n"] == 3 and summary.loc["afa", "control/success_centre"] == pytest.approx(0.9), "the val plan's 0.0 is not afa's"
    assert summary.loc["prednet", "control/success_centre"] == pytest.approx(0.25) and summary.loc["prednet", "control/oracle_success_centre"] == 1.0
    per_run = pd.read_csv(folder / "results.csv")
    assert sorted(per_run["control/success"]) == sorted(successes["afa"] + successes["prednet"])
    markdown = (folder / "report.md").read_text()
    assert "Control: 6 of the runs' models planned" in markdown and "| control/success " in markdown
    assert "one plan, `plan.episodes=20, plan.split=test`" in markdown
    assert "Left out: control runs of other plans (1 of plan.episodes=20, plan.split=val)" in markdown
    assert "| 0.9 (0.652–1) " in markdown.replace("  ", " ")  # afa's row: the arithmetic mean of a share, its interval cut at 1 (0.9 ± 0.25)
    # afa reached 14, 14 and 11 episodes that prednet did not, prednet none that afa did not: McNemar's exact p = 2 / 2^39
    assert "`afa` / `prednet`: control/success +0.650 (95% CI" in markdown and "over 60 paired episodes of 3 seeds; 39 reached by A alone, 0 by B alone" in markdown
    assert "Spearman's rank correlation" not in markdown  # two configurations: no rank to speak of
    (row,) = pd.read_csv(folder / "control_contrasts.csv").itertuples()
    assert (row.A, row.B, row.seeds, row.episodes) == ("afa", "prednet", 3, 60) and row.difference == pytest.approx(0.65) and row.p == pytest.approx(2 / 2**39)
    episodes = pd.read_csv(folder / "control_episodes.csv")
    assert len(episodes) == 6 * 3 * 20 and set(episodes.planner) == {"model", "random", "oracle"} and tuning not in set(episodes.control_run_id)
    assert "Code: one clean commit, `abc123`, for all 6 runs and the 6 control runs of their models" in markdown
    rebuilt = report.rebuild([str(folder)], None, tmp_path / "rebuilt")  # from its own files: the episodes too
    for name in ("summary.csv", "control_contrasts.csv", "control_episodes.csv"):
        assert (rebuilt / name).read_bytes() == (folder / name).read_bytes(), name
    tuned = report.write_report(uri, "c1", tmp_path / "tuned", plan=["split=val"])
    assert "one plan, `plan.episodes=20, plan.split=val`" in (tuned / "report.md").read_text() and "--plan plan.split=val" in (tuned / "report.md").read_text()
    assert list(pd.read_csv(tuned / "control_episodes.csv").control_run_id.unique()) == [tuning]
    with pytest.raises(LookupError, match=r"no control run of these runs has the plan plan.split=train"):
        report.write_report(uri, "c1", tmp_path / "none", plan=["split=train"])
    client.set_tag(latest, "git_sha", "abc123-dirty")  # a control run whose success the table reads came from uncommitted code
    with pytest.raises(LookupError, match=r"MIXED\*\*: the runs and their control runs come from 2 code versions"):
        report.write_report(uri, "c1", tmp_path / "strict", require_clean=True)


def test_a_contrast_pairs_the_settings_that_follow_its_key():
    """gu_ablation_matched sets r_stack_sizes by num_gu, so 'num_gu=1 / num_gu=2' pairs each
    unit count with the other's channels (it matched nothing when every other part had to stay);
    a setting that varies on its own (precision) must still match, and a missing cell stays unmatched."""
    from bench.report.verdicts import expand

    matched = ["num_gu=1, r_stack_sizes=[24, 24]", "num_gu=2, r_stack_sizes=[16, 16]", "num_gu=4, r_stack_sizes=[10, 10]"]
    pairs, unmatched = expand(["num_gu=1 / num_gu=2", "num_gu=4 / num_gu=2"], matched, pd.DataFrame({"configuration": matched}))
    assert pairs == [(matched[0], matched[1]), (matched[2], matched[1])] and not unmatched
    factorial = ["num_gu=1, precision=32", "num_gu=1, precision=bf16", "num_gu=2, precision=32"]
    pairs, unmatched = expand(["num_gu=1 / num_gu=2"], factorial, pd.DataFrame({"configuration": factorial}))
    assert pairs == [(factorial[0], factorial[2])]  # bf16 has no num_gu=2 run: not paired with precision=32
    asked = ["num_gu=1, precision=32", "num_gu=1, precision=bf16", "num_gu=2, precision=32", "num_gu=2, precision=bf16"]
    diagonal = pd.DataFrame({"configuration": [asked[0], asked[3]]})  # the other two cells failed: precision only seems to follow num_gu
    pairs, unmatched = expand(["num_gu=1 / num_gu=2"], asked, diagonal)
    assert pairs == [] and unmatched == ["num_gu=1 / num_gu=2"]


TABLES = ("results.csv", "summary.csv", "contrasts.csv", "control_contrasts.csv", "control_episodes.csv")


def test_a_report_is_rebuilt_from_its_own_files(store, tmp_path):
    """python -m bench.report --from DIR: the same tables, byte for byte, without the MLflow store
    (the sweep: declared contrasts, a failed job, a run at its budget; plots and text again)."""
    uri, _, _, store_path = store
    client = MlflowClient(uri)
    run = client.search_runs([client.get_experiment_by_name("bench").experiment_id], "tags.sweep_id = 's1'", max_results=1)[0]
    for tag, value in {"job_dir": str(tmp_path / "multirun" / "0"), "mlflow.source.name": str(tmp_path / "src" / "bench" / "__main__.py"), "mlflow.user": "someone"}.items():
        client.set_tag(run.info.run_id, tag, value)  # what a real run logs of the machine it ran on
    first = report.write_report(uri, "s1", tmp_path / "from-mlflow")
    assert report.main(["--from", str(first), "--out", str(tmp_path / "again")]) == 0
    again = tmp_path / "again" / "s1"
    for name in TABLES:
        assert (first / name).is_file() == (again / name).is_file()
        if (first / name).is_file():
            assert (first / name).read_bytes() == (again / name).read_bytes(), name
    assert (again / "learning.png").is_file() and f"Report: `python -m bench.report --from {first}`" in (again / "report.md").read_text()
    assert (again / "runs.csv").read_bytes() == (first / "runs.csv").read_bytes()  # its own files, written again as read
    saved = (first / "runs.csv").read_text()
    assert str(tmp_path) not in saved and "someone" not in saved, "no machine's paths or user in a report"


def test_each_contrast_is_set_beside_the_same_contrast_of_another_report(store, tmp_path, capsys):
    """--against DIR (the same study under a looser stopping rule, say): per contrast both ratios,
    the other's CI, both verdicts; a verdict that moved and a ratio outside the other's CI are
    named, and the rest counted."""
    uri, _, _, _ = store
    first = report.write_report(uri, "s1", tmp_path / "stricter")
    table = pd.read_csv(first / "contrasts.csv")
    looser = table.copy()
    moved = (looser.A == "num_gu=10") & (looser.B == "num_gu=2") & (looser.metric == "test/mse")  # no difference here, "higher" there
    looser.loc[moved, "holm"] = 0.001
    outside = (looser.A == "num_gu=1") & (looser.B == "num_gu=2") & (looser.metric == "test/mse")  # its interval there misses the ratio here
    looser.loc[outside, ["low", "high"]] = [10.0, 20.0]
    (tmp_path / "looser").mkdir()
    looser.to_csv(tmp_path / "looser" / "contrasts.csv", index=False)
    assert report.main(["--from", str(first), "--against", str(tmp_path / "looser"), "--out", str(tmp_path / "compared")]) == 0
    folder = tmp_path / "compared" / "s1"
    compared = pd.read_csv(folder / "against.csv").set_index(["A", "B", "metric"])
    assert len(compared) == len(table) and compared.verdict_held.sum() == len(table) - 1 and compared.inside_other_ci.sum() == len(table) - 1
    assert not compared.loc[("num_gu=10", "num_gu=2", "test/mse"), "verdict_held"] and compared.loc[("num_gu=10", "num_gu=2", "test/mse"), "inside_other_ci"]
    assert not compared.loc[("num_gu=1", "num_gu=2", "test/mse"), "inside_other_ci"] and compared.loc[("num_gu=1", "num_gu=2", "test/mse"), "verdict_held"]
    markdown = (folder / "report.md").read_text()
    assert "## Against looser" in markdown and f"{len(table) - 1} of {len(table)} contrasts keep the verdict they have in `looser`" in markdown
    assert "no difference shown here, **num_gu=10 higher** there" in markdown and f"--against {tmp_path / 'looser'}" in markdown
    # a report of one paired seed has ratios and no intervals: a ratio is neither inside nor
    # outside one, and those that moved (as the tables print them) are named
    single = table.assign(n=1, low=float("nan"), high=float("nan"), holm=float("nan"))
    single.loc[outside, "ratio"] *= 1.5
    (tmp_path / "single").mkdir()
    single.to_csv(tmp_path / "single" / "contrasts.csv", index=False)
    assert report.main(["--from", str(first), "--against", str(tmp_path / "single"), "--out", str(tmp_path / "beside-one")]) == 0
    folder = tmp_path / "beside-one" / "s1"
    assert pd.read_csv(folder / "against.csv").inside_other_ci.isna().all()
    markdown = (folder / "report.md").read_text()
    assert f"{len(table)} have no CI there (one paired seed), and of those {len(table) - 1} have the same ratio to 3 digits." in markdown and "lie inside" not in markdown
    ratio = table.loc[outside, "ratio"].iloc[0]
    assert f"`num_gu=1` / `num_gu=2`, test/mse: ratio {ratio:.3g} here against {1.5 * ratio:.3g} (no CI: 1 paired seed) there;" in markdown
    assert "nan" not in markdown.split("## Against single")[1]
    assert report.main(["--from", str(first), "--against", str(tmp_path), "--out", str(tmp_path / "refused")]) == 2
    assert capsys.readouterr().err.startswith(f"error: --against {tmp_path}: no contrasts.csv there")


def test_parts_of_one_study_merge_and_parts_of_other_code_do_not(tmp_path, capsys):
    """Two parts of one study (seeds 0-2 in one sweep, 3-4 in another, one code_version) merge into
    the report of all five seeds; a part of other code is refused in one line."""
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    client = MlflowClient(tracking_uri=uri)
    experiment_id = client.create_experiment("bench")
    for sweep, seeds in (("p1", range(3)), ("p2", range(3, 5))):
        parent = client.create_run(experiment_id, run_name=sweep, tags={"sweep_id": sweep, "sweep_parent": "true"}).info.run_id
        for num_gu, mses in GU_MSE.items():
            for seed in (seed for seed in seeds if seed < len(mses)):
                tags = {"model": "afa", "data": "minimal", "seed": str(seed), "sweep_id": sweep, "mlflow.parentRunId": parent, "code_version": "c1", **CLEAN, **PLATEAU}
                add_run(client, experiment_id, {"seed": seed, "model.num_gu": num_gu}, tags, mses[seed], copylast=COPY_LAST[seed])
        for seed in seeds:  # another model: its code_version is its own (the code it imports), in both parts
            tags = {"model": "copylast", "data": "minimal", "seed": str(seed), "sweep_id": sweep, "mlflow.parentRunId": parent, "code_version": "k1", **CLEAN}
            add_run(client, experiment_id, {"seed": seed, "model.num_gu": "copy"}, tags, COPY_LAST[seed], copylast=COPY_LAST[seed])
    parts = [report.write_report(uri, sweep, tmp_path / "parts") for sweep in ("p1", "p2")]
    whole = report.write_report(uri, "bench", tmp_path / "whole")  # every run of the experiment, from MLflow
    merged = report.rebuild([str(part) for part in parts], "bench", tmp_path / "merged")
    for name in ("results.csv", "summary.csv", "contrasts.csv"):
        assert (merged / name).read_bytes() == (whole / name).read_bytes(), name
    assert list(pd.read_csv(merged / "summary.csv").n) == [5, 4, 5, 5, 5]

    other = client.search_runs([experiment_id], "tags.sweep_id = 'p2'")[0]
    client.set_tag(other.info.run_id, "code_version", "c2")
    report.write_report(uri, "p2", tmp_path / "parts")
    capsys.readouterr()
    assert report.main(["--from", *map(str, parts), "--out", str(tmp_path / "refused")]) == 2
    error = capsys.readouterr().err.strip()
    assert error.startswith("error: --from: the parts ran different code (") and " on minimal, code_version " in error and "c2" in error and "\n" not in error
    assert report.main(["--from", str(tmp_path), "--out", str(tmp_path / "refused")]) == 2
    assert capsys.readouterr().err.startswith(f"error: --from {tmp_path}: no runs.csv, curves.csv, selection.json there")


def test_an_exact_prediction_keeps_the_error_plots_on_a_log_axis():
    """An error of 0 (simvp_action on the minimal world) is read at float32's resolution, as the
    tables read it, so the errors of 1e-4 to 2e-2 beside it stay on a log axis rather than one
    linear 0 (it was linear: every action-fed model drawn on the x axis); a share stays linear."""
    from bench.report.plots import yscale

    assert yscale(pd.Series([0.0, 1e-4, 5e-3, 0.02]), "test/mse") == "log"
    assert yscale(pd.Series([0.0, 1e-4, 5e-3, 0.02]), "rollout/mse_h") == "log"
    assert yscale(pd.Series([0.004, 0.005]), "test/mse") == "linear"  # within a factor of 10
    assert yscale(pd.Series([0.0, 0.02, 0.4]), "control/success") == "linear"
