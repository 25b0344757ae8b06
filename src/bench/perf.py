"""`python -m bench.perf`: what one training step and the harness cost on this machine.

Prints a table and writes `reports/perf/perf.json` and `reports/perf/perf.md`. Rows:

1. training-step throughput (forward + backward + Adam step, sequences/s) of every trainable
   model at three sizes (SIZES below: the minimal world, 64 x 64 with 3 layers, PredNet's KITTI
   configuration);
2. achieved GFLOP/s of each step (FlopCounterMode over forward + backward of one step, divided by
   the median step time) next to this machine's fp32 matmul peak (2048^3 torch.mm) measured in
   the same run;
3. AFA-PredNet step time against num_gu (minimal size);
4. PredNet step time against seq_len (minimal size);
5. world generation frames/s (line tracer, push) with 1 worker and with all cores;
6. harness overhead: where the wall time of a short default run goes (MLflow, data, evaluation,
   training), and the wall time of a 4-job joblib sweep with n_jobs=1 and n_jobs=2;
7. peak RSS of KITTI-size training, each in a subprocess of its own.

Every timing is the median of `repeats` individually timed steps after `warmup` steps (the
first warm-up step is the one whose FLOPs are counted), with fixed seeds. The machine may be
shared: the 1-minute load average is recorded at the start and end of every section, and the
CPU time of each step next to its wall time (CPU / wall near the thread count means the step
had the cores to itself). `--quick` runs a tiny subset (minimal size, one model, a few steps)
that proves the benchmark works; `--profile SIZE:MODEL` writes torch.profiler's table of one
step to `reports/perf/profile_SIZE_MODEL.txt`.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import io
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import torch
import torch.nn.functional as F

MODELS = ("prednet", "afa", "concat", "convlstm")  # copy-last has nothing to train
ACTION_DIM = 2

# Benchmark sizes. ConvLSTM uses PredNet's R stack sizes as its hidden sizes.
SIZES = {
    "minimal": {  # the paper's minimal world, the harness's default model config
        "channels": 1, "height": 8, "width": 12, "stack_sizes": [1, 16], "r_stack_sizes": [16, 16],
        "batch": 32, "seq_len": 10, "warmup": 3, "repeats": 10,
    },
    "64": {  # a 64 x 64 grey world with 3 layers
        "channels": 1, "height": 64, "width": 64, "stack_sizes": [1, 16, 32], "r_stack_sizes": [16, 16, 32],
        "batch": 8, "seq_len": 10, "warmup": 2, "repeats": 5,
    },
    "kitti": {  # Lotter et al.'s KITTI configuration
        "channels": 3, "height": 128, "width": 160, "stack_sizes": [3, 48, 96, 192], "r_stack_sizes": [3, 48, 96, 192],
        "batch": 4, "seq_len": 10, "warmup": 1, "repeats": 2,
    },
}  # fmt: skip
SUBPROCESS_SIZES = ("kitti",)  # measured in a subprocess each, which also gives the peak RSS

TARGETS = {  # (description, comparison, value)
    "prednet_kitti_peak_fraction": ("PredNet KITTI >= 80% of matmul peak", ">=", 0.80),
    "prednet_kitti_rss_gb": ("PredNet KITTI peak RSS <= 3.25 GB", "<=", 3.25),
    "prednet_minimal_seq_per_s": ("PredNet minimal >= 276 seq/s", ">=", 276.0),
    "afa_gu8_over_gu1": ("AFA num_gu=8 step <= 3x num_gu=1", "<=", 3.0),
    "seq_len_40_over_10": ("seq_len 40 step <= 4.4x seq_len 10", "<=", 4.4),
    "mlflow_share": ("MLflow logging < 5% of a default run", "<", 0.05),
    "sweep_speedup": ("4-job sweep n_jobs=2 >= 1.6x faster than n_jobs=1", ">=", 1.6),
}

# A short default run for the harness-overhead row and the sweep row.
HARNESS_OVERRIDES = ["model=afa", "data=minimal", "trainer.max_epochs=1", "trainer.enable_progress_bar=false"]
SWEEP_OVERRIDES = [
    "model=afa", "seed=0,1,2,3", "threads=1", "force=true", "trainer.max_epochs=2", "trainer.enable_progress_bar=false",
]  # fmt: skip: default data and a quarter of the default epochs: jobs of about 40 s each on one core.
# Each parallel worker pays its imports (about 7 s) and the sweep's parent its start and report
# (about 12 s) whatever the job length; with 20 s jobs that alone held the speed-up to 1.5x.


def default_epochs() -> int:
    """trainer.max_epochs of the default config: the harness row is extrapolated to it."""
    from omegaconf import OmegaConf

    here = Path(__file__).resolve().parent
    conf = here.parents[1] / "conf" if (here.parents[1] / "conf" / "config.yaml").is_file() else here / "conf"
    return int(OmegaConf.load(conf / "trainer" / "default.yaml").max_epochs)


def load() -> float:
    return os.getloadavg()[0]


def log(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


# ---------------------------------------------------------------------------------------------
# Models and steps


def build_model(name: str, size: dict, **overrides) -> torch.nn.Module:
    from models.afa_prednet import AFAPredNet
    from models.concat_prednet import ConcatPredNet
    from models.convlstm import ConvLSTMPredictor
    from models.prednet import PredNet

    shape = {"height": size["height"], "width": size["width"]}
    prednet = {"stack_sizes": size["stack_sizes"], "r_stack_sizes": size["r_stack_sizes"], **shape}
    if name == "prednet":
        return PredNet(**prednet, **overrides)
    if name == "afa":  # conf/model/afa.yaml's defaults
        return AFAPredNet(**{"num_gu": 2, "mlp_hidden": 4, "gate": "softmax", **overrides}, action_dim=ACTION_DIM, **prednet)
    if name == "concat":
        return ConcatPredNet(action_dim=ACTION_DIM, **prednet, **overrides)
    if name == "convlstm":
        return ConvLSTMPredictor(channels=size["channels"], hidden_sizes=size["r_stack_sizes"], **shape, **overrides)
    raise ValueError(f"model={name!r} is unknown: use one of {', '.join(MODELS)}")


def make_batch(size: dict, seq_len: int | None = None, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Frames in [0, 1] and one-hot actions; the content does not change the cost."""
    generator = torch.Generator().manual_seed(seed)
    steps = seq_len or size["seq_len"]
    frames = torch.rand(size["batch"], steps, size["channels"], size["height"], size["width"], generator=generator)
    actions = F.one_hot(torch.randint(ACTION_DIM, (size["batch"], steps), generator=generator), ACTION_DIM).float()
    return frames, actions


