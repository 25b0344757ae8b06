"""PredRNN-V2 (Wang, Wu, Zhang, Gao, Wang, Yu & Long, "PredRNN: A Recurrent Neural Network for
Spatiotemporal Predictive Learning", TPAMI 2022), written from the paper's equations.

A stack of spatiotemporal LSTM (ST-LSTM) cells. Each cell l has a temporal memory C_l that flows
along time in its own layer, and all cells share one spatiotemporal memory M that zigzags: up
the stack within a step, then from the top cell to the bottom one at the next step.

    i, f, g   = σ(W_xi * x + W_hi * h + b), σ(... + 1), tanh(...)     (the C gates, forget bias +1)
    ΔC = i ⊙ g,   C_l^t = f ⊙ C_l^{t-1} + ΔC
    i', f', g' = σ(W'_xi * x + W_mi * M), σ(... + 1), tanh(...)      (the M gates)
    ΔM = i' ⊙ g',  M^t_l = f' ⊙ M^t_{l-1} + ΔM                       (M^t_{-1} = M^{t-1}_{L-1})
    o = σ(W_xo * x + W_ho * h + W_co * [C; M]),   h_l^t = o ⊙ tanh(W_1x1 * [C; M])
    x̂ = readout(h_{L-1}^t)

Memory decoupling: a 1x1 convolution shared by all layers (the adapter) maps ΔC and ΔM, each is
normalised over the map, and the loss adds `decouple_beta` times the mean |cos(ΔC, ΔM)| over
channels, layers and steps, so the two memories learn different things.

Reverse scheduled sampling (RSS): in training, each input frame of the context is the true one
with probability r_eta, rising from 0.5 to 1 (exponentially between iterations `sampling[0]` and
`sampling[1]`, time constant `sampling[2]`), and each input frame past the context (closed-loop
training, train.extrap_start) is the true one with probability eta, falling from 0.5 to 0
(linearly between the same iterations); otherwise the model's own previous prediction stands in.
With the harness's one-step objective every input is context, so training ends teacher-forced,
as it is evaluated. The iteration count is a buffer, so a resumed run continues the schedule.

`action="multiply"` is the authors' action-conditioned PredRNN-V2 for BAIR
(thuml/predrnn-pytorch, action_cond_predrnn_v2): a_{t-1} tiled to planes, encoded by two
convolutions, and in every cell a convolution of it multiplies the hidden state's convolution
before the gates: [i_h, f_h, g_h, o_h] = (W_h * h) ⊙ (W_a * a).

Time alignment as the harness's ConvLSTM: step t reads x_{t-1} (zeros at t = 0) and a_{t-1},
and outputs x̂_t.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from models import SettingError
from models.prednet import channels_last, frames_channels_last, satlu

ACTION_MODES = ("none", "multiply")


class STLSTMCell(nn.Module):
    """One spatiotemporal LSTM cell, with the action's multiplicative path when `action`."""

    def __init__(self, in_channels: int, hidden: int, kernel_size: int, action: bool, forget_bias: float = 1.0):
        super().__init__()
        pad = kernel_size // 2
        self.hidden, self.forget_bias = hidden, forget_bias
        bias = action  # the authors' v2 cell has no biases, their action cell has them
        self.conv_x = nn.Conv2d(in_channels, 7 * hidden, kernel_size, padding=pad, bias=bias)
        self.conv_h = nn.Conv2d(hidden, 4 * hidden, kernel_size, padding=pad, bias=bias)
        self.conv_m = nn.Conv2d(hidden, 3 * hidden, kernel_size, padding=pad, bias=bias)
        self.conv_o = nn.Conv2d(2 * hidden, hidden, kernel_size, padding=pad, bias=bias)
        self.conv_last = nn.Conv2d(2 * hidden, hidden, 1, bias=bias)
        self.conv_a = nn.Conv2d(hidden, 4 * hidden, kernel_size, padding=pad) if action else None

    def forward(self, x: Tensor, h: Tensor, c: Tensor, m: Tensor, a: Tensor | None) -> tuple[Tensor, ...]:
        i_x, f_x, g_x, i_xm, f_xm, g_xm, o_x = self.conv_x(x).chunk(7, dim=1)
        h_conv = self.conv_h(h)
        if self.conv_a is not None:
            h_conv = h_conv * self.conv_a(a)
        i_h, f_h, g_h, o_h = h_conv.chunk(4, dim=1)
        i_m, f_m, g_m = self.conv_m(m).chunk(3, dim=1)
        delta_c = torch.sigmoid(i_x + i_h) * torch.tanh(g_x + g_h)
        c = torch.sigmoid(f_x + f_h + self.forget_bias) * c + delta_c
        delta_m = torch.sigmoid(i_xm + i_m) * torch.tanh(g_xm + g_m)
        m = torch.sigmoid(f_xm + f_m + self.forget_bias) * m + delta_m
        memory = channels_last(torch.cat([c, m], dim=1))
        o = torch.sigmoid(o_x + o_h + self.conv_o(memory))
        return o * torch.tanh(self.conv_last(memory)), c, m, delta_c, delta_m


