"""What bench.perf times: each model composed from conf/ at a named size, one training step of it
(the harness's objective and optimizer, in fp32 or Lightning's bf16-mixed), and the matmul peak
that the steps' GFLOP/s are read against."""

from __future__ import annotations

import contextlib
import functools
import math
import os
import statistics
import sys
import time

import torch
import torch.nn.functional as F
from hydra.utils import instantiate
from omegaconf import DictConfig

from bench.config import paths
from bench.run.task import objective

MODELS = ("prednet", "afa", "concat", "convlstm", "convlstm_concat", "predrnn", "predrnn_action", "simvp", "simvp_action")  # copy-last has nothing to train
DEFAULT_MODELS = ("prednet", "afa", "concat", "convlstm")  # convlstm_concat costs what convlstm does
PRECISIONS = ("32-true", "bf16-mixed")  # lightning.Trainer(precision=...)

# Each size is `python -m bench model=NAME data=minimal` with these overrides: `data` for every
# model, `prednet` for the PredNet family (prednet, afa, concat; the loss on layer 0, L_0, at
# every depth), `convlstm` for the ConvLSTMs, whose hidden sizes are PredNet's R stack sizes,
# `predrnn` and `simvp` for those backbones (blind and action-conditioned alike), at widths that
# grow with the frame as the others' do.
SIZES = {
    "port": {
        "about": "the port's minimal config (zcrwind/PredNet_pytorch, for side-by-side ratios): 1x8x12, stacks 1/16, R 16/16, batch 32, T 10",
        "data": [], "prednet": ["model.r_stack_sizes=[16,16]"], "convlstm": ["model.hidden_sizes=[16,16]"], "predrnn": [], "simvp": [],
        "warmup": 3, "repeats": 10,
    },
    "harness": {
        "about": "the harness default: data=minimal and each model's conf/model/ as it is (prednet R 24/24, afa 2 x 16/16, convlstm 28/28, "
        "predrnn 4 x 8, simvp hid_S 8, hid_T 30)",
        "data": [], "prednet": [], "convlstm": [], "predrnn": [], "simvp": [],
        "warmup": 3, "repeats": 10,
    },
    "64": {
        "about": "a 64 x 64 grey world with 3 layers: stacks 1/16/32, R 16/16/32, batch 8 (predrnn 4 x 16, simvp N_S 4, hid_S 16, hid_T 64)",
        "data": ["data.height=64", "data.width=64", "data.batch_size=8"],
        "prednet": ["model.stack_sizes=[1,16,32]", "model.r_stack_sizes=[16,16,32]", "model.layer_loss_weights=[1,0,0]"],
        "convlstm": ["model.hidden_sizes=[16,16,32]"],
        "predrnn": ["model.hidden_sizes=[16,16,16,16]"], "simvp": ["model.N_S=4", "model.hid_S=16", "model.hid_T=64"],
        "warmup": 2, "repeats": 5,
    },
    "kitti": {
        "about": "Lotter et al.'s KITTI configuration: 3x128x160, stacks and R 3/48/96/192, batch 4 (predrnn 4 x 64, simvp N_S 4, hid_S 32, hid_T 256)",
        "data": ["data.height=128", "data.width=160", "data.batch_size=4"],
        "prednet": ["model.stack_sizes=[3,48,96,192]", "model.r_stack_sizes=[3,48,96,192]", "model.layer_loss_weights=[1,0,0,0]"],
        "convlstm": ["model.channels=3", "model.hidden_sizes=[3,48,96,192]"],
        "predrnn": ["model.channels=3", "model.hidden_sizes=[64,64,64,64]"], "simvp": ["model.channels=3", "model.N_S=4", "model.hid_S=32", "model.hid_T=256"],
        "warmup": 1, "repeats": 2,
    },
}  # fmt: skip
FAMILY_KEYS = (("stack_sizes", "prednet"), ("decouple_beta", "predrnn"), ("hid_S", "simvp"), ("hidden_sizes", "convlstm"))  # a key only that family has, first match
ACTION_DIM = 2  # the minimal world's two actions


def load() -> float:
    return os.getloadavg()[0]