def objective(model, frames, actions) -> torch.Tensor:
    """The harness's training objective (bench.task.PredictionTask.objective)."""
    if hasattr(model, "loss"):
        return model.loss(frames, actions)[0]
    return F.mse_loss(model(frames, actions)[:, 1:], frames[:, 1:])


def train_step(model, optimizer, frames, actions) -> None:
    optimizer.zero_grad(set_to_none=True)  # as Lightning does
    objective(model, frames, actions).backward()
    optimizer.step()


def count_flops(model, optimizer, frames, actions) -> int:
    """FLOPs of one training step (forward + backward; the optimizer does no matmul/conv)."""
    from torch.utils.flop_counter import FlopCounterMode

    counter = FlopCounterMode(display=False)
    with counter:
        train_step(model, optimizer, frames, actions)
    return counter.get_total_flops()


def median(values: list[float]) -> float:
    return float(statistics.median(values))


def time_training(name: str, size: dict, warmup: int, repeats: int, seed: int = 0, seq_len: int | None = None, **overrides) -> dict:
    """Median wall and CPU seconds of a training step, after `warmup` steps (the first FLOP-counted)."""
    torch.manual_seed(seed)
    model = build_model(name, size, **overrides)
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    frames, actions = make_batch(size, seq_len, seed)
    load_start = load()
    flops = count_flops(model, optimizer, frames, actions)
    for _ in range(warmup - 1):
        train_step(model, optimizer, frames, actions)
    walls, cpus = [], []
    for _ in range(repeats):
        wall, cpu = time.perf_counter(), time.process_time()
        train_step(model, optimizer, frames, actions)
        walls.append(time.perf_counter() - wall)
        cpus.append(time.process_time() - cpu)
    step = median(walls)
    return {
        "model": name,
        "batch": size["batch"],
        "seq_len": frames.shape[1],
        "params": sum(p.numel() for p in model.parameters()),
        "warmup": warmup,
        "repeats": repeats,
        "step_s": step,
        "step_min_s": min(walls),
        "steps_s": walls,
        "cpu_s": median(cpus),
        "cpu_per_wall": median(cpus) / step,
        "seq_per_s": size["batch"] / step,
        "gflop_per_step": flops / 1e9,
        "gflop_per_s": flops / 1e9 / step,
        "load_start": load_start,
        "load_end": load(),
        **{key: value for key, value in overrides.items()},
    }


def matmul_peak(n: int = 2048, repeats: int = 5) -> dict:
    """fp32 torch.mm GFLOP/s of the fastest of `repeats` products after two warm-up ones (the
    peak: on a shared machine the median also measures the neighbours)."""
    generator = torch.Generator().manual_seed(0)
    a, b = torch.randn(n, n, generator=generator), torch.randn(n, n, generator=generator)
    out = torch.empty(n, n)
    times = []
    for i in range(repeats + 2):
        start = time.perf_counter()
        torch.mm(a, b, out=out)
        if i >= 2:
            times.append(time.perf_counter() - start)
    flops = 2 * n**3
    return {"n": n, "seconds": min(times), "gflop_per_s": flops / min(times) / 1e9, "median_gflop_per_s": flops / median(times) / 1e9, "load": load()}


def rss_gb(kilobytes: int) -> float:
    return kilobytes * 1024 / 1e9  # ru_maxrss is in KiB on Linux


# ---------------------------------------------------------------------------------------------
# Children: a training in a process of its own, and an instrumented `python -m bench` run


def size_of(args, name: str) -> dict:
    """SIZES[name], with --batch applied."""
    return {**SIZES[name], **({"batch": args.batch} if args.batch else {})}


