"""`python -m bench` end to end: a short real training, MLflow contents, bad input, failures."""

from __future__ import annotations

import functools
import json
import re
import subprocess
import sys
import time

import mlflow
import mlflow.pytorch
import pytest
import torch
from mlflow.tracking import MlflowClient

from omegaconf import OmegaConf

from bench.errors import ConfigError
from bench.evaluate import apply_overrides
from bench.run.app import prepare
from bench.run.cores import DEFAULT_THREADS, SharedCores
from conftest import LOGGED, QUICK, run_cli


def only_run(workdir):
    client = MlflowClient(tracking_uri=f"sqlite:///{workdir / 'mlflow.db'}")
    runs = client.search_runs([client.get_experiment_by_name("bench").experiment_id])
    assert len(runs) == 1
    return client, runs[0]


def test_afa_run_logs_everything(workdir):
    result = run_cli(["model=afa", "data=minimal", *QUICK, *LOGGED], workdir)
    assert result.returncode == 0, result.stderr[-3000:]
    assert "test/mse" in result.stdout and "mlflow ui --backend-store-uri sqlite:///" in result.stdout
    client, run = only_run(workdir)
    assert run.info.status == "FINISHED"
    tags = run.data.tags
    assert tags["model"] == "afa" and tags["data"] == "minimal" and tags["seed"] == "0" and tags["seeded_params"] == "data.seed"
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
    assert tags["evaluated_checkpoint"].startswith("best.ckpt (step ")  # the checkpoint with the lowest val/loss
    for name in ("rollout_lotter/mse_h", "rollout_zero_error/mse_h"):  # both closed loops, named
        assert len(client.get_metric_history(run.info.run_id, name)) == 8
    assert metrics["rollout/mse_closed"] == metrics["rollout_zero_error/mse_closed"]  # the default eval.closed_loop
    assert metrics["rollout/mse_closed"] != metrics["rollout_lotter/mse_closed"]
    assert run.data.params["eval.closed_loop"] == "zero_error"
    deviations = [value for key, value in run.data.params.items() if key.startswith("deviation.")]
    assert any("error_power=2" in d for d in deviations) and any("DevConv" in d for d in deviations)
    artifacts = {a.path for folder in ("", "curves", "frames") for a in client.list_artifacts(run.info.run_id, folder)}
    assert {"config.yaml", "curves/mse_t.csv", "curves/error_curves.png", "frames/predictions.png", "frames/units.png"} <= artifacts
    # MLflow's own conventions: the experiment's kind, the standard source and git tags, the data as
    # dataset inputs (one per split, digest = its content hash), the evaluated model as a logged model.
    experiment = client.get_experiment(run.info.experiment_id)
    assert experiment.tags["mlflow.experimentKind"] == "custom_model_development"
    assert tags["mlflow.source.type"] == "LOCAL" and tags["mlflow.source.name"].endswith("__main__.py") and tags["mlflow.user"]
    assert tags["mlflow.source.git.commit"] == tags["git_sha"].removesuffix("-dirty") and tags["git_dirty"] in ("true", "false")
    inputs = {i.tags[0].value: i.dataset for i in run.inputs.dataset_inputs}
    assert set(inputs) == {"train", "validation", "test"} and {d.name for d in inputs.values()} == {"minimal"}
    assert len({d.digest for d in inputs.values()}) == 3 and json.loads(inputs["test"].profile)["sequences"] == 64
    (model,) = run.outputs.model_outputs
    mlflow.set_tracking_uri(f"sqlite:///{workdir / 'mlflow.db'}")
    assert client.get_logged_model(model.model_id).experiment_id == run.info.experiment_id  # the UI lists it under the run's experiment
    info = mlflow.models.get_model_info(f"models:/{model.model_id}")
    assert info.metadata["config"]["model"]["num_gu"] == 2 and info.signature.inputs.input_names() == ["frames", "actions"]
    loaded = mlflow.pytorch.load_model(f"models:/{model.model_id}")
    best = torch.load(workdir / "checkpoints" / tags["config_hash"] / "best.ckpt", map_location="cpu", weights_only=False)["state_dict"]
    assert type(loaded).__name__ == "AFAPredNet"
    for key, value in loaded.state_dict().items():  # the logged weights are the evaluated ones
        assert torch.equal(value, best[f"model.{key}"]), key
    assert f"/#/experiments/{run.info.experiment_id}/runs/{run.info.run_id}?workflowType=machine_learning" in result.stdout

    # The logged model on another draw of its world, as a new run pointing at this one, beside a run
    # (this test's slot): it takes its share of the cores as a training run does, not every core.
    with SharedCores(None):
        again = run_cli([run.info.run_id, "data.seed=7"], workdir, module="bench.evaluate")
    assert again.returncode == 0, again.stderr[-3000:]
    (evaluated,) = client.search_runs([run.info.experiment_id], f"tags.evaluates_run = '{run.info.run_id}'")
    assert evaluated.data.params["data.seed"] == "7" and evaluated.data.tags["data_hash"] != tags["data_hash"]
    assert "bench runs on this machine" in evaluated.data.tags["torch_threads_why"]
    assert max(map(int, evaluated.data.tags["torch_threads"].split(","))) <= max(1, DEFAULT_THREADS // 2)
    assert "config_hash" not in evaluated.data.tags and evaluated.data.metrics["test/mse"] > 0
    refused = run_cli([run.info.run_id, "model.num_gu=4"], workdir, module="bench.evaluate")
    assert refused.returncode == 2 and refused.stderr.strip().splitlines()[-1].startswith("error: 'model.num_gu=4': only KEY=VALUE overrides of data.* and eval.*")
    tiny = [run.info.run_id, "data.height=1", "data.width=1", "data.seq_len=2", "eval.context=1", "eval.horizon=1"]  # one sequence: nothing to split
    tiny = run_cli(tiny, workdir, module="bench.evaluate")
    assert tiny.returncode == 2 and tiny.stderr.strip().splitlines()[-1].startswith("error: data.num_sequences."), tiny.stderr[-2000:]


def test_a_run_without_figures_or_model_says_so_where_they_are_wanted(workdir):
    """tracking.log_figures=false and tracking.log_model=false (QUICK's) log the metrics, the config
    and the curves' CSVs, and no figure and no model; bench.evaluate then names the key in its one
    line, and a rerun that wants the model says that the run it skips to has none, until force=true
    trains one that has it."""
    result = run_cli(["model=afa", *QUICK], workdir)
    assert result.returncode == 0, result.stderr[-3000:]
    client, run = only_run(workdir)
    artifacts = {a.path for folder in ("", "curves", "frames") for a in client.list_artifacts(run.info.run_id, folder)}
    assert artifacts == {"config.yaml", "curves", "curves/mse_t.csv", "curves/rollout_mse_h.csv"}
    assert not run.outputs.model_outputs and run.data.params["tracking.log_model"] == "False" and "test/mse" in run.data.metrics
    refused = run_cli([run.info.run_id], workdir, module="bench.evaluate")
    assert refused.returncode == 2
    assert refused.stderr.strip().splitlines()[-1] == f"error: run {run.info.run_id} has no logged model: it ran with tracking.log_model=false; retrain it with force=true tracking.log_model=true"
    again = run_cli(["model=afa", *QUICK, "tracking.log_model=true"], workdir)
    assert again.returncode == 0 and "it has no logged model (it ran with tracking.log_model=false)" in again.stdout, again.stdout[-2000:]
    retrained = run_cli(["model=afa", *QUICK, "tracking.log_model=true", "force=true"], workdir)  # as the line says
    assert retrained.returncode == 0, retrained.stderr[-3000:]
    (newest, _) = client.search_runs([run.info.experiment_id], order_by=["attributes.start_time DESC"])
    assert newest.outputs.model_outputs and newest.info.run_id != run.info.run_id
    skipped = run_cli(["model=afa", *QUICK, "tracking.log_model=true"], workdir)
    assert f"already has FINISHED run {newest.info.run_id}" in skipped.stdout and "no logged model" not in skipped.stdout, skipped.stdout[-2000:]


def test_an_evaluation_takes_threads_n_or_this_machines_share_not_the_trained_runs():
    """The trained run's threads chose its own machine's share; an evaluation takes threads=N, or
    its share here (bench.run.cores). A bad N is refused in one line."""
    trained = OmegaConf.create({"threads": 3, "data": {"seed": 0}, "eval": {"horizon": 8}})
    cfg = trained.copy()
    apply_overrides(cfg, ["data.seed=7"])
    assert cfg.threads is None and cfg.data.seed == 7
    cfg = trained.copy()
    apply_overrides(cfg, ["threads=2"])
    assert cfg.threads == 2
    with pytest.raises(ConfigError, match=r"threads=0 is invalid: use a whole number of torch threads"):
        apply_overrides(trained.copy(), ["threads=0"])


def test_trainer_arguments_need_no_plus_and_max_steps_ends_with_a_validation(workdir):
    """trainer.max_steps (not in default.yaml) is a key; a run it stops mid-epoch still validates,
    so the evaluated weights are best.ckpt at that step. trainer.precision=bf16-mixed trains and
    scores (the metrics in fp32)."""
    quick = [arg for arg in QUICK if "limit_train_batches" not in arg]
    result = run_cli([*quick, "trainer.max_steps=3", "trainer.max_epochs=2", "trainer.precision=bf16-mixed"], workdir)
    assert result.returncode == 0, result.stderr[-3000:]
    _, run = only_run(workdir)
    assert run.data.params["trainer.max_steps"] == "3" and run.data.params["trainer.precision"] == "bf16-mixed"
    assert run.data.tags["evaluated_checkpoint"].startswith("best.ckpt (step 3, val/loss ")
    metrics = run.data.metrics
    assert 0 < metrics["test/mse"] < 1 and 0 < metrics["test/ssim"] <= 1 and metrics["baseline/copylast_mse"] > 0


HARNESS_LINE = re.compile(r"^(\[[^]]+\]\[bench\]\[\w+\] - |results: |  \S+ +\S+$|view it: )")


def test_a_default_run_prints_the_harness_lines_only(workdir):
    """Lightning's accelerator lines and tips, its srun hint, torch's LeafSpec deprecation and
    MLflow's table-creation and pickle notes are silenced one by one (bench.quiet); what is left is
    the harness's own lines, and at most one other. A fresh interpreter, as `make run` starts."""
    command = [sys.executable, "-m", "bench", "trainer.max_steps=2", "data.num_sequences.test=32"]
    result = subprocess.run(command, cwd=workdir, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    others = [line for line in (result.stdout + result.stderr).splitlines() if line.strip() and not HARNESS_LINE.match(line)]
    assert len(others) <= 1, "\n".join(others)
    assert "view it: mlflow ui" in result.stdout and " - training ended at step 2 (budget)" in result.stdout


def test_piped_output_gets_a_line_per_epoch_not_a_bar(workdir):
    args = [arg for arg in QUICK if "enable_progress_bar" not in arg] + ["trainer.max_epochs=2"]
    result = run_cli(args, workdir)  # stdout and stderr are pipes here
    assert result.returncode == 0, result.stderr[-3000:]
    output = result.stdout + result.stderr
    assert "\r" not in output, "a progress bar wrote carriage returns into the log"
    epochs = [line for line in output.splitlines() if " - epoch " in line]
    assert len(epochs) == 2 and "epoch 2/2  step 8/8  train/loss " in epochs[1] and "val/mse " in epochs[1], epochs


def test_copylast_run_is_the_zero_line(workdir):
    result = run_cli(["model=copylast", *QUICK], workdir)
    assert result.returncode == 0, result.stderr[-3000:]
    _, run = only_run(workdir)
    assert run.data.metrics["test/mse"] == pytest.approx(2 / 96, abs=1e-9)
    assert run.data.metrics["params"] == 0


# Every bad input of issue 6 and the start of the one line it ends with (after "error: "). They are
# checked in-process (app.prepare is what `python -m bench` runs before it writes anything); the
# CLI tests below check the exit code, the one line and HYDRA_FULL_ERROR on a few of them.
BAD_INPUTS = [
    (["model.num_gu=0"], "model.num_gu=0 is invalid: use 1 or more"),
    (["model.mlp_hidden=0"], "model.mlp_hidden=0 is invalid: use 1 or more"),
    (["model.gate=tanh"], "model.gate='tanh' is unknown: use one of softmax, sigmoid, linear"),
    (["optim.lr=0"], "optim.lr=0 is invalid: use a positive"),
    (["optim.lr=-0.001"], "optim.lr=-0.001 is invalid: use a positive"),
    (["data.batch_size=0"], "data.batch_size=0 is invalid: use 1 or more"),
    (["data.seq_len=1"], "data.seq_len=1 is too short"),
    (["eval.context=10"], "eval.context=10 must be at least 1 and below data.seq_len=10: lower eval.context"),
    (["eval.closed_loop=backwards"], "eval.closed_loop='backwards' is unknown: use one of lotter, zero_error"),
    (["train.extrap_start=10"], "train.extrap_start=10 must be at least 1 and below data.seq_len=10: use the number of true frames"),
    (["train.extrap_start=2", "train.extrap_from_epoch=-1"], "train.extrap_from_epoch=-1 is invalid: use 0 or more"),
    (["model=convlstm", "model.readout=tanh"], "model.readout='tanh' is unknown: use one of clip, sigmoid"),
    (["+model.num_gus=4"], "model.num_gus=4 is not a setting of models.afa_prednet.AFAPredNet: did you mean model.num_gu?"),
    (["+data.polcy=sticky"], "data.polcy='sticky' is not a setting of data.minimal.MinimalDataModule: did you mean data.policy?"),
    (["data.height=9"], "model.height=9 does not divide by 2^(layers-1) = 2"),
    (["model.stack_sizes=[1,16,32]"], "model.stack_sizes=[1, 16, 32] and r_stack_sizes=[16, 16] differ in length"),
    (["model.stack_sizes=[3,16]"], "model.stack_sizes[0]=3 must equal the data's channel count (1): set model.stack_sizes[0]=1"),
    (["data.num_sequences.train=16"], "data.num_sequences.train=16 is smaller than one batch (batch_size=32)"),
    (["data=linetracer", "data.episodes.train=1", "data.batch_size=64"], "data.episodes.train=1 gives"),
    (["data=push", "data.objects=7"], "data.objects=7 is invalid: use 1 to 4 (more may not fit in the tray)"),
    (["data=push", "data.width=48"], "data.height=32, width=48 is invalid: the camera sees a square"),
    (["tracking.uri=http://127.0.0.1:9"], "tracking.uri=http://127.0.0.1:9 is unreachable"),
    (["tracking.uri=file:./mlruns"], "tracking.uri=file:./mlruns is MLflow's retired file store: use tracking.uri=sqlite:///mlflow.db"),
    (["tracking.uri=./mlruns"], "tracking.uri=./mlruns is MLflow's retired file store"),
    (["tracking.log_model=maybe"], "tracking.log_model='maybe' is invalid: use tracking.log_model=true or tracking.log_model=false"),
    (["data=linetracer", "data.cache_dir=/proc/bench-cache"], "data.cache_dir='/proc/bench-cache' is not a writable folder"),
    # trainer.*: the type from Lightning's signature, then Lightning's own checks of the value
    (["trainer.max_steps=abc"], "trainer.max_steps='abc' is invalid: use a whole number, or -1 for no limit"),
    (["trainer.max_steps=1.5"], "trainer.max_steps=1.5 is invalid: use a whole number, or -1 for no limit"),
    (["trainer.max_steps=-5"], "trainer.max_steps=-5 is invalid: `max_steps` must be a non-negative integer or -1"),
    (["trainer.max_epochs=true"], "trainer.max_epochs=True is invalid: use a whole number, -1 for no limit, or null"),
    (["trainer.precision=bf17"], "trainer.precision='bf17' is invalid: use one of 64, 32, 16, transformer-engine,"),
    (["trainer.deterministic=maybe"], "trainer.deterministic='maybe' is invalid: use one of warn, true, false or null"),
    (["trainer.accelerator=xpu"], "trainer.accelerator='xpu' is invalid: You selected an invalid accelerator name: `accelerator='xpu'`"),
    (["trainer.strategy=nope"], "trainer.strategy='nope' is invalid: You selected an invalid strategy name"),
    (["trainer.devices=x"], "trainer.devices='x' is invalid: `devices` selected with `CPUAccelerator` should be an int > 0: use a whole number"),
    (["trainer.max_time=abc"], "trainer.max_time='abc' is invalid: `Timer(duration='abc')` is not a valid duration"),  # Lightning's message names no key
    (["trainer.gradient_clip_algorithm=l3"], "trainer.gradient_clip_algorithm='l3' is invalid: `gradient_clip_algorithm` l3 is invalid"),
    (["trainer.limit_val_batches=1.5"], "trainer.limit_val_batches=1.5 is invalid: You have passed invalid value 1.5"),
    # databases: one connection try, its failure named (test_server.py: a refused login, no such database)
    (["tracking.uri=postgresql://user:secret@127.0.0.1:1/db"], "tracking.uri=postgresql://user:***@127.0.0.1:1/db is unreachable (connection failed"),
    (["tracking.uri=postgresql+nosuchdriver://user@127.0.0.1/db"], "tracking.uri=postgresql+nosuchdriver://user@127.0.0.1/db: its driver is not installed"),
    (["tracking.uri=foo://x"], "tracking.uri=foo://x has a scheme MLflow does not store runs in (foo://): use sqlite:///mlflow.db"),
]


@pytest.mark.parametrize("overrides, message", BAD_INPUTS, ids=[" ".join(o) for o, _ in BAD_INPUTS])
def test_bad_input_names_the_key_and_the_fix(workdir, make_cfg, monkeypatch, overrides, message):
    monkeypatch.delenv("MLFLOW_ALLOW_FILE_STORE", raising=False)
    cfg = make_cfg(overrides)
    with pytest.raises(ConfigError) as error:
        prepare(cfg)
    line = str(error.value)
    assert line.startswith(message) and "\n" not in line and ": " in line, line  # <key>=<value> ...: <fix>
    assert list(workdir.iterdir()) == []  # nothing half-written: no mlflow.db, no checkpoints, no data


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has the GPU that the message says is missing")
def test_a_gpu_run_without_a_gpu_says_so_before_anything_runs(workdir, make_cfg):
    with pytest.raises(ConfigError, match=r"^trainer.accelerator=gpu needs a CUDA GPU, and torch sees none here: use trainer.accelerator=cpu"):
        prepare(make_cfg(["trainer.accelerator=gpu"]))
    assert list(workdir.iterdir()) == []


def test_unreachable_server_answers_within_30_s(make_cfg):
    cfg = make_cfg(["tracking.uri=http://10.255.255.1:5000"])  # unroutable: the connection hangs until the timeout
    started = time.monotonic()
    with pytest.raises(ConfigError, match=r"^tracking.uri=http://10.255.255.1:5000 is unreachable .*: start the MLflow server"):
        prepare(cfg)
    assert time.monotonic() - started < 30


@pytest.mark.parametrize(
    "args, line",
    [
        (["model.mlp_hidden=0"], "error: model.mlp_hidden=0 is invalid: use 1 or more hidden units (the paper uses 4)"),
        (["+experiment=nope"], "error: experiment=nope: no such preset in conf/experiment/; choose one of: control_comparison, gu_ablation,"),
        (["seed=abc"], "error: seed='abc' is invalid: use a whole number from 0 to 4294967295, e.g. seed=0"),
        (["threads=0"], "error: threads=0 is invalid: use a whole number of torch threads (1 or more)"),
        (["force=maybe"], "error: force='maybe' is invalid: use force=true"),
        (["reuse=maybe"], "error: reuse='maybe' is unknown: use reuse=same_code (skip to or resume only a run of this code_version) or reuse=any_code"),
        (["+model.nonexistent=1"], "error: model.nonexistent=1 is not a setting of models.afa_prednet.AFAPredNet: use a key of its conf/model/ file"),
        (["trainer.max_steps=abc"], "error: trainer.max_steps='abc' is invalid: use a whole number, or -1 for no limit"),
        (["tracking.uri=postgresql://user@127.0.0.1:1/db"], "error: tracking.uri=postgresql://user@127.0.0.1:1/db is unreachable (connection failed: "),
    ],
)
def test_bad_input_on_the_command_line(workdir, args, line):
    result = run_cli(args, workdir, timeout=120)  # a guard against hanging, not a timing
    assert result.returncode == 2
    assert result.stderr.strip().splitlines() == [result.stderr.strip().splitlines()[-1]], result.stderr[-2000:]
    assert result.stderr.strip().startswith(line) and "Traceback" not in result.stderr
    assert {path.name for path in workdir.iterdir()} <= {"outputs"}  # Hydra's job log only: no mlflow.db, no checkpoints


def test_hydra_full_error_shows_the_traceback(workdir):
    result = run_cli(["model.num_gu=0"], workdir, timeout=120, env={"HYDRA_FULL_ERROR": "1"})
    assert result.returncode != 0
    assert "Traceback" in result.stderr and "num_gu=0 is invalid" in result.stderr
    assert not (workdir / "mlflow.db").exists()


def buggy(function, error: Exception):
    """`function` (a constructor or a world's generate) with a bug: it raises `error` after doing its work."""

    @functools.wraps(function)
    def broken(*args, **kwargs):
        function(*args, **kwargs)
        raise error

    return broken


@pytest.mark.parametrize("error", [ValueError("invalid literal for int() with base 10: 'x'"), TypeError("unsupported operand"), ZeroDivisionError("division by zero")])
def test_a_bug_in_a_model_is_not_a_bad_setting(make_cfg, monkeypatch, error):
    """Only a component's own check (models.SettingError, data.SettingError) is a bad setting; a
    ValueError or TypeError from inside its constructor is a bug, and propagates as itself."""
    from models.afa_prednet import AFAPredNet

    monkeypatch.setattr(AFAPredNet, "__init__", buggy(AFAPredNet.__init__, error))
    with pytest.raises(type(error)) as raised:
        prepare(make_cfg([]))
    assert raised.value is error and not isinstance(raised.value, ConfigError)


def test_a_bug_while_generating_the_data_is_not_a_bad_setting(make_cfg, monkeypatch):
    from data.minimal import MinimalDataModule

    bug = ValueError("operands could not be broadcast together with shapes (4,) (5,)")
    monkeypatch.setattr(MinimalDataModule, "generate", buggy(MinimalDataModule.generate, bug))
    with pytest.raises(ValueError) as raised:
        prepare(make_cfg([]))
    assert raised.value is bug


def test_a_bug_on_the_command_line_shows_its_traceback(workdir):
    """A model whose constructor has a bug (an internal ValueError): the run ends with the traceback
    down to the faulty line and exit code 1, not with a one-line `error: model....` and exit code 2."""
    (workdir / "buggy.py").write_text(
        "from models.afa_prednet import AFAPredNet\n\n\n"
        "class Buggy(AFAPredNet):\n"
        "    def __init__(self, **kwargs):\n"
        "        super().__init__(**kwargs)\n"
        "        int('not a number')  # the bug\n"
    )
    result = run_cli(["model._target_=buggy.Buggy", *QUICK], workdir, timeout=120)
    assert result.returncode == 1, result.stderr[-2000:]
    assert "Traceback (most recent call last)" in result.stderr and "int('not a number')  # the bug" in result.stderr
    assert result.stderr.strip().splitlines()[-1].startswith("Set the environment variable HYDRA_FULL_ERROR=1")
    assert "ValueError: invalid literal for int() with base 10: 'not a number'" in result.stderr
    assert "error: model." not in result.stderr and not (workdir / "mlflow.db").exists()


@pytest.mark.parametrize(
    ("flags", "precision", "said"),
    [("fpu sse2 avx2 fma", "bf16-mixed", True), ("avx2 avx512f avx512_bf16", "bf16-mixed", False), ("avx2 amx_bf16 amx_tile", "bf16-mixed", False),
     ("fpu sse2 avx2 fma", "32-true", False)],  # fmt: skip
)
def test_bf16_on_a_cpu_without_it_is_said_in_one_line(make_cfg, monkeypatch, caplog, flags, precision, said):
    """trainer.precision=bf16-mixed on a CPU with neither AMX nor AVX512-BF16 (faked here: the flags
    /proc/cpuinfo would show) runs emulated and slower than fp32, which the run says when it starts;
    on a CPU with either, and in fp32, it says nothing."""
    from bench.config import trainer_args

    monkeypatch.setattr(trainer_args, "cpuinfo", lambda field: {"flags": flags, "model name": "AMD EPYC 7B13 64-Core Processor"}[field])
    cfg = make_cfg([f"trainer.precision={precision}", "data.num_sequences={train: 64, val: 32, test: 32}"])
    with caplog.at_level("WARNING", logger="bench"):
        prepare(cfg)
    lines = [record.getMessage() for record in caplog.records if "bf16" in record.getMessage()]
    if said:
        assert lines == [
            "trainer.precision=bf16-mixed on AMD EPYC 7B13 64-Core Processor, which has no native bf16 (no AMX, no AVX512-BF16): oneDNN emulates "
            "it in fp32, so it only adds conversions (about 6x slower for the default afa run on an AVX2 AMD EPYC); use trainer.precision=32-true"
        ]
    else:
        assert lines == []