def log(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


def median(values: list[float]) -> float:
    return float(statistics.median(values))


@functools.cache
def compose_config(overrides: tuple[str, ...]) -> DictConfig:
    return paths.compose_config(list(overrides))


def size_config(name: str, size: str, settings: tuple[str, ...] = (), batch: int | None = None) -> DictConfig:
    """The composed config of `model=NAME` at SIZES[size], with `settings` (e.g. model.num_gu=4) last."""
    spec = SIZES[size]
    base = (f"model={name}", "data=minimal", *spec["data"], *([f"data.batch_size={batch}"] if batch else []))
    model = compose_config(base).model
    family = next((family for key, family in FAMILY_KEYS if key in model), None)
    return compose_config((*base, *(spec[family] if family else []), *settings))


def build(cfg: DictConfig) -> tuple[torch.nn.Module, torch.optim.Optimizer]:
    model = instantiate(cfg.model, action_dim=ACTION_DIM)
    return model, instantiate(cfg.optim)(model.parameters())


def make_batch(cfg: DictConfig, model, seq_len: int | None = None, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Frames in [0, 1] and one-hot actions at the config's shapes; the content does not change the cost."""
    generator = torch.Generator().manual_seed(seed)
    steps, batch = seq_len or cfg.data.seq_len, cfg.data.batch_size
    frames = torch.rand(batch, steps, model.channels, cfg.data.height, cfg.data.width, generator=generator)
    actions = F.one_hot(torch.randint(ACTION_DIM, (batch, steps), generator=generator), ACTION_DIM).float()
    return frames, actions


def precision_context(precision: str):
    """The forward's context under lightning.Trainer(precision=...): autocast for bf16-mixed."""
    if precision == "32-true":
        return contextlib.nullcontext()
    from lightning.pytorch.plugins.precision import MixedPrecision

    return MixedPrecision(precision, "cpu").forward_context()


def train_step(model, optimizer, frames, actions, precision: str = "32-true") -> None:
    """As Lightning's automatic optimization does it: zero_grad, forward in the precision's
    context, backward and step outside it."""
    optimizer.zero_grad(set_to_none=True)
    with precision_context(precision):
        loss, _ = objective(model, frames, actions)
    loss.backward()
    optimizer.step()


def conv_backward_flop(grad_out_shape, x_shape, w_shape, bias, stride, padding, dilation, transposed, output_padding, groups, output_mask, out_shape, **kwargs) -> int:
    """FLOPs of a convolution's backward, counting groups: torch's formula ignores them and counts a
    depthwise convolution's gradients as a dense one's (30 channels: 10x the step's true count, and
    SimVP's step at 220% of the matmul peak). Each gradient costs what the forward does, 2 x batch x
    the positions the kernel visits (the output's; a transposed convolution's input's) x the
    weight's elements, which already divide by the groups."""
    positions = math.prod((x_shape if transposed else grad_out_shape)[2:])
    forward = 2 * grad_out_shape[0] * positions * math.prod(w_shape)
    return forward * (int(output_mask[0]) + int(output_mask[1]))


def flop_counter():
    """torch's FlopCounterMode, with convolutions' gradients counted per group (conv_backward_flop)."""
    from torch.utils.flop_counter import FlopCounterMode

    return FlopCounterMode(display=False, custom_mapping={torch.ops.aten.convolution_backward: conv_backward_flop})


def count_flops(model, optimizer, frames, actions, precision: str) -> int:
    """FLOPs of one training step (forward + backward; the optimizer does no matmul/conv)."""
    counter = flop_counter()
    with counter:
        train_step(model, optimizer, frames, actions, precision)
    return counter.get_total_flops()


def time_training(name: str, size: str, warmup: int, repeats: int, precision: str = "32-true", settings: tuple[str, ...] = (),
                  batch: int | None = None, seq_len: int | None = None, seed: int = 0, *, peak_n: int, peak_samples: int) -> dict:  # fmt: skip
    """Median wall and CPU seconds of a training step, after `warmup` steps (the first FLOP-counted),
    and its GFLOP/s as a share of the matmul peak measured at the same moments (Peak)."""
    cfg = size_config(name, size, settings, batch)
    torch.manual_seed(seed)
    model, optimizer = build(cfg)
    frames, actions = make_batch(cfg, model, seq_len, seed)
    load_start = load()
    peak = Peak(peak_n, peak_samples, PEAK_DTYPE[precision])
    for index in range(warmup):
        warm = time.perf_counter()
        if index == 0:
            flops = count_flops(model, optimizer, frames, actions, precision)
        else:
            train_step(model, optimizer, frames, actions, precision)
    between = time.perf_counter() - warm > 10 * peak.product_s  # else the products would cool the caches of every step
    peak.gap()
    walls, cpus = [], []
    for index in range(repeats):
        wall, cpu = time.perf_counter(), time.process_time()
        train_step(model, optimizer, frames, actions, precision)
        walls.append(time.perf_counter() - wall)
        cpus.append(time.process_time() - cpu)
        if between or index == repeats - 1:
            peak.gap()
    step = median(walls)
    gflops = [flops / 1e9 / wall for wall in walls]
    return {
        "model": name, "size": size, "precision": precision, "settings": list(settings),
        "batch": frames.shape[0], "seq_len": frames.shape[1], "frame": "x".join(map(str, frames.shape[2:])),
        "params": sum(p.numel() for p in model.parameters()),
        "warmup": warmup, "repeats": repeats,
        "step_s": step, "step_min_s": min(walls), "steps_s": walls,
        "cpu_s": median(cpus), "cpu_per_wall": median(cpus) / step,
        "seq_per_s": frames.shape[0] / step,
        "gflop_per_step": flops / 1e9, "gflop_per_s": flops / 1e9 / step,
        "matmul_peak": peak.summary(between), "peak_fraction": median(peak.fractions(gflops, between)),
        "load_start": load_start, "load_end": load(),
    }  # fmt: skip


class Peak:
    """The matmul peak at the moments a workload runs: `samples` torch.mm products of n^3 in each
    gap between its timed steps (a step long next to a product), or before and after the whole
    timed block (a short one). A step's share of the peak is taken against the median of the gaps
    on either side of it, so a moment when the whole machine runs slower slows both alike. One
    peak taken before a workload could not see such a moment: on this project's shared machines
    whole stretches of seconds ran at half speed (an earlier report had a "126% of peak" row)."""

    def __init__(self, n: int, samples: int, dtype: str):
        generator = torch.Generator().manual_seed(0)
        self.a = torch.randn(n, n, generator=generator).to(getattr(torch, dtype))
        self.b = torch.randn(n, n, generator=generator).to(self.a.dtype)
        self.out = torch.empty(n, n, dtype=self.a.dtype)
        self.n, self.samples, self.dtype, self.gaps = n, samples, dtype, []
        self.product()  # warm-up
        self.product_s = 2 * n**3 / self.product() / 1e9

    def product(self) -> float:
        """GFLOP/s of one product."""
        start = time.perf_counter()
        torch.mm(self.a, self.b, out=self.out)
        return 2 * self.n**3 / (time.perf_counter() - start) / 1e9

    def gap(self) -> None:
        self.gaps.append([self.product() for _ in range(self.samples)])

    def fractions(self, gflops: list[float], between: bool) -> list[float]:
        """Each step's GFLOP/s over the median of the gaps next to it."""
        around = [self.gaps[i] + self.gaps[i + 1] for i in range(len(gflops))] if between else [self.gaps[0] + self.gaps[-1]] * len(gflops)
        return [rate / median(rates) for rate, rates in zip(gflops, around)]

    def summary(self, between: bool) -> dict:
        rates = [rate for gap in self.gaps for rate in gap]
        quartiles = statistics.quantiles(rates, n=4) if len(rates) > 1 else rates * 3
        return {
            "n": self.n, "dtype": self.dtype, "samples": len(rates), "per_gap": self.samples, "between_steps": between,
            "gflop_per_s": median(rates), "min": min(rates), "max": max(rates), "q1": quartiles[0], "q3": quartiles[2], "load": load(),
        }  # fmt: skip


PEAK_DTYPE = {"32-true": "float32", "bf16-mixed": "bfloat16"}  # what a precision's convolutions run in