def vm_hwm_gb() -> float:
    """This process's peak RSS (VmHWM): unlike ru_maxrss it starts afresh at exec."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return rss_gb(int(line.split()[1]))
    return rss_gb(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)


def child_step(args) -> dict:
    size = size_of(args, args.size)
    peak = matmul_peak(args.matmul_n)
    result = time_training(args.model, size, args.warmup, args.repeats)
    result.update(
        {
            "size": args.size,
            "matmul_peak_gflop_per_s": peak["gflop_per_s"],
            "peak_fraction": result["gflop_per_s"] / peak["gflop_per_s"],
            "rss_self_gb": vm_hwm_gb(),
        }
    )
    return result


# Runs a command and reports the largest RSS of its children. Linux carries the RSS high-water
# mark of the process that forks over exec into ru_maxrss, so the benchmark's own (large) RSS
# would leak into RUSAGE_CHILDREN: this small launcher stands between them.
LAUNCHER = """
import json, resource, subprocess, sys
code = subprocess.run(sys.argv[2:]).returncode
open(sys.argv[1], "w").write(json.dumps({"returncode": code, "maxrss_kb": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss}))
sys.exit(code)
"""


def run_child(kind: str, options: list[str], timeout: float, cwd: str | None = None, rest: list[str] = ()) -> dict:
    """`python -m bench.perf --child KIND ...` in a subprocess: its result, wall time and peak RSS
    (RUSAGE_CHILDREN of a launcher that runs only that child)."""
    with tempfile.TemporaryDirectory(prefix="bench-perf-") as folder:
        result_path, rusage_path = Path(folder) / "result.json", Path(folder) / "rusage.json"
        threads = ["--threads", str(torch.get_num_threads())]  # as set in this process
        command = [sys.executable, "-m", "bench.perf", "--child", kind, "--result", str(result_path), *threads, *options, "--", *rest]
        start = time.perf_counter()
        completed = subprocess.run(
            [sys.executable, "-c", LAUNCHER, str(rusage_path), *command], cwd=cwd, capture_output=True, text=True, timeout=timeout
        )
        wall = time.perf_counter() - start
        if completed.returncode != 0 or not result_path.exists():
            raise RuntimeError(f"perf child {kind} {options} failed ({completed.returncode}):\n{completed.stderr[-3000:]}")
        result = json.loads(result_path.read_text())
        result["rss_children_gb"] = rss_gb(json.loads(rusage_path.read_text())["maxrss_kb"])
    result["child_wall_s"] = wall
    return result


class Ledger:
    """Wall time attributed to the innermost instrumented call (exclusive time per category)."""

    def __init__(self):
        self.stack: list[str] = []
        self.totals: dict[str, float] = defaultdict(float)
        self.in_fit: dict[str, float] = defaultdict(float)  # the part spent inside trainer.fit
        self.calls: dict[str, int] = defaultdict(int)
        self.mark = time.perf_counter()

    def _flush(self) -> None:
        now = time.perf_counter()
        category = self.stack[-1] if self.stack else "other"
        self.totals[category] += now - self.mark
        if "train" in self.stack:
            self.in_fit[category] += now - self.mark
        self.mark = now

    def wrap(self, owner, name: str, category) -> None:
        original = getattr(owner, name)

        @functools.wraps(original)
        def timed(*args, **kwargs):
            self._flush()
            cat = category(self) if callable(category) else category
            self.stack.append(cat)
            self.calls[cat] += 1
            try:
                return original(*args, **kwargs)
            finally:
                self._flush()
                self.stack.pop()

        setattr(owner, name, timed)


def child_harness(args, overrides: list[str]) -> dict:
    """An instrumented `python -m bench OVERRIDES` in the current (temporary) directory."""
    started = time.perf_counter()
    import lightning
    import lightning.pytorch.loggers
    import torch.utils.data.dataloader as dataloader
    from lightning.pytorch.loops.evaluation_loop import _EvaluationLoop
    from mlflow.tracking import MlflowClient

    import bench.app
    import bench.tracking
    import data.datamodule
    from bench.task import PredictionTask

    imports = time.perf_counter() - started
    db_start = time.perf_counter()
    bench.tracking.ensure_experiment("sqlite:///mlflow.db", "bench")  # a first run would also migrate a new database
    db_create = time.perf_counter() - db_start

    ledger = Ledger()
    for name in dir(MlflowClient):
        if not name.startswith("_") and callable(getattr(MlflowClient, name)) and not isinstance(getattr(MlflowClient, name), type):
            ledger.wrap(MlflowClient, name, "mlflow")
    for name in ("log_metrics", "log_hyperparams"):
        ledger.wrap(lightning.pytorch.loggers.MLFlowLogger, name, "mlflow")
    ledger.wrap(data.datamodule.SequenceDataModule, "setup", "data_setup")
    ledger.wrap(data.datamodule, "tensors_hash", "data_setup")
    ledger.wrap(dataloader._BaseDataLoaderIter, "__next__", "data_loading")
    ledger.wrap(lightning.Trainer, "fit", "train")
    ledger.wrap(lightning.Trainer, "test", "test")
    ledger.wrap(lightning.Trainer, "save_checkpoint", "checkpoint")
    ledger.wrap(_EvaluationLoop, "run", lambda ledger: "test" if "test" in ledger.stack else "validation")
    ledger.wrap(PredictionTask, "training_step", "train")
    ledger.wrap(bench.app, "flops_per_frame", "test")
    ledger.wrap(bench.app, "log_artifacts", "artifacts")
    ledger.wrap(bench.tracking, "git_state", "git")

    sys.argv = ["bench", *overrides]
    main_start = time.perf_counter()
    ledger.mark = main_start
    try:
        bench.app.main()
    except SystemExit as exit:
        if exit.code not in (None, 0):
            raise
    ledger._flush()
    return {
        "overrides": overrides,
        "imports_s": imports,
        "db_create_s": db_create,
        "main_s": time.perf_counter() - main_start,
        "categories_s": dict(ledger.totals),
        "categories_in_fit_s": dict(ledger.in_fit),
        "calls": dict(ledger.calls),
    }


# ---------------------------------------------------------------------------------------------
# Sections


def section_steps(args, report: dict) -> None:
    rows = report.setdefault("train_step", [])
    for size_name in args.sizes:
        size = size_of(args, size_name)
        warmup = args.warmup if args.warmup is not None else size["warmup"]
        repeats = args.repeats if args.repeats is not None else size["repeats"]
        in_child = size_name in SUBPROCESS_SIZES or args.child_all
        if not in_child:
            peak = matmul_peak(args.matmul_n)
            report["matmul_peak"].append({**peak, "before": f"size {size_name}"})
        for name in args.models:
            log(f"  step: {name} at {size_name} ({warmup} warm-up + {repeats} timed){' in a subprocess' if in_child else ''}")
            if in_child:
                options = ["--size", size_name, "--model", name, "--warmup", str(warmup), "--repeats", str(repeats), "--matmul-n", str(args.matmul_n)]
                options += ["--batch", str(args.batch)] if args.batch else []
                row = run_child("step", options, timeout=3600)
                report["matmul_peak"].append({"n": args.matmul_n, "gflop_per_s": row["matmul_peak_gflop_per_s"], "before": f"{name} at {size_name} (subprocess)"})
            else:
                row = time_training(name, size, warmup, repeats)
                row.update({"matmul_peak_gflop_per_s": peak["gflop_per_s"], "peak_fraction": row["gflop_per_s"] / peak["gflop_per_s"]})
            row["size"] = size_name
            rows.append(row)
            log(f"    {row['step_s']:.4g} s/step, {row['seq_per_s']:.4g} seq/s, {row['gflop_per_s']:.3g} GFLOP/s ({row['peak_fraction']:.0%} of peak)")


def section_scaling(args, report: dict, key: str, model: str, setting: str, values: list[int]) -> None:
    """Step time of `model` at the minimal size against one setting (num_gu or seq_len), each
    value relative to the first; `linear_relative` is what strictly linear growth would give."""
    size = size_of(args, "minimal")
    repeats = args.repeats if args.repeats is not None else size["repeats"]
    warmup = args.warmup if args.warmup is not None else size["warmup"]
    rows = report.setdefault(key, [])
    for value in values:
        row = time_training(model, size, warmup, repeats, **{setting: value})
        row[setting] = value
        rows.append(row)
        log(f"  {model} {setting}={value}: {row['step_s']:.4g} s/step, {row['gflop_per_step']:.3g} GFLOP/step")
    for row in rows:
        row["relative"] = row["step_s"] / rows[0]["step_s"]
        row["linear_relative"] = row[setting] / rows[0][setting]
        row["flop_relative"] = row["gflop_per_step"] / rows[0]["gflop_per_step"]


def section_num_gu(args, report: dict) -> None:
    section_scaling(args, report, "afa_num_gu", "afa", "num_gu", args.num_gu)


def section_seq_len(args, report: dict) -> None:
    section_scaling(args, report, "seq_len", "prednet", "seq_len", args.seq_lens)


def section_memory(args, report: dict) -> None:
    """Peak RSS of training at the KITTI size: the subprocess rows of the step section, or run one."""
    size_name = "minimal" if args.quick else "kitti"
    rows = [row for row in report["train_step"] if row["size"] == size_name and "rss_self_gb" in row]
    if not rows:  # the step section did not run this size in a subprocess: run PredNet alone
        options = ["--size", size_name, "--model", "prednet", "--warmup", "1", "--repeats", "1", "--matmul-n", str(args.matmul_n)]
        options += ["--batch", str(args.batch)] if args.batch else []
        log(f"  memory: prednet at {size_name} in a subprocess")
        row = run_child("step", options, timeout=3600)
        row["size"] = size_name
        rows = [row]
    report["memory"] = [
        {key: row[key] for key in ("model", "size", "batch", "seq_len", "rss_children_gb", "rss_self_gb")} for row in rows
    ]
    for row in report["memory"]:
        log(f"  memory: {row['model']} at {row['size']}: peak RSS {row['rss_children_gb']:.3g} GB")


def section_generation(args, report: dict) -> None:
    """Frames/s of each simulated world's generator (counterfactual probes included), 1 worker and all cores."""
    from data.linetracer import LineTracerDataModule
    from data.push import PushDataModule

    # Long enough that the worker pool's start is a small part: 16 episodes of each world's default length.
    worlds = {"linetracer": (LineTracerDataModule, 200), "push": (PushDataModule, 60)}
    episodes = {"train": 8, "val": 4, "test": 4} if not args.quick else {"train": 1, "val": 1, "test": 1}
    rows = report.setdefault("generation", [])
    for world, (datamodule_class, length) in worlds.items():
        length = length if not args.quick else 20
        for workers in sorted({1, os.cpu_count() or 1}) if not args.quick else [1]:
            with tempfile.TemporaryDirectory(prefix="bench-perf-cache-") as cache_dir:
                datamodule = datamodule_class(
                    episodes=episodes, episode_length=length, seq_len=10, batch_size=1, cache_dir=cache_dir, workers=workers, seed=0
                )
                load_start, start = load(), time.perf_counter()
                with contextlib.redirect_stderr(io.StringIO()):  # the generator's progress bars
                    datamodule.setup()
                seconds = time.perf_counter() - start
            frames = sum(episodes.values()) * length
            probes = sum(episodes.values()) * datamodule.windows_per_episode
            rows.append(
                {"world": world, "frame": f"{datamodule.channels}x{datamodule.height}x{datamodule.width}", "workers": workers,
                 "episodes": episodes, "episode_length": length, "frames": frames, "cf_probes": probes,
                 "seconds": seconds, "frames_per_s": frames / seconds, "load_start": load_start, "load_end": load()}
            )  # fmt: skip
            log(f"  {world} workers={workers}: {frames / seconds:.4g} frames/s")


