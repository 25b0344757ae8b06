"""Where the wall time of a `python -m bench` run goes (an instrumented run in a child process),
what a 4-job joblib sweep costs with one and with two jobs at a time, and what runs started
together on one machine keep of the throughput of the same runs one after the other."""

from __future__ import annotations

import functools
import os
import subprocess
import sys
import tempfile
import time
from collections import defaultdict

import torch

from bench.perf.children import run_child
from bench.perf.workloads import compose_config, load, log

# A short default run for the harness-overhead row and the sweep row.
HARNESS_OVERRIDES = ["model=afa", "data=minimal", "trainer.max_epochs=1", "trainer.enable_progress_bar=false"]
SWEEP_OVERRIDES = [
    "model=afa", "seed=0,1,2,3", "threads=1", "force=true", "trainer.max_epochs=2", "trainer.enable_progress_bar=false",
]  # fmt: skip: default data and a quarter of the default epochs: jobs of about 40 s each on one core.
# Each parallel worker pays its imports (about 7 s) and the sweep's parent its start and report
# (about 12 s) whatever the job length; with 20 s jobs that alone held the speed-up to 1.5x.


# The runs of the concurrency section: the default run, cut to 64 steps (one epoch at 32 a batch).
CONCURRENT_OVERRIDES = ["model=afa", "trainer.max_steps=64", "trainer.enable_progress_bar=false"]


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

    import bench.run.app
    import bench.run.fitting
    import bench.tracking.provenance
    import bench.tracking.store
    import data.datamodule
    from bench.run.task import PredictionTask

    imports = time.perf_counter() - started
    db_start = time.perf_counter()
    bench.tracking.store.ensure_experiment("sqlite:///mlflow.db", "bench")  # a first run would also migrate a new database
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
    ledger.wrap(bench.run.fitting, "flops_per_frame", "test")
    ledger.wrap(bench.run.fitting, "log_artifacts", "artifacts")
    ledger.wrap(bench.tracking.provenance, "git_state", "git")
    ledger.wrap(bench.tracking.provenance, "code_version", "git")

    sys.argv = ["bench", *overrides]
    main_start = time.perf_counter()
    ledger.mark = main_start
    try:
        bench.run.app.main()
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
    full = int(compose_config(()).trainer.max_epochs)  # the default run's epochs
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
            setup = "from bench.tracking.store import ensure_experiment; ensure_experiment('sqlite:///mlflow.db', 'bench')"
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


def runs_wall(count: int, together: bool, overrides: list[str]) -> tuple[float, int]:
    """(wall seconds, runs that finished) of `count` runs (seeds 0..count-1, each in a folder and
    database of its own), started all at once or one after the other."""
    with tempfile.TemporaryDirectory(prefix="bench-perf-concurrent-") as folder:
        commands = [[sys.executable, "-m", "bench", *overrides, f"seed={seed}"] for seed in range(count)]
        folders = [f"{folder}/{seed}" for seed in range(count)]
        for path in folders:
            os.mkdir(path)
        start, finished = time.perf_counter(), 0
        if together:
            processes = [subprocess.Popen(command, cwd=path, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True) for command, path in zip(commands, folders)]
            finished = sum(process.communicate(timeout=3600)[0].count("results: model=") for process in processes)
        else:
            for command, path in zip(commands, folders):
                finished += subprocess.run(command, cwd=path, capture_output=True, text=True, timeout=3600).stdout.count("results: model=")
        return time.perf_counter() - start, finished


def section_concurrency(args, report: dict) -> None:
    """1, 2 and 4 default runs (64 steps) started together against the same runs in sequence: the
    share of the sequence's throughput they keep (bench.run.cores splits torch's threads among them).
    --concurrency-fixed adds each count started together with threads=<torch's default> per run,
    as before runs shared the cores: every run spins a thread on every core."""
    rows = report.setdefault("concurrency", [])
    modes = [("shared", [])] + ([(f"threads={torch.get_num_threads()}", [f"threads={torch.get_num_threads()}"])] if args.concurrency_fixed else [])
    for count in args.concurrency:
        for mode, extra in modes:
            overrides = list({o.split("=")[0]: o for o in [*CONCURRENT_OVERRIDES, *args.concurrency_overrides, *extra]}.values())  # later keys win
            load_start = load()
            if not extra:  # a run alone takes torch's default in either mode: one sequence serves both
                sequence_s, sequence_done = runs_wall(count, False, overrides)
            together_s, together_done = runs_wall(count, True, overrides)
            row = {"runs": count, "threads": mode, "sequence_s": sequence_s, "together_s": together_s, "throughput": sequence_s / together_s,
                   "finished": sequence_done + together_done, "expected": 2 * count, "load_start": load_start, "load_end": load(), "overrides": overrides}  # fmt: skip
            rows.append(row)
            log(f"  {count} runs ({mode}): {sequence_s:.1f} s in sequence, {together_s:.1f} s together: {row['throughput']:.0%} of the throughput")
