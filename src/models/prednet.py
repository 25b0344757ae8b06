"""PredNet (Lotter, Kreiman & Cox 2016), written from the paper's equations.

Per time step t, top layer first (generative pass), then bottom-up (discriminative pass):

    R_l^t  = ConvLSTM(E_l^{t-1}, R_l^{t-1}, Upsample(R_{l+1}^t))
    Â_l^t  = ReLU(Conv(R_l^t))                  (clipped at pixel_max on layer 0)
    A_0^t  = x_t
    E_l^t  = [ReLU(A_l^t - Â_l^t); ReLU(Â_l^t - A_l^t)]
    A_{l+1}^t = MaxPool(ReLU(Conv(E_l^t)))

Â_0^t is the prediction x̂_t of x_t: it is made from R^t, which has seen x_0..x_{t-1} only (x_t
enters through E^t, after Â^t is fixed). The ConvLSTM gates are hard sigmoids, its cell and
output nonlinearities tanh, kernels 3 x 3, as in the reference code.

The loss is the weighted mean of E^p over layers and time: `layer_loss_weights` [1, 0, ...] is
L_0, [1, 0.1, ...] is L_all; time weight 0 at t = 0 and 1 after. Lotter et al. use p = 1 (mean
of E, an L1 loss on layer 0). The default here is p = 2 (on layer 0, half the pixel MSE): on the
minimal world's one-pixel frames AFA-PredNet reached test MSE 0.0011 after 400 Adam steps with
p = 2 and was still at 0.0055 after 600 with p = 1.

Action conditioning enters through two hooks that this class leaves neutral and its subclasses
fill: `unit_weights` (AFA-PredNet weights several ConvLSTM units per layer by an MLP of the
action) and `cell_extra_input` (action-concat feeds the tiled action to each ConvLSTM). The
action used for x̂_t is a_{t-1}: the command that produced x_t from x_{t-1}.
"""

from __future__ import annotations

import contextlib

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from models import SettingError


CLOSED_LOOP_MODES = ("lotter", "zero_error")  # see PredNet.run


def hard_sigmoid(x: Tensor) -> Tensor:
    """Keras' hard sigmoid, as in the reference PredNet: clip(0.2 x + 0.5, 0, 1)."""
    return (0.2 * x + 0.5).clamp(0.0, 1.0)


def autocast_off(device_type: str):
    """A region that stays in fp32 under bf16-mixed (torch.autocast disabled there); a no-op on a
    device autocast does not know (the meta device of the device tests)."""
    return torch.autocast(device_type, enabled=False) if torch.amp.is_autocast_available(device_type) else contextlib.nullcontext()


def channels_last(x: Tensor) -> Tensor:
    """`x` in NHWC memory order (a no-op if it is already): oneDNN's convolutions, forward and
    backward, run several times faster on it than on NCHW at this project's sizes (bench.perf)."""
    return x.contiguous(memory_format=torch.channels_last)


def frames_channels_last(frames: Tensor) -> Tensor:
    """Frames [B, T, C, H, W] laid out so that every x_t = frames[:, t] is channels-last."""
    return frames.permute(0, 1, 3, 4, 2).contiguous().permute(0, 1, 4, 2, 3)


def satlu(x: Tensor, pixel_max: float) -> Tensor:
    """Â_0 = min(ReLU(x), pixel_max), with the gradient passed straight through the clip.

    The values are the reference code's. The gradient is not: a plain ReLU gives a pixel whose
    input is below 0 no gradient, so on sparse frames (the minimal world's one pixel, or a
    uniform field such as a tiled action) every pixel of Â_0 can go below 0 in the first steps
    and the model predicts a blank frame forever (measured: action-concat PredNet, 3 seeds of 3
    on the minimal world). Passed straight through, a clipped pixel still learns from its error
    E_0, and a blank pixel whose target is blank has no error, so nothing pushes it further down.

    Computed in fp32 whatever the input (bf16 under bf16-mixed): in bf16, x + (clipped - x) is
    not always `clipped` again, and the prediction could leave [0, pixel_max].
    """
    x = x.float()
    clipped = x.clamp(0.0, pixel_max)
    return x + (clipped - x).detach()