def section_harness(args, report: dict) -> None:
    overrides = HARNESS_OVERRIDES + args.harness_overrides
    log(f"  harness: python -m bench {' '.join(overrides)} (instrumented)")
    with tempfile.TemporaryDirectory(prefix="bench-perf-run-") as workdir:
        load_start = load()
        result = run_child("harness", [], timeout=1800, cwd=workdir, rest=overrides)
    wall = result["child_wall_s"]
    categories = dict(result["categories_s"])
    categories["startup"] = wall - result["main_s"] - result["db_create_s"]  # interpreter, imports
    categories["db_create"] = result["db_create_s"]
    shares = {key: value / wall for key, value in categories.items()}
    groups = {
        "mlflow": shares.get("mlflow", 0.0),
        "data": shares.get("data_setup", 0.0) + shares.get("data_loading", 0.0),
        "evaluation": shares.get("validation", 0.0) + shares.get("test", 0.0),
        "training": shares.get("train", 0.0),
        "checkpoints": shares.get("checkpoint", 0.0),
        "artifacts": shares.get("artifacts", 0.0),
        "startup": shares.get("startup", 0.0) + shares.get("db_create", 0.0),
    }
    groups["other"] = 1.0 - sum(groups.values())
    # Model of the full default run (the default config's epochs): what fit spends scales with epochs.
    epochs = [int(o.split("=")[1]) for o in overrides if o.startswith("trainer.max_epochs=")]
    full = default_epochs()
    epochs = epochs[-1] if epochs else full
    scale = full / epochs
    in_fit = result["categories_in_fit_s"]
    modelled = {key: value + (scale - 1) * in_fit.get(key, 0.0) for key, value in categories.items()}
    modelled_wall = sum(modelled.values())
    report["harness"] = {
        "overrides": overrides,
        "wall_s": wall,
        "seconds": categories,
        "shares": shares,
        "groups": groups,
        "calls": result["calls"],
        "load_start": load_start,
        "load_end": load(),
        "default_run_model": {
            "epochs": full,
            "wall_s": modelled_wall,
            "mlflow_share": modelled.get("mlflow", 0.0) / modelled_wall,
            "note": f"trainer.fit's part of each category scaled by {scale:g} (epochs {epochs} -> {full})",
        },
    }
    log(f"  harness: {wall:.1f} s wall; mlflow {groups['mlflow']:.1%}, data {groups['data']:.1%}, evaluation {groups['evaluation']:.1%}")