def sampling_probabilities(iteration: int, start: int, end: int, alpha: float) -> tuple[float, float]:
    """(r_eta, eta) of reverse scheduled sampling at `iteration` (the authors' run.py schedule)."""
    if iteration < start:
        return 0.5, 0.5
    if iteration < end:
        return 1.0 - 0.5 * math.exp(-(iteration - start) / alpha), 0.5 - 0.5 * (iteration - start) / (end - start)
    return 1.0, 0.0


class PredRNNv2(nn.Module):
    def __init__(
        self,
        channels: int = 1,
        hidden_sizes: list[int] = (8, 8, 8, 8),
        kernel_size: int = 5,
        action: str = "none",
        decouple_beta: float = 0.1,
        sampling: list[float] = (500, 1000, 50),
        forget_bias: float = 1.0,
        pixel_max: float = 1.0,
        action_dim: int = 0,
        height: int | None = None,
        width: int | None = None,
    ):
        super().__init__()
        hidden_sizes = list(hidden_sizes)
        if action not in ACTION_MODES:
            raise SettingError(f"action={action!r} is unknown: use one of {', '.join(ACTION_MODES)}")
        if not hidden_sizes or len(set(hidden_sizes)) != 1 or hidden_sizes[0] < 2:
            raise SettingError(
                f"hidden_sizes={hidden_sizes} is invalid: give one or more layers of one width of at least 2 (the memory M passes through every layer)"
            )
        start, end, alpha = sampling
        if not 0 <= start < end or alpha <= 0:
            raise SettingError(f"sampling={list(sampling)} is invalid: give [start, end, alpha] with 0 <= start < end and alpha > 0 (iterations)")
        if action == "multiply" and action_dim < 1:
            raise SettingError(f"action={action!r} needs a world with actions (action_dim={action_dim})")
        hidden = hidden_sizes[0]
        self.channels, self.hidden, self.kernel_size = channels, hidden, kernel_size
        self.decouple_beta, self.sampling, self.pixel_max = decouple_beta, (int(start), int(end), float(alpha)), pixel_max
        self.action_mode = action
        self.cells = nn.ModuleList(
            STLSTMCell(channels if layer == 0 else hidden, hidden, kernel_size, action == "multiply", forget_bias) for layer in range(len(hidden_sizes))
        )
        self.readout = nn.Conv2d(hidden, channels, 1, bias=False)
        self.adapter = nn.Conv2d(hidden, hidden, 1, bias=False)
        if action == "multiply":  # the authors' action_conv_input1/2, bias-free; stride 1 here (see deviations)
            pad = kernel_size // 2
            self.action_encoder = nn.Sequential(
                nn.Conv2d(action_dim, hidden // 2, kernel_size, padding=pad, bias=False),
                nn.Conv2d(hidden // 2, hidden, kernel_size, padding=pad, bias=False),
            )
        self.register_buffer("iteration", torch.zeros((), dtype=torch.long))  # training iterations, for the sampling schedule
        self.to(memory_format=torch.channels_last)

    def run(self, frames: Tensor, actions: Tensor, extrap_start: int | None = None, true_input: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Predictions [B, T, C, H, W] and the decoupling loss.

        Step t reads x_{t-1}, or x̂_{t-1} where the closed loop (t - 1 >= extrap_start) or, in
        training, the sampling mask `true_input` [B, T] (False: own prediction) says so.
        """
        batch, steps, _, height, width = frames.shape
        zeros = channels_last(frames.new_zeros(batch, self.hidden, height, width))
        h, c, m = [zeros] * len(self.cells), [zeros] * len(self.cells), zeros
        frames = frames_channels_last(frames)
        previous, action = torch.zeros_like(frames[:, 0]), actions.new_zeros(batch, actions.shape[-1])
        predictions, decouple = [], []
        for t in range(steps):
            if t > 0:
                previous, action = frames[:, t - 1], actions[:, t - 1]
                if t > 1 and true_input is not None:  # x̂_0 is not a frame: step 1 always reads x_0
                    previous = torch.where(true_input[:, t, None, None, None], previous, predictions[-1])
                elif extrap_start is not None and t - 1 >= extrap_start:
                    previous = predictions[-1]
            x, a = previous, self.encode_action(action, height, width)
            for layer, cell in enumerate(self.cells):
                h[layer], c[layer], m, delta_c, delta_m = cell(x, h[layer], c[layer], m, a)
                x = h[layer]
                if t > 0:
                    decouple.append(self.decoupling(delta_c, delta_m))
            predictions.append(satlu(self.readout(h[-1]).float(), self.pixel_max))  # the readout in fp32, as the others'
        decouple_loss = torch.stack(decouple).mean() if decouple else frames.new_zeros(())
        return torch.stack(predictions, dim=1).contiguous(), decouple_loss

    def encode_action(self, action: Tensor, height: int, width: int) -> Tensor | None:
        if self.action_mode == "none":
            return None
        return self.action_encoder(channels_last(action[:, :, None, None].expand(-1, -1, height, width)))

    def decoupling(self, delta_c: Tensor, delta_m: Tensor) -> Tensor:
        """mean |cos(adapter(ΔC), adapter(ΔM))|, each channel's map a vector."""
        dc, dm = (F.normalize(self.adapter(d).flatten(2), dim=2) for d in (delta_c, delta_m))
        return (dc * dm).sum(dim=2).abs().mean()

    def sampling_mask(self, batch: int, steps: int, extrap_start: int | None, device: torch.device) -> Tensor:
        """[B, T]: True where step t reads the true x_{t-1} (reverse scheduled sampling)."""
        r_eta, eta = sampling_probabilities(int(self.iteration), *self.sampling)
        forecast = torch.arange(steps, device=device) - 1 >= (extrap_start if extrap_start is not None else steps)
        return torch.rand(batch, steps, device=device) < torch.where(forecast, eta, r_eta)

    def loss(self, frames: Tensor, actions: Tensor, extrap_start: int | None = None) -> tuple[Tensor, Tensor]:
        """Pixel MSE over t >= 1 plus decouple_beta times the decoupling loss; in training, the
        inputs are sampled by the RSS schedule and the iteration count advances."""
        mask = None
        if self.training:
            mask = self.sampling_mask(frames.shape[0], frames.shape[1], extrap_start, frames.device)
            self.iteration += 1
        predictions, decouple_loss = self.run(frames, actions, extrap_start, mask)
        return F.mse_loss(predictions[:, 1:], frames[:, 1:]) + self.decouple_beta * decouple_loss, predictions

    def forward(self, frames: Tensor, actions: Tensor, extrap_start: int | None = None) -> Tensor:
        return self.run(frames, actions, extrap_start)[0]

    def deviations(self) -> list[str]:
        """Where this model departs from Wang et al. 2022 / thuml/predrnn-pytorch (logged with every run)."""
        start, end, alpha = self.sampling
        found = [
            f"{len(self.cells)} ST-LSTM layers of {self.hidden} channels, {self.kernel_size}x{self.kernel_size} kernels (the authors': 4 of 128, 5x5), "
            "scaled to the harness's parameter budget; patch size 1, no layer norm (the authors' BAIR script)",
            "one stack reads x_{t-1} (zeros at t = 0) and predicts x_t at every step, as the harness's other recurrent models",
            "readout: linear 1x1, clipped to [0, pixel_max] with a straight-through gradient (the authors': linear, unclipped)",
            f"reverse scheduled sampling over iterations {start}-{end}, time constant {alpha:g} (the authors': 25000-50000, 2500, of 80000), "
            "scaled to the harness's training budget; trained with the harness's optimiser (optim.*), the authors' Adam at lr 1e-4",
        ]
        if self.action_mode == "multiply":
            found.append(
                "the action encoder's two convolutions have stride 1, where the authors' stride 2 matches the frame encoder (conv_on_input) "
                "the harness's small frames do without"
            )
        return found