class PredNet(nn.Module):
    """PredNet on frames [B, T, C, H, W] in [0, 1]; returns predictions of the same shape."""

    num_units = 1  # ConvLSTM units per layer; AFA-PredNet has num_gu

    def __init__(
        self,
        stack_sizes: list[int] = (1, 16),
        r_stack_sizes: list[int] = (16, 16),
        layer_loss_weights: list[float] | None = None,
        error_power: int = 2,
        kernel_size: int = 3,
        pixel_max: float = 1.0,
        action_dim: int = 0,
        closed_loop: str = "zero_error",
        height: int | None = None,
        width: int | None = None,
    ):
        super().__init__()
        stack_sizes, r_stack_sizes = list(stack_sizes), list(r_stack_sizes)
        if closed_loop not in CLOSED_LOOP_MODES:
            raise SettingError(f"closed_loop={closed_loop!r} is unknown: use one of {', '.join(CLOSED_LOOP_MODES)}")
        self.closed_loop = closed_loop
        if len(stack_sizes) != len(r_stack_sizes):
            raise SettingError(
                f"stack_sizes={stack_sizes} and r_stack_sizes={r_stack_sizes} differ in length: give one entry per layer in each"
            )
        if not all(isinstance(n, int) and n >= 1 for n in stack_sizes + r_stack_sizes):
            raise SettingError(f"stack_sizes={stack_sizes}, r_stack_sizes={r_stack_sizes}: every channel count must be an integer of at least 1")
        self.num_layers = len(stack_sizes)
        weights = layer_loss_weights if layer_loss_weights is not None else [1.0] + [0.0] * (self.num_layers - 1)
        if error_power not in (1, 2):
            raise SettingError(f"error_power={error_power} is invalid: use 1 (mean of E, Lotter et al.) or 2 (mean of E squared)")
        if len(weights) != self.num_layers:
            raise SettingError(f"layer_loss_weights={list(weights)} needs {self.num_layers} entries, one per layer")
        factor = 2 ** (self.num_layers - 1)
        for name, size in (("height", height), ("width", width)):
            if size is not None and size % factor:
                raise SettingError(
                    f"{name}={size} does not divide by 2^(layers-1) = {factor} for {self.num_layers} layers: "
                    f"use a multiple of {factor} or fewer layers"
                )
        self.stack_sizes, self.r_stack_sizes = stack_sizes, r_stack_sizes
        self.channels = stack_sizes[0]
        self.pixel_max, self.action_dim = pixel_max, action_dim
        self.error_power = error_power
        self.register_buffer("layer_loss_weights", torch.tensor(weights, dtype=torch.float32), persistent=False)
        pad = kernel_size // 2
        self.cells = nn.ModuleList()  # one conv for all gates of all units of a layer
        self.ahat_convs = nn.ModuleList()
        self.a_convs = nn.ModuleList()
        for layer in range(self.num_layers):
            in_channels = 2 * stack_sizes[layer] + r_stack_sizes[layer] + self.cell_extra_channels()
            if layer < self.num_layers - 1:
                in_channels += r_stack_sizes[layer + 1]
            self.cells.append(nn.Conv2d(in_channels, 4 * self.num_units * r_stack_sizes[layer], kernel_size, padding=pad))
            self.ahat_convs.append(nn.Conv2d(r_stack_sizes[layer], stack_sizes[layer], kernel_size, padding=pad))
            if layer < self.num_layers - 1:
                self.a_convs.append(nn.Conv2d(2 * stack_sizes[layer], stack_sizes[layer + 1], kernel_size, padding=pad))
        # The reference code's (Keras) initialisation: Xavier-uniform weights, zero biases. With
        # PyTorch's default (biases of either sign) a sparse frame such as the minimal world's puts
        # every pixel of Â_0 below zero from the first step: its ReLU is dead and the model predicts
        # a blank frame forever. The reference has one convolution per gate; here one convolution
        # computes every gate of every unit, so each [R, in, k, k] block of it is initialised as its
        # own convolution would be. Xavier over the fused fan-out would shrink the weights as units
        # are added (by 0.71 for one unit, 0.30 for eight), and the GU ablation would vary the init
        # scale with the unit count.
        for cell, r in zip(self.cells, r_stack_sizes):
            for block in cell.weight.detach().view(4 * self.num_units, r, *cell.weight.shape[1:]):
                nn.init.xavier_uniform_(block)
        for conv in (*self.ahat_convs, *self.a_convs):
            nn.init.xavier_uniform_(conv.weight)
        for conv in (*self.cells, *self.ahat_convs, *self.a_convs):
            nn.init.zeros_(conv.bias)
        self.to(memory_format=torch.channels_last)  # the weights too, or every convolution converts them

    # Hooks for action conditioning; PredNet itself ignores the action.
    def cell_extra_channels(self) -> int:
        """Channels `cell_extra_input` adds to every ConvLSTM's input."""
        return 0

    def cell_extra_input(self, action: Tensor, height: int, width: int) -> list[Tensor]:
        """Extra maps [B, c, height, width] for a layer's ConvLSTM input, from a_{t-1}."""
        return []

    def unit_weights(self, layer: int, action: Tensor) -> Tensor | None:
        """Weights [B, num_units] of the layer's ConvLSTM units, from a_{t-1}; None is PredNet's
        single unit of weight 1."""
        return None

    def initial_state(self, batch: int, height: int, width: int, like: Tensor) -> dict[str, list[Tensor]]:
        """Zero R, cell, E for every layer at the resolution of that layer."""
        state = {"R": [], "c": [], "E": []}
        for layer in range(self.num_layers):
            h, w = height // 2**layer, width // 2**layer
            r = self.r_stack_sizes[layer]
            state["R"].append(channels_last(like.new_zeros(batch, r, h, w)))
            state["c"].append(like.new_zeros(batch, self.num_units, r, h, w))
            state["E"].append(channels_last(like.new_zeros(batch, 2 * self.stack_sizes[layer], h, w)))
        return state

    def mix_units(self, layer: int, action: Tensor, units: Tensor) -> Tensor:
        """R_l: the units' outputs [B, units, R, H, W] weighted by `unit_weights` and summed."""
        weights = self.unit_weights(layer, action)  # [B, units]
        if weights is None:
            return units[:, 0]
        with autocast_off(units.device.type):  # the weighted sum in fp32 under bf16-mixed too
            return torch.einsum("bu,burhw->brhw", weights.float(), units.float())

    def step(self, frame: Tensor | None, action: Tensor, state: dict[str, list[Tensor]]) -> tuple[Tensor, dict, list[Tensor]]:
        """One time step: x_t and a_{t-1} in, (x̂_t, new state, per-layer mean errors) out.

        `frame=None` feeds the model its own prediction x̂_t in place of x_t (closed loop). The new
        state also holds `units`: each layer's unit outputs [B, units, R, H, W] before the
        weighted sum, for the figures of the generative units.
        """
        R_new, c_new, units_out = [None] * self.num_layers, [None] * self.num_layers, [None] * self.num_layers
        for layer in reversed(range(self.num_layers)):  # generative pass, top-down
            R_prev = state["R"][layer]
            b, _, h, w = R_prev.shape
            inputs = [state["E"][layer], R_prev] + self.cell_extra_input(action, h, w)
            if layer < self.num_layers - 1:
                inputs.append(F.interpolate(R_new[layer + 1], scale_factor=2, mode="nearest"))
            # The convolution runs channels-last; the gate arithmetic on NCHW, where each gate is one
            # block of memory (strided channels-last slices make it and its gradients slower).
            gates = self.cells[layer](channels_last(torch.cat(inputs, dim=1))).contiguous()
            gates = gates.view(b, 4, self.num_units, self.r_stack_sizes[layer], h, w)
            i, f, o = hard_sigmoid(gates[:, :3]).unbind(dim=1)  # the three gates in one pass
            g = torch.tanh(gates[:, 3])
            c_new[layer] = f * state["c"][layer] + i * g
            units_out[layer] = o * torch.tanh(c_new[layer])  # [B, units, R, H, W]
            R_new[layer] = channels_last(self.mix_units(layer, action, units_out[layer]))

        E_new, layer_errors = [None] * self.num_layers, []
        for layer in range(self.num_layers):  # discriminative pass, bottom-up
            A_hat_input = self.ahat_convs[layer](R_new[layer])
            if layer == 0:
                prediction = A_hat = satlu(A_hat_input, self.pixel_max)
                A = prediction if frame is None else frame
            else:
                A_hat = F.relu(A_hat_input)
            E_new[layer] = channels_last(F.relu(torch.cat([A - A_hat, A_hat - A], dim=1)))  # [ReLU(A - Â); ReLU(Â - A)]
            layer_errors.append(E_new[layer].pow(self.error_power).mean(dim=(1, 2, 3)))
            if layer < self.num_layers - 1:
                A = F.max_pool2d(F.relu(self.a_convs[layer](E_new[layer])), 2)
        return prediction, {"R": R_new, "c": c_new, "E": E_new, "units": units_out}, layer_errors

    def run(
        self, frames: Tensor, actions: Tensor, extrap_start: int | None = None, keep_states: bool = True, closed_loop: str | None = None
    ) -> tuple[Tensor, Tensor, list]:
        """Predictions [B,T,C,H,W], errors [B,T,layers], and each step's state.

        From step `extrap_start` on, the model is fed its own predictions in place of the frames,
        so x̂_t for t > extrap_start never sees x_{extrap_start} or later; actions stay the true
        ones. How (`closed_loop`, default `self.closed_loop`), at each step t >= extrap_start:
        - `lotter`: the previous prediction x̂_{t-1} is treated as the actual x_t, as in
          coxlab/prednet's extrapolation mode; E^t = |x̂_{t-1} - x̂_t| is not zero.
        - `zero_error`: x̂_t itself is treated as x_t, so the layer-0 error is exactly zero and
          the higher layers see only their own predictions' errors.
        With `keep_states=False` the list of states is empty (the training loss and `forward` need none).
        """
        mode = closed_loop or self.closed_loop
        if mode not in CLOSED_LOOP_MODES:
            raise SettingError(f"closed_loop={mode!r} is unknown: use one of {', '.join(CLOSED_LOOP_MODES)}")
        batch, steps, _, height, width = frames.shape
        state = self.initial_state(batch, height, width, frames)
        frames = frames_channels_last(frames)
        no_action = actions.new_zeros(batch, actions.shape[-1])
        predictions, errors, states = [], [], []
        for t in range(steps):
            prev_action = actions[:, t - 1] if t > 0 else no_action
            if extrap_start is None or t < extrap_start:
                frame = frames[:, t]
            elif mode == "lotter":  # coxlab starts x̂_{-1} at zero, as here at t = 0
                frame = predictions[-1] if t > 0 else torch.zeros_like(frames[:, 0])
            else:
                frame = None  # step() uses x̂_t
            prediction, state, layer_errors = self.step(frame, prev_action, state)
            predictions.append(prediction)
            errors.append(torch.stack(layer_errors, dim=1))
            if keep_states:
                states.append(state)
        return torch.stack(predictions, dim=1).contiguous(), torch.stack(errors, dim=1), states

    def forward(self, frames: Tensor, actions: Tensor, extrap_start: int | None = None, closed_loop: str | None = None) -> Tensor:
        return self.run(frames, actions, extrap_start, keep_states=False, closed_loop=closed_loop)[0]

    def loss(self, frames: Tensor, actions: Tensor, extrap_start: int | None = None) -> tuple[Tensor, Tensor]:
        """PredNet's training loss (weighted error units, t >= 1) and the predictions.

        With `extrap_start` (closed-loop fine-tuning, as Lotter et al. fine-tuned for extrapolation)
        the error units past it are not errors against the true frames, so the loss is the pixel
        error of the predictions instead, 0.5 mean |x̂_t - x_t|^p over t >= 1: the scale of layer 0's
        error units, as in coxlab/prednet's `kitti_extrap_finetune.py` (there with p = 1).
        """
        predictions, errors, _ = self.run(frames, actions, extrap_start, keep_states=False)
        if extrap_start is not None:
            return 0.5 * (predictions[:, 1:] - frames[:, 1:]).abs().pow(self.error_power).mean(), predictions
        return (errors[:, 1:] * self.layer_loss_weights).sum(dim=-1).mean(), predictions

    def deviations(self) -> list[str]:
        """Where this model departs from Lotter et al. 2016 / coxlab/prednet (logged with every run)."""
        found = []
        if self.error_power != 1:
            found.append(f"error_power={self.error_power}: the loss is the mean of E^{self.error_power}; Lotter et al. use the mean of E")
        found.append("layer 0's clip at pixel_max passes its gradient straight through (reference: ReLU then min, no gradient below 0)")
        return found