def section_sweep(args, report: dict) -> None:
    rows = report.setdefault("sweep", [])
    for n_jobs in (1, 2):
        overrides = ["-m", *SWEEP_OVERRIDES, "hydra/launcher=joblib", f"hydra.launcher.n_jobs={n_jobs}"]
        log(f"  sweep: python -m bench {' '.join(overrides)}")
        with tempfile.TemporaryDirectory(prefix="bench-perf-sweep-") as workdir:
            # One database per sweep, created before the jobs start (parallel jobs race in its migration).
            setup = "from bench.tracking import ensure_experiment; ensure_experiment('sqlite:///mlflow.db', 'bench')"
            subprocess.run([sys.executable, "-c", setup], cwd=workdir, check=True, capture_output=True, timeout=300)
            load_start, start = load(), time.perf_counter()
            completed = subprocess.run([sys.executable, "-m", "bench", *overrides], cwd=workdir, capture_output=True, text=True, timeout=1800)
            wall = time.perf_counter() - start
            finished = completed.stdout.count("results: model=")
        row = {"n_jobs": n_jobs, "jobs": 4, "finished": finished, "returncode": completed.returncode, "wall_s": wall,
               "load_start": load_start, "load_end": load(), "overrides": overrides}  # fmt: skip
        if completed.returncode:
            row["stderr_tail"] = completed.stderr[-2000:]
        rows.append(row)
        log(f"  sweep n_jobs={n_jobs}: {wall:.1f} s, {finished}/4 jobs finished, rc {completed.returncode}")
    if len(rows) == 2 and all(row["returncode"] == 0 for row in rows):
        report["sweep_speedup"] = rows[0]["wall_s"] / rows[1]["wall_s"]


