"""Measurements in a process of their own: a training step (which also gives its peak RSS) and
an instrumented `python -m bench` run (harness.py), each started as `python -m bench.perf --child`."""

from __future__ import annotations

import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

from bench.perf.workloads import time_training


def rss_gb(kilobytes: int) -> float:
    return kilobytes * 1024 / 1e9  # ru_maxrss is in KiB on Linux


def vm_hwm_gb() -> float:
    """This process's peak RSS (VmHWM): unlike ru_maxrss it starts afresh at exec."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return rss_gb(int(line.split()[1]))
    return rss_gb(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)


def step_options(model: str, size: str, precision: str, warmup: int, repeats: int, args) -> list[str]:
    """The command-line options of a `--child step` run."""
    options = ["--size", size, "--model", model, "--precisions", precision, "--warmup", str(warmup), "--repeats", str(repeats)]
    options += ["--matmul-n", str(args.matmul_n), "--matmul-samples", str(args.matmul_samples)]
    return options + (["--batch", str(args.batch)] if args.batch else [])


def child_step(args) -> dict:
    [precision] = args.precisions
    result = time_training(args.model, args.size, args.warmup, args.repeats, precision, batch=args.batch, peak_n=args.matmul_n, peak_samples=args.matmul_samples)
    return result | {"rss_self_gb": vm_hwm_gb()}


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
