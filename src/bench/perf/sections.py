"""The sections of `python -m bench.perf` that time training steps and world generation. Each adds
its rows to `report`; harness.py has the two that run `python -m bench` itself."""

from __future__ import annotations

import contextlib
import io
import os
import tempfile
import time
from pathlib import Path

import torch
from hydra.utils import instantiate

from bench.perf.children import run_child, step_options
from bench.perf.workloads import SIZES, build, compose_config, load, log, make_batch, size_config, time_training, train_step

SUBPROCESS_SIZES = ("kitti",)  # measured in a subprocess each, which also gives the peak RSS


def counts(args, size: str) -> tuple[int, int]:
    """(warm-up, timed) steps at a size: --warmup / --repeats, else the size's own."""
    warmup = args.warmup if args.warmup is not None else SIZES[size]["warmup"]
    return warmup, args.repeats if args.repeats is not None else SIZES[size]["repeats"]


def peak_options(args) -> dict:
    return {"peak_n": args.matmul_n, "peak_samples": args.matmul_samples}


def add_peak(report: dict, row: dict, setting: str = "") -> None:
    """The row's matmul peak into the report's table of peaks."""
    report["matmul_peak"].append({**row["matmul_peak"], "with": f"{row['model']} at {row['size']}, {row['precision']} {setting}".strip()})


def section_steps(args, report: dict) -> None:
    """Every model at every size, in each precision side by side (one model's precisions back to back)."""
    rows = report.setdefault("train_step", [])
    for size in args.sizes:
        warmup, repeats = counts(args, size)
        in_child = size in SUBPROCESS_SIZES or args.child_all
        for name in args.models:
            for precision in args.precisions:
                where = " in a subprocess" if in_child else ""
                log(f"  step: {name} at {size}, {precision} ({warmup} warm-up + {repeats} timed){where}")
                if in_child:
                    row = run_child("step", step_options(name, size, precision, warmup, repeats, args), timeout=3600)
                else:
                    row = time_training(name, size, warmup, repeats, precision, batch=args.batch, **peak_options(args))
                rows.append(row)
                add_peak(report, row)
                log(f"    {row['step_s']:.4g} s/step, {row['seq_per_s']:.4g} seq/s, {row['gflop_per_s']:.3g} GFLOP/s ({row['peak_fraction']:.0%} of peak)")


def section_scaling(args, report: dict, key: str, model: str, setting: str, values: list[int]) -> None:
    """Step time of `model` at the harness default size against one setting (num_gu or seq_len),
    each value relative to the first, with its GFLOP/s as a share of the fp32 matmul peak."""
    warmup, repeats = counts(args, "harness")
    rows = report.setdefault(key, [])
    for value in values:
        if setting == "seq_len":
            row = time_training(model, "harness", warmup, repeats, batch=args.batch, seq_len=value, **peak_options(args))
        else:
            row = time_training(model, "harness", warmup, repeats, settings=(f"model.{setting}={value}",), batch=args.batch, **peak_options(args))
        row[setting] = value
        rows.append(row)
        add_peak(report, row, f"{setting}={value}")
        log(f"  {model} {setting}={value}: {row['step_s']:.4g} s/step, {row['gflop_per_step']:.3g} GFLOP/step, {row['peak_fraction']:.0%} of peak")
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
    size = "port" if args.quick else "kitti"
    rows = [row for row in report["train_step"] if row["size"] == size and "rss_self_gb" in row]
    if not rows:  # the step section did not run this size in a subprocess: run PredNet alone
        log(f"  memory: prednet at {size} in a subprocess")
        rows = [run_child("step", step_options("prednet", size, "32-true", 1, 1, args), timeout=3600)]
    report["memory"] = [
        {key: row[key] for key in ("model", "size", "precision", "batch", "seq_len", "rss_children_gb", "rss_self_gb")} for row in rows
    ]
    for row in report["memory"]:
        log(f"  memory: {row['model']} at {row['size']}, {row['precision']}: peak RSS {row['rss_children_gb']:.3g} GB")


def section_generation(args, report: dict) -> None:
    """Frames/s of each simulated world's generator (counterfactual probes included), 1 worker and
    all cores, at the world's own config with fewer episodes."""
    # 16 episodes of the world's default length: long enough that the worker pool's start is a small part.
    episodes = "{train:8,val:4,test:4}" if not args.quick else "{train:1,val:1,test:1}"
    rows = report.setdefault("generation", [])
    for world in ("linetracer", "push"):
        quick = ["data.episode_length=20"] if args.quick else []
        cfg = compose_config((f"data={world}", f"data.episodes={episodes}", "data.batch_size=1", *quick))  # batches cost nothing here
        for workers in sorted({1, os.cpu_count() or 1}) if not args.quick else [1]:
            with tempfile.TemporaryDirectory(prefix="bench-perf-cache-") as cache_dir:
                datamodule = instantiate(cfg.data, cache_dir=cache_dir, workers=workers, seed=0)
                load_start, start = load(), time.perf_counter()
                with contextlib.redirect_stderr(io.StringIO()):  # the generator's progress bars
                    datamodule.setup()
                seconds = time.perf_counter() - start
            count = sum(cfg.data.episodes.values())
            frames, probes = count * cfg.data.episode_length, count * datamodule.windows_per_episode
            rows.append(
                {"world": world, "frame": f"{datamodule.channels}x{datamodule.height}x{datamodule.width}", "workers": workers,
                 "episodes": count, "episode_length": cfg.data.episode_length, "frames": frames, "cf_probes": probes,
                 "seconds": seconds, "frames_per_s": frames / seconds, "load_start": load_start, "load_end": load()}
            )  # fmt: skip
            log(f"  {world} workers={workers}: {frames / seconds:.4g} frames/s")


def profile(args, spec: str, out_dir: Path) -> Path:
    """torch.profiler's table of one training step (after warm-up) of SIZE:MODEL[:PRECISION]."""
    from torch.profiler import ProfilerActivity
    from torch.profiler import profile as torch_profile

    size, name, precision = (spec.split(":") + ["32-true"])[:3]
    cfg = size_config(name, size, batch=args.batch)
    torch.manual_seed(0)
    model, optimizer = build(cfg)
    frames, actions = make_batch(cfg, model)
    for _ in range(3):
        train_step(model, optimizer, frames, actions, precision)
    with torch_profile(activities=[ProfilerActivity.CPU], record_shapes=False) as prof:
        train_step(model, optimizer, frames, actions, precision)
    table = prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=40)
    path = out_dir / f"profile_{size}_{name}_{precision}.txt"
    path.write_text(f"torch.profiler, one training step of {name} at {size} ({SIZES[size]['about']}), {precision}, load {load():.2f}\n{table}\n")
    log(f"  profile written to {path}")
    return path