def profile(args, spec: str, out_dir: Path) -> None:
    """torch.profiler's table of one training step (after warm-up) of SIZE:MODEL."""
    from torch.profiler import ProfilerActivity
    from torch.profiler import profile as torch_profile

    size_name, name = spec.split(":")
    size = size_of(args, size_name)
    torch.manual_seed(0)
    model = build_model(name, size)
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    frames, actions = make_batch(size)
    for _ in range(min(size["warmup"], 2)):
        train_step(model, optimizer, frames, actions)
    with torch_profile(activities=[ProfilerActivity.CPU], record_shapes=False) as prof:
        train_step(model, optimizer, frames, actions)
    table = prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=30)
    path = out_dir / f"profile_{size_name}_{name}.txt"
    path.write_text(f"torch.profiler, one training step of {name} at {size_name}, load {load():.2f}\n{table}\n")
    log(f"  profile written to {path}")


# ---------------------------------------------------------------------------------------------
# Report


def evaluate_targets(report: dict) -> list[dict]:
    values = {}
    steps = {(row["model"], row["size"]): row for row in report.get("train_step", [])}
    if ("prednet", "kitti") in steps:
        values["prednet_kitti_peak_fraction"] = steps["prednet", "kitti"]["best_peak_fraction"]
    memory = {(row["model"], row["size"]): row for row in report.get("memory", [])}
    if ("prednet", "kitti") in memory:
        values["prednet_kitti_rss_gb"] = memory["prednet", "kitti"]["rss_children_gb"]
    if ("prednet", "minimal") in steps:
        values["prednet_minimal_seq_per_s"] = steps["prednet", "minimal"]["seq_per_s"]
    gu = {row["num_gu"]: row["step_s"] for row in report.get("afa_num_gu", [])}
    if 1 in gu and 8 in gu:
        values["afa_gu8_over_gu1"] = gu[8] / gu[1]
    lengths = {row["seq_len"]: row["step_s"] for row in report.get("seq_len", [])}
    if 10 in lengths and 40 in lengths:
        values["seq_len_40_over_10"] = lengths[40] / lengths[10]
    if "harness" in report:
        values["mlflow_share"] = report["harness"]["groups"]["mlflow"]
    if "sweep_speedup" in report:
        values["sweep_speedup"] = report["sweep_speedup"]
    results = []
    for key, (text, op, target) in TARGETS.items():
        if key not in values:
            results.append({"target": key, "description": text, "value": None, "met": None})
            continue
        value = values[key]
        met = {">=": value >= target, "<=": value <= target, "<": value < target}[op]
        # How far from the target, as a fraction of it (positive: better than needed).
        margin = (value - target) / target if op == ">=" else (target - value) / target
        results.append({"target": key, "description": text, "value": value, "goal": f"{op} {target:g}", "met": met, "margin": margin})
    return results


