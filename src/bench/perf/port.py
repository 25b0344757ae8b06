"""The port side by side: zcrwind/PredNet_pytorch's training step and bench's PredNet at the port's
config, alternating in this process, so that both see the same moments of a machine whose speed
wanders by 1.5x between minutes. The port is read from a folder given on the command line
(`--port DIR`, a checkout with the four CPU patches of docs/performance.md); none of its code is
part of this repository."""

from __future__ import annotations

import importlib.util
import time
from pathlib import Path

import torch

from bench.perf.workloads import build, log, make_batch, median, size_config, train_step


def port_step(folder: str, frames: torch.Tensor, r_stack_sizes: list[int]):
    """One training step of the port as its train.py runs it: the forward in "error" mode, L_0
    layer weights, time weights 0 then 1/(T-1), the errors summed, Adam at 1e-3, the initial
    states made once (its train.py makes them once an epoch)."""
    path = Path(folder) / "prednet.py"
    if not path.is_file():
        raise FileNotFoundError(f"--port {folder}: no prednet.py there; give a checkout of zcrwind/PredNet_pytorch")
    spec = importlib.util.spec_from_file_location("port_prednet", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    steps, channels = frames.shape[1:3]
    layers = len(r_stack_sizes)
    stack_sizes = (channels, *r_stack_sizes[1:])
    net = module.PredNet(stack_sizes, tuple(r_stack_sizes), (3,) * (layers - 1), (3,) * layers, (3,) * layers,
                         output_mode="error", data_format="channels_first", return_sequences=True)  # fmt: skip
    optimizer = torch.optim.Adam(net.parameters(), lr=1e-3)
    layer_weights = torch.tensor([1.0] + [0.0] * (layers - 1))
    time_weights = [0.0] + [1.0 / (steps - 1)] * (steps - 1)
    states = net.get_initial_states(frames.shape)

    def step() -> None:
        errors = net(frames, states)
        loss = sum((error * layer_weights).sum() * weight for error, weight in zip(errors, time_weights))
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()

    return step, sum(p.numel() for p in net.parameters())


def section_port(args, report: dict) -> None:
    """PredNet at the port's config against the port, fp32, step by step in turn."""
    if not args.port:
        log("  port: skipped (give --port DIR, a checkout of zcrwind/PredNet_pytorch, to time it side by side)")
        return
    cfg = size_config("prednet", "port", batch=args.batch)
    torch.manual_seed(0)
    model, optimizer = build(cfg)
    frames, actions = make_batch(cfg, model)
    port, port_params = port_step(args.port, frames, list(cfg.model.r_stack_sizes))

    def bench() -> None:
        train_step(model, optimizer, frames, actions)

    repeats = args.repeats or 30
    walls = {"port": [], "bench": []}
    for index in range(3 + repeats):  # 3 warm-up steps each
        for name, step in (("port", port), ("bench", bench)) if index % 2 else (("bench", bench), ("port", port)):
            start = time.perf_counter()
            step()
            if index >= 3:
                walls[name].append(time.perf_counter() - start)
    ratios = [p / b for p, b in zip(walls["port"], walls["bench"])]
    report["port"] = {
        "folder_name": Path(args.port).name, "repeats": repeats, "batch": frames.shape[0], "seq_len": frames.shape[1],
        "port_params": port_params, "bench_params": sum(p.numel() for p in model.parameters()),
        "port_step_s": median(walls["port"]), "bench_step_s": median(walls["bench"]), "ratio": median(ratios),
        "steps_s": walls,
    }  # fmt: skip
    row = report["port"]
    log(f"  port {row['port_step_s']:.4g} s/step, bench {row['bench_step_s']:.4g} s/step: {row['ratio']:.3g}x (median of {repeats} step pairs)")
