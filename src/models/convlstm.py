"""A stacked ConvLSTM next-frame predictor in the style of Shi et al. 2015.

At step t the encoder reads x_{t-1} (zeros at t = 0) and the decoder outputs x̂_t:

    h_0^t = ConvLSTM_0(x_{t-1} [; tile(a_{t-1})], h_0^{t-1})
    h_l^t = ConvLSTM_l(AvgPool(h_{l-1}^t) [; tile(a_{t-1})], h_l^{t-1})        l = 1..L-1
    d_{L-1} = h_{L-1}^t,   d_l = ReLU(Conv([h_l^t; Upsample(d_{l+1})]))
    x̂_t = readout(Conv1x1(d_0))

Gates are sigmoids, cell and output tanh (Shi et al.), one convolution for all four gates.
Action-blind by default; `action="concat"` tiles a_{t-1} over the map and concatenates it to
every layer's input. It is trained on the pixel MSE (the harness's default objective).

Set-up, chosen so that the baseline learns (see READOUTS):
- `readout="clip"` (default): a linear 1x1 readout clipped to [0, pixel_max] with the gradient
  passed straight through the clip (PredNet's layer-0 SatLU, models/prednet.satlu). `sigmoid` is
  the usual choice, kept as a setting.
- Keras' initialisation, as PredNet's: Xavier-uniform weights per gate, zero biases, and the
  forget gate's bias at `forget_bias` (+1, Jozefowicz et al. 2015), so cells keep their state at
  the start of training.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from models import SettingError
from models.prednet import channels_last, frames_channels_last, satlu

ACTION_MODES = ("none", "concat")
READOUTS = ("clip", "sigmoid")


class ConvLSTMCell(nn.Module):
    def __init__(self, in_channels: int, hidden: int, kernel_size: int, forget_bias: float = 1.0):
        super().__init__()
        self.hidden = hidden
        self.gates = nn.Conv2d(in_channels + hidden, 4 * hidden, kernel_size, padding=kernel_size // 2)
        for gate in self.gates.weight.view(4, hidden, *self.gates.weight.shape[1:]):  # i, f, o, g
            nn.init.xavier_uniform_(gate)  # each gate as its own Keras convolution
        nn.init.zeros_(self.gates.bias)
        nn.init.constant_(self.gates.bias[hidden : 2 * hidden], forget_bias)

    def forward(self, x: Tensor, state: tuple[Tensor, Tensor]) -> tuple[Tensor, Tensor]:
        h, c = state
        gates = self.gates(channels_last(torch.cat([x, h], dim=1)))
        i, f, o = torch.sigmoid(gates[:, : 3 * self.hidden]).chunk(3, dim=1)  # the three gates in one pass
        g = torch.tanh(gates[:, 3 * self.hidden :])
        c = f * c + i * g
        return o * torch.tanh(c), c


class ConvLSTMPredictor(nn.Module):
    def __init__(
        self,
        channels: int = 1,
        hidden_sizes: list[int] = (28, 28),
        kernel_size: int = 3,
        action: str = "none",
        readout: str = "clip",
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
        if readout not in READOUTS:
            raise SettingError(f"readout={readout!r} is unknown: use one of {', '.join(READOUTS)}")
        if not hidden_sizes or min(hidden_sizes) < 1:
            raise SettingError(f"hidden_sizes={hidden_sizes} is invalid: give at least one layer, each with 1 or more channels")
        factor = 2 ** (len(hidden_sizes) - 1)
        for name, size in (("height", height), ("width", width)):
            if size is not None and size % factor:
                raise SettingError(f"{name}={size} does not divide by 2^(layers-1) = {factor}: use a multiple of {factor} or fewer layers")
        self.channels, self.readout_kind, self.pixel_max, self.forget_bias = channels, readout, pixel_max, forget_bias
        self.action_channels = action_dim if action == "concat" else 0
        inputs = [channels] + hidden_sizes[:-1]
        self.cells = nn.ModuleList(
            ConvLSTMCell(inputs[layer] + self.action_channels, hidden_sizes[layer], kernel_size, forget_bias)
            for layer in range(len(hidden_sizes))
        )
        self.decoders = nn.ModuleList(
            nn.Conv2d(hidden_sizes[layer] + hidden_sizes[layer + 1], hidden_sizes[layer], kernel_size, padding=kernel_size // 2)
            for layer in range(len(hidden_sizes) - 1)
        )
        self.readout = nn.Conv2d(hidden_sizes[0], channels, 1)
        for conv in (*self.decoders, self.readout):
            nn.init.xavier_uniform_(conv.weight)
            nn.init.zeros_(conv.bias)
        self.to(memory_format=torch.channels_last)  # the weights too, or every convolution converts them

    def with_action(self, x: Tensor, action: Tensor) -> Tensor:
        if not self.action_channels:
            return x
        return torch.cat([x, action[:, :, None, None].expand(-1, -1, *x.shape[-2:])], dim=1)

    def step(self, previous: Tensor, action: Tensor, states: list[tuple[Tensor, Tensor]]) -> tuple[Tensor, list]:
        """x_{t-1}, a_{t-1} and the states in; x̂_t and the new states out."""
        new_states, x = [], previous
        for layer, cell in enumerate(self.cells):
            if layer > 0:
                x = F.avg_pool2d(x, 2)
            h, c = cell(self.with_action(x, action), states[layer])
            new_states.append((h, c))
            x = h
        decoded = new_states[-1][0]
        for layer in reversed(range(len(self.decoders))):
            up = F.interpolate(decoded, scale_factor=2, mode="nearest")
            decoded = F.relu(self.decoders[layer](channels_last(torch.cat([new_states[layer][0], up], dim=1))))
        logits = self.readout(channels_last(decoded)).float()  # the readout in fp32 under bf16-mixed, as PredNet's satlu
        prediction = satlu(logits, self.pixel_max) if self.readout_kind == "clip" else torch.sigmoid(logits)
        return prediction, new_states

    def deviations(self) -> list[str]:
        """Where this baseline departs from Shi et al. 2015 (logged with every run)."""
        return [
            "one stack reads x_{t-1} and predicts x_t at every step, where Shi et al. encode the whole input sequence, then forecast",
            "no peephole connections; downsampling by average pooling, a convolutional decoder with nearest-neighbour upsampling",
            "trained on the pixel MSE, where Shi et al. train on cross-entropy",
            f"readout: {'linear, clipped to [0, pixel_max] with a straight-through gradient' if self.readout_kind == 'clip' else 'sigmoid'}; "
            f"Keras initialisation with forget-gate bias {self.forget_bias:g}",
        ]

    def forward(self, frames: Tensor, actions: Tensor, extrap_start: int | None = None) -> Tensor:
        """Predictions x̂_0..x̂_{T-1}; from `extrap_start` on, x̂_{t-1} replaces x_{t-1} as input
        (there is one closed loop: the previous prediction stands in for the previous frame)."""
        batch, steps, _, height, width = frames.shape
        states = []
        for layer, cell in enumerate(self.cells):
            zeros = channels_last(frames.new_zeros(batch, cell.hidden, height // 2**layer, width // 2**layer))
            states.append((zeros, zeros))
        frames = frames_channels_last(frames)
        previous, action = torch.zeros_like(frames[:, 0]), actions.new_zeros(batch, actions.shape[-1])
        predictions = []
        for t in range(steps):
            if t > 0:
                closed_loop = extrap_start is not None and t - 1 >= extrap_start
                previous = predictions[-1] if closed_loop else frames[:, t - 1]
                action = actions[:, t - 1]
            prediction, states = self.step(previous, action, states)
            predictions.append(prediction)
        return torch.stack(predictions, dim=1).contiguous()