def markdown(report: dict) -> str:
    meta = report["meta"]
    lines = [
        "# bench.perf",
        "",
        f"{meta['started']}; {meta['cpu']} ({meta['cores']} cores), torch {meta['torch']} ({meta['torch_threads']} threads), "
        f"python {meta['python']}. 1-minute load average: {meta['load_start']:.2f} at start, {meta['load_end']:.2f} at end. "
        f"Took {meta['duration_s']:.0f} s. Command: `{meta['command']}`",
        "",
        "Medians of individually timed steps after warm-up (best: the fastest step); CPU/wall is the process CPU time "
        "per step over its wall time (about the thread count when the step had the cores to itself).",
        "",
    ]
    if max(meta["load_start"], meta["load_end"]) > meta["cores"]:
        lines += [
            f"**The load average exceeded the {meta['cores']} cores.** Neighbours' work slows every row, and steps "
            "with many small operations on more than one thread the most: each parallel region waits until all its "
            "threads have been given a time slice. Compare such rows only with rows measured under a similar load, "
            "or rerun with `--threads 1` and compare CPU s/step.",
            "",
        ]
    peaks = report.get("matmul_peak", [])
    if peaks:
        values = [p["gflop_per_s"] for p in peaks]
        lines += [
            f"fp32 matmul peak ({peaks[0]['n']}^3 torch.mm): {min(values):.1f} to {max(values):.1f} GFLOP/s over {len(values)} measurements. "
            "A step's share of the peak is given against the measurement just before it (adjacent) and against the best "
            "of the run; the targets use the best, which no neighbour's load can inflate.",
            "",
        ]
    if report.get("train_step"):
        lines += [
            "## Training step (forward + backward + Adam)",
            "",
            "| model | size | batch x T | s/step | best s/step | seq/s | GFLOP/step | GFLOP/s | % of adjacent peak | % of best peak | CPU s/step | CPU/wall | load |",
            "| --- | --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | --- |",
        ]
        for r in report["train_step"]:
            lines.append(
                f"| {r['model']} | {r['size']} | {r['batch']} x {r['seq_len']} | {r['step_s']:.4g} | {r['step_min_s']:.4g} | {r['seq_per_s']:.4g} | "
                f"{r['gflop_per_step']:.3g} | {r['gflop_per_s']:.3g} | {r['peak_fraction']:.0%} | {r['best_peak_fraction']:.0%} | {r['cpu_s']:.4g} | {r['cpu_per_wall']:.2f} | "
                f"{r['load_start']:.2f}-{r['load_end']:.2f} |"
            )
        lines.append("")
    if report.get("afa_num_gu"):
        lines += ["## AFA-PredNet against num_gu (minimal size)", "", "| num_gu | s/step | x num_gu=1 | GFLOP/step | x FLOPs | GFLOP/s | CPU s/step | load |", "| ---: | ---: | ---: | ---: | ---: | ---: | ---: | --- |"]
        for r in report["afa_num_gu"]:
            lines.append(
                f"| {r['num_gu']} | {r['step_s']:.4g} | {r['relative']:.2f} | {r['gflop_per_step']:.3g} | {r['flop_relative']:.2f} | {r['gflop_per_s']:.3g} | "
                f"{r['cpu_s']:.4g} | {r['load_start']:.2f}-{r['load_end']:.2f} |"
            )
        lines.append("")
    if report.get("seq_len"):
        first = report["seq_len"][0]["seq_len"]
        lines += ["## PredNet against seq_len (minimal size)", "", f"| seq_len | s/step | x seq_len {first} | linear | CPU s/step | load |", "| ---: | ---: | ---: | ---: | ---: | --- |"]
        for r in report["seq_len"]:
            lines.append(f"| {r['seq_len']} | {r['step_s']:.4g} | {r['relative']:.2f} | {r['linear_relative']:.0f} | {r['cpu_s']:.4g} | {r['load_start']:.2f}-{r['load_end']:.2f} |")
        lines.append("")
    if report.get("generation"):
        lines += ["## World generation (counterfactual probes included)", "", "| world | frame | workers | episodes x frames | seconds | frames/s | load |", "| --- | --- | ---: | --- | ---: | ---: | --- |"]
        for r in report["generation"]:
            count = sum(r["episodes"].values())
            lines.append(f"| {r['world']} | {r['frame']} | {r['workers']} | {count} x {r['episode_length']} | {r['seconds']:.3g} | {r['frames_per_s']:.4g} | {r['load_start']:.2f}-{r['load_end']:.2f} |")
        lines.append("")
    if "harness" in report:
        h = report["harness"]
        lines += [
            "## Harness overhead",
            "",
            f"`python -m bench {' '.join(h['overrides'])}`: {h['wall_s']:.1f} s wall (load {h['load_start']:.2f}-{h['load_end']:.2f}); "
            "time attributed to the innermost instrumented call.",
            "",
            "| part | seconds | share |",
            "| --- | ---: | ---: |",
        ]
        for key, value in sorted(h["seconds"].items(), key=lambda item: -item[1]):
            lines.append(f"| {key} | {value:.2f} | {h['shares'][key]:.1%} |")
        g = h["groups"]
        m = h["default_run_model"]
        lines += [
            "",
            f"MLflow {g['mlflow']:.1%}, data {g['data']:.1%} (generation and batches), evaluation {g['evaluation']:.1%} "
            f"(validation and test), training {g['training']:.1%}, checkpoints {g['checkpoints']:.1%}, startup {g['startup']:.1%} "
            f"(imports, and {h['seconds']['db_create']:.1f} s to create a new mlflow.db). Modelled for the full "
            f"{m['epochs']}-epoch default run: {m['wall_s']:.0f} s, MLflow {m['mlflow_share']:.1%} ({m['note']}).",
            "",
        ]
    if report.get("sweep"):
        lines += ["## 4-job sweep (joblib launcher, threads=1)", "", "| n_jobs | wall s | finished | load |", "| ---: | ---: | ---: | --- |"]
        for r in report["sweep"]:
            lines.append(f"| {r['n_jobs']} | {r['wall_s']:.1f} | {r['finished']}/4 | {r['load_start']:.2f}-{r['load_end']:.2f} |")
        if "sweep_speedup" in report:
            lines.append(f"\nspeed-up n_jobs=2 over n_jobs=1: {report['sweep_speedup']:.2f}x")
        lines.append("")
    if report.get("memory"):
        lines += [
            "## Peak RSS of training (subprocess)", "",
            "RUSAGE_CHILDREN of a launcher that runs only the training; VmHWM as the training process saw it. "
            "GB = 10^9 bytes; both include Python and torch (about 0.3 GB).", "",
            "| model | size | peak RSS GB | VmHWM GB |", "| --- | --- | ---: | ---: |",
        ]  # fmt: skip
        for r in report["memory"]:
            lines.append(f"| {r['model']} | {r['size']} | {r['rss_children_gb']:.3g} | {r['rss_self_gb']:.3g} |")
        lines.append("")
    for section, error in report.get("errors", {}).items():
        lines += [f"**{section} failed**: `{error.splitlines()[0] if error else ''}` (full text in the JSON)", ""]
    if report.get("targets"):
        lines += ["## Targets", "", "| target | value | met | margin |", "| --- | ---: | --- | ---: |"]
        for t in report["targets"]:
            if t["value"] is None:
                lines.append(f"| {t['description']} | not measured | | |")
            else:
                lines.append(f"| {t['description']} | {t['value']:.4g} | {'yes' if t['met'] else 'NO'} | {t['margin']:+.0%} |")
        lines.append("")
    return "\n".join(lines)


def cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


SECTIONS = ("steps", "num_gu", "seq_len", "memory", "generation", "harness", "sweep")


