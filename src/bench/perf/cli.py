"""The command line of `python -m bench.perf` (see the package's docstring)."""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import torch

import bench.perf
from bench.perf import harness, port, sections
from bench.perf.children import child_step
from bench.perf.render import evaluate_targets, markdown
from bench.config.trainer_args import bf16_support, cpuinfo
from bench.perf.workloads import DEFAULT_MODELS, MODELS, PRECISIONS, SIZES, load, log

RUNNERS = {  # in this order: memory reuses the steps' subprocess rows
    "port": port.section_port, "steps": sections.section_steps, "num_gu": sections.section_num_gu, "seq_len": sections.section_seq_len,
    "memory": sections.section_memory, "generation": sections.section_generation,
    "harness": harness.section_harness, "sweep": harness.section_sweep, "concurrency": harness.section_concurrency,
}  # fmt: skip


def parse(argv: list[str] | None) -> tuple[argparse.Namespace, list[str]]:
    parser = argparse.ArgumentParser(prog="python -m bench.perf", description=bench.perf.__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", default=",".join(SIZES), help=f"comma-separated, of {', '.join(SIZES)}")
    parser.add_argument("--models", default=",".join(DEFAULT_MODELS), help=f"comma-separated, of {', '.join(MODELS)}")
    parser.add_argument("--precisions", default=",".join(PRECISIONS), help=f"comma-separated, of {', '.join(PRECISIONS)}")
    parser.add_argument("--repeats", type=int, help="timed steps per measurement (default per size: port and harness 10, 64 5, kitti 2)")
    parser.add_argument("--warmup", type=int, help="warm-up steps, the first FLOP-counted (default per size: 3, 3, 2, 1)")
    parser.add_argument("--sections", default=",".join(RUNNERS), help=f"comma-separated, of {', '.join(RUNNERS)}")
    parser.add_argument("--quick", action="store_true", help="a tiny run that proves it works: port size, one model, a few steps")
    parser.add_argument("--out", default="reports/perf", help="folder for NAME.json and NAME.md")
    parser.add_argument("--name", default="perf", help="file name stem of the outputs")
    parser.add_argument("--profile", action="append", default=[], metavar="SIZE:MODEL[:PRECISION]", help="also write torch.profiler's table of one step")
    parser.add_argument("--matmul-n", type=int, default=2048, help="matrix size of the matmul peak")
    parser.add_argument("--matmul-samples", type=int, default=3, help="matmul products in each gap between timed steps (workloads.Peak)")
    parser.add_argument("--batch", type=int, help="batch size at every size (default per size: 32, 32, 8, 4)")
    parser.add_argument("--threads", type=int, help="torch threads (default: torch's, all cores)")
    parser.add_argument("--port", metavar="DIR", help="a checkout of zcrwind/PredNet_pytorch (the CPU patches of docs/performance.md): time it against PredNet, steps in turn")
    parser.add_argument("--concurrency", default="1,2,4", help="counts of runs started together (concurrency section)")
    parser.add_argument("--concurrency-fixed", action="store_true", help="also time each count with every run at torch's default threads (no sharing)")
    parser.add_argument("--child", help=argparse.SUPPRESS)
    parser.add_argument("--child-all", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--result", help=argparse.SUPPRESS)
    parser.add_argument("--size", help=argparse.SUPPRESS)
    parser.add_argument("--model", help=argparse.SUPPRESS)
    argv = list(sys.argv[1:] if argv is None else argv)
    rest = argv[argv.index("--") + 1 :] if "--" in argv else []
    args = parser.parse_args(argv[: argv.index("--")] if "--" in argv else argv)
    for flag, known in (("sizes", SIZES), ("models", MODELS), ("precisions", PRECISIONS), ("sections", RUNNERS)):
        values = [v for v in getattr(args, flag).split(",") if v]
        unknown = [v for v in values if v not in known]
        if unknown:
            parser.error(f"--{flag}: unknown {', '.join(unknown)}; use {', '.join(known)}")
        setattr(args, flag, values)
    args.num_gu, args.seq_lens, args.harness_overrides = [1, 2, 4, 8], [10, 20, 40], rest
    args.concurrency, args.concurrency_overrides = [int(count) for count in args.concurrency.split(",")], []
    if args.quick:
        given = " ".join(argv)
        args.sizes = args.sizes if "--sizes" in given else ["port"]
        args.models = args.models if "--models" in given else ["prednet"]
        args.sections = args.sections if "--sections" in given else ["steps", "num_gu", "seq_len", "memory", "generation"]
        args.warmup = 1 if args.warmup is None else args.warmup
        args.repeats = 2 if args.repeats is None else args.repeats
        args.matmul_n, args.matmul_samples = min(args.matmul_n, 512), min(args.matmul_samples, 3)
        args.batch = args.batch or 4
        args.threads = args.threads or 1  # on a busy machine 2 threads make tiny steps erratic
        args.num_gu, args.seq_lens = [1, 2], [5, 10]
        args.concurrency = args.concurrency if "--concurrency " in given or "--concurrency=" in given else [2]
        args.concurrency_overrides = ["trainer.max_steps=4", "data.num_sequences={train: 128, val: 32, test: 32}"]
    return args, rest


def main(argv: list[str] | None = None) -> dict | None:
    args, rest = parse(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.child:  # internal: one measurement in this process, written to --result
        result = child_step(args) if args.child == "step" else harness.child_harness(args, rest)
        Path(args.result).write_text(json.dumps(result))
        return None

    started = time.time()
    command = " ".join(sys.argv[1:] if argv is None else argv)
    for path, name in ((args.port, "PORT_DIR"), (args.out, "OUT_DIR")):  # a committed report holds no local path
        if path:
            command = command.replace(path, name)
    report = {
        "meta": {
            "started": time.strftime("%Y-%m-%d %H:%M:%S %z", time.localtime(started)),
            "command": "python -m bench.perf " + command,
            "cores": os.cpu_count(), "cpu": cpuinfo("model name") or platform.processor() or "unknown CPU", "bf16": bf16_support(),
            "torch": torch.__version__, "torch_threads": torch.get_num_threads(),
            "python": platform.python_version(), "platform": platform.platform(),
            "load_start": load(), "loadavg_start": list(os.getloadavg()),
            "sizes": {name: SIZES[name] for name in args.sizes}, "batch": args.batch,
        },
        "matmul_peak": [],
        "sections_s": {},
    }  # fmt: skip
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    for section, runner in RUNNERS.items():
        if section in args.sections:
            log(f"{section} (load {load():.2f})")
            start = time.perf_counter()
            try:
                runner(args, report)
            except Exception as error:  # one broken section must not lose the others
                log(f"  {section} failed: {error}")
                report.setdefault("errors", {})[section] = f"{type(error).__name__}: {error}"[-3000:]
            report["sections_s"][section] = time.perf_counter() - start
    for spec in args.profile:
        sections.profile(args, spec, out_dir)
    report["meta"].update({"load_end": load(), "loadavg_end": list(os.getloadavg()), "duration_s": time.time() - started})
    report["targets"] = evaluate_targets(report)
    text = markdown(report)
    (out_dir / f"{args.name}.json").write_text(json.dumps(report, indent=1))
    (out_dir / f"{args.name}.md").write_text(text + "\n")
    print(text)
    log(f"wrote {out_dir / (args.name + '.json')} and {out_dir / (args.name + '.md')}")
    return report