def parse(argv: list[str] | None) -> tuple[argparse.Namespace, list[str]]:
    parser = argparse.ArgumentParser(prog="python -m bench.perf", description=__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", default="minimal,64,kitti", help=f"comma-separated, of {', '.join(SIZES)}")
    parser.add_argument("--models", default=",".join(MODELS), help=f"comma-separated, of {', '.join(MODELS)}")
    parser.add_argument("--repeats", type=int, help="timed steps per measurement (default per size: minimal 10, 64 5, kitti 2)")
    parser.add_argument("--warmup", type=int, help="warm-up steps, the first FLOP-counted (default per size: 3, 2, 1)")
    parser.add_argument("--sections", default=",".join(SECTIONS), help=f"comma-separated, of {', '.join(SECTIONS)}")
    parser.add_argument("--quick", action="store_true", help="a tiny run that proves it works: minimal size, one model, a few steps")
    parser.add_argument("--out", default="reports/perf", help="folder for NAME.json and NAME.md")
    parser.add_argument("--name", default="perf", help="file name stem of the outputs")
    parser.add_argument("--profile", action="append", default=[], metavar="SIZE:MODEL", help="also write torch.profiler's table of one step")
    parser.add_argument("--matmul-n", type=int, default=2048, help="matrix size of the matmul peak")
    parser.add_argument("--batch", type=int, help="batch size at every size (default per size: minimal 32, 64 8, kitti 4)")
    parser.add_argument("--threads", type=int, help="torch threads (default: torch's, all cores)")
    parser.add_argument("--child", help=argparse.SUPPRESS)
    parser.add_argument("--child-all", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--result", help=argparse.SUPPRESS)
    parser.add_argument("--size", help=argparse.SUPPRESS)
    parser.add_argument("--model", help=argparse.SUPPRESS)
    argv = list(sys.argv[1:] if argv is None else argv)
    rest = argv[argv.index("--") + 1 :] if "--" in argv else []
    args = parser.parse_args(argv[: argv.index("--")] if "--" in argv else argv)
    args.sizes = [s for s in args.sizes.split(",") if s]
    args.models = [m for m in args.models.split(",") if m]
    args.sections = [s for s in args.sections.split(",") if s]
    for value, known, flag in ((args.sizes, SIZES, "--sizes"), (args.models, MODELS, "--models"), (args.sections, SECTIONS, "--sections")):
        unknown = [v for v in value if v not in known]
        if unknown:
            parser.error(f"{flag}: unknown {', '.join(unknown)}; use {', '.join(known)}")
    args.num_gu, args.seq_lens, args.harness_overrides = [1, 2, 4, 8], [10, 20, 40], rest
    if args.quick:
        if "--sizes" not in " ".join(argv):
            args.sizes = ["minimal"]
        if "--models" not in " ".join(argv):
            args.models = ["prednet"]
        if "--sections" not in " ".join(argv):
            args.sections = ["steps", "num_gu", "seq_len", "memory", "generation"]
        args.warmup = 1 if args.warmup is None else args.warmup
        args.repeats = 2 if args.repeats is None else args.repeats
        args.matmul_n = min(args.matmul_n, 512)
        args.batch = args.batch or 4
        args.threads = args.threads or 1  # on a busy machine 2 threads make tiny steps erratic
        args.num_gu, args.seq_lens = [1, 2], [5, 10]
    return args, rest


def main(argv: list[str] | None = None) -> dict | None:
    args, rest = parse(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.child:  # internal: one measurement in this process, written to --result
        result = child_step(args) if args.child == "step" else child_harness(args, rest)
        Path(args.result).write_text(json.dumps(result))
        return None

    started = time.time()
    report = {
        "meta": {
            "started": time.strftime("%Y-%m-%d %H:%M:%S %z", time.localtime(started)),
            "command": "python -m bench.perf " + " ".join(sys.argv[1:] if argv is None else argv),
            "cores": os.cpu_count(),
            "cpu": cpu_name(),
            "torch": torch.__version__,
            "torch_threads": torch.get_num_threads(),
            "python": platform.python_version(),
            "platform": platform.platform(),
            "load_start": load(),
            "loadavg_start": list(os.getloadavg()),
            "sizes": {name: size_of(args, name) for name in args.sizes},
        },
        "matmul_peak": [],
        "sections_s": {},
    }
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    runners = {
        "steps": section_steps, "num_gu": section_num_gu, "seq_len": section_seq_len, "memory": section_memory,
        "generation": section_generation, "harness": section_harness, "sweep": section_sweep,
    }  # fmt: skip
    for section in SECTIONS:  # in this order: memory reuses the steps' subprocess rows
        if section in args.sections:
            log(f"{section} (load {load():.2f})")
            start = time.perf_counter()
            try:
                runners[section](args, report)
            except Exception as error:  # one broken section must not lose the others
                log(f"  {section} failed: {error}")
                report.setdefault("errors", {})[section] = f"{type(error).__name__}: {error}"[-3000:]
            report["sections_s"][section] = time.perf_counter() - start
    report["matmul_peak"].append({**matmul_peak(args.matmul_n), "before": "end"})
    for spec in args.profile:
        profile(args, spec, out_dir)
    best_peak = max(peak["gflop_per_s"] for peak in report["matmul_peak"])
    for row in report.get("train_step", []):
        row["best_peak_fraction"] = row["gflop_per_s"] / best_peak
    report["meta"].update({"load_end": load(), "loadavg_end": list(os.getloadavg()), "duration_s": time.time() - started})
    report["targets"] = evaluate_targets(report)
    text = markdown(report)
    (out_dir / f"{args.name}.json").write_text(json.dumps(report, indent=1))
    (out_dir / f"{args.name}.md").write_text(text + "\n")
    print(text)
    log(f"wrote {out_dir / (args.name + '.json')} and {out_dir / (args.name + '.md')}")
    return report


if __name__ == "__main__":
    main()
