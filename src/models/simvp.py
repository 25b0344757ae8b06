"""SimVP (Gao, Tan, Wu & Li, "SimVP: Simpler yet Better Video Prediction", CVPR 2022) with the gSTA
translator of SimVP v2 (Tan, Gao, Li, Wu & Li 2022; OpenSTL holds the reference code), written from
the papers.

A window of `window` frames is encoded frame by frame, translated as one stack of maps, and decoded:

    z_j, s_j = Enc(x_j)                       ConvSC layers (conv, GroupNorm(2), SiLU); every second one
                                              has stride 2, and s_j is the first layer's output
    y = Translator([z_{t-k}; ...; z_{t-1}])   N_T gSTA blocks on the k frames' channels stacked
    x̂_t = readout(Dec(y, s_{t-1}))            ConvSC layers upsampling by PixelShuffle, the last one
                                              reading y + the skip, then a 1x1 readout

A gSTA block (GASubBlock) is two residual branches, each scaled per channel (layer scale, 1e-2 at
the start): z += γ1 ⊙ SpatialAttention(BN(z)), then z += γ2 ⊙ MixMlp(BN(z)). SpatialAttention is
1x1, GELU, large-kernel attention (a 5x5 depthwise, a 7x7 depthwise of dilation 3, a 1x1 to f and
g, out σ(g) ⊙ f), 1x1, plus a shortcut; MixMlp is 1x1, 3x3 depthwise, GELU, 1x1. The first block
maps k * hid_S channels to hid_T, the last hid_T to hid_S.

The harness's one-step interface: x̂_t is predicted from the window x_{t-k}..x_{t-1} (frames before
x_0 are blank), so SimVP's "next T frames" is here the next frame, T_out = 1, and its decoder's
skip is the last input frame's (the reference adds frame j's skip to output j). One batched pass
predicts every step of a sequence; in closed loop the window slides over the model's own
predictions from `extrap_start` on, one step at a time.

`action="film"` is this project's design (no reference conditions SimVP on an action): the
window's actions a_{t-k}..a_{t-1} set a per-channel scale and shift of every gSTA block's input,
z ⊙ (1 + γ(a)) + β(a), both linear in the actions and zero at the start (so it starts as SimVP).

BatchNorm in training pools the batch's windows, as in the reference; evaluation uses its running
statistics, and then x̂_t depends on nothing after x_{t-1}.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from models import SettingError
from models.prednet import channels_last, satlu

ACTION_MODES = ("none", "film")


class ConvSC(nn.Module):
    """Conv (stride 2 to downsample, or 4x the channels and PixelShuffle to upsample), GroupNorm(2), SiLU."""

    def __init__(self, c_in: int, c_out: int, kernel_size: int, down: bool = False, up: bool = False):
        super().__init__()
        stride = 2 if down else 1
        self.conv = nn.Conv2d(c_in, 4 * c_out if up else c_out, kernel_size, stride, padding=(kernel_size - stride + 1) // 2)
        self.shuffle = nn.PixelShuffle(2) if up else nn.Identity()
        self.norm = nn.GroupNorm(2, c_out)
        nn.init.trunc_normal_(self.conv.weight, std=0.02)
        nn.init.zeros_(self.conv.bias)

    def forward(self, x: Tensor) -> Tensor:
        return F.silu(self.norm(self.shuffle(self.conv(x))))


def within_reach(conv: nn.Conv2d, x: Tensor) -> Tensor:
    """conv(x) with only the kernel's taps that can land on the map: the same numbers (every other
    tap reads zero padding at every position) at a fraction of the cost, e.g. 3 x 3 of the 7 x 7
    dilated kernel on the minimal world's 4 x 6 latent map, which is 65% of a training step if run whole."""
    (kh, kw), d = conv.kernel_size, conv.dilation[0]
    rh, rw = (min(k // 2, (size - 1) // d) for k, size in ((kh, x.shape[-2]), (kw, x.shape[-1])))
    weight = conv.weight[:, :, kh // 2 - rh : kh // 2 + rh + 1, kw // 2 - rw : kw // 2 + rw + 1]
    return F.conv2d(x, weight, conv.bias, padding=(rh * d, rw * d), dilation=d, groups=conv.groups)


class GASubBlock(nn.Module):
    """One gSTA block: large-kernel spatial attention, then a convolutional MLP, each residual."""

    def __init__(self, dim: int, mlp_ratio: float, kernel_size: int = 21, dilation: int = 3, init_value: float = 1e-2):
        super().__init__()
        local = 2 * dilation - 1  # the large kernel decomposed: local depthwise, dilated depthwise, 1x1
        dilated = kernel_size // dilation + ((kernel_size // dilation) % 2 - 1)
        hidden = int(dim * mlp_ratio)
        self.norm1, self.norm2 = nn.BatchNorm2d(dim), nn.BatchNorm2d(dim)
        self.proj_1, self.proj_2 = nn.Conv2d(dim, dim, 1), nn.Conv2d(dim, dim, 1)
        self.conv0 = nn.Conv2d(dim, dim, local, padding=(local - 1) // 2, groups=dim)
        self.conv_spatial = nn.Conv2d(dim, dim, dilated, padding=dilation * (dilated - 1) // 2, groups=dim, dilation=dilation)
        self.conv1 = nn.Conv2d(dim, 2 * dim, 1)
        self.fc1, self.dwconv, self.fc2 = nn.Conv2d(dim, hidden, 1), nn.Conv2d(hidden, hidden, 3, padding=1, groups=hidden), nn.Conv2d(hidden, dim, 1)
        self.layer_scale_1 = nn.Parameter(init_value * torch.ones(dim))
        self.layer_scale_2 = nn.Parameter(init_value * torch.ones(dim))
        for conv in self.modules():  # the reference's initialisation
            if isinstance(conv, nn.Conv2d):
                conv.weight.data.normal_(0, math.sqrt(2.0 / (conv.kernel_size[0] * conv.kernel_size[1] * conv.out_channels // conv.groups)))
                nn.init.zeros_(conv.bias)

    def attention(self, x: Tensor) -> Tensor:
        u = F.gelu(self.proj_1(x))
        f, g = self.conv1(within_reach(self.conv_spatial, within_reach(self.conv0, u))).chunk(2, dim=1)
        return self.proj_2(torch.sigmoid(g) * f) + x

    def forward(self, z: Tensor) -> Tensor:
        z = z + self.layer_scale_1[:, None, None] * self.attention(self.norm1(z))
        return z + self.layer_scale_2[:, None, None] * self.fc2(F.gelu(self.dwconv(self.fc1(self.norm2(z)))))


class SimVP(nn.Module):
    def __init__(
        self,
        channels: int = 1,
        window: int = 4,
        hid_S: int = 8,
        hid_T: int = 30,
        N_S: int = 2,
        N_T: int = 4,
        mlp_ratio: float = 8.0,
        kernel_size: int = 3,
        action: str = "none",
        pixel_max: float = 1.0,
        action_dim: int = 0,
        height: int | None = None,
        width: int | None = None,
    ):
        super().__init__()
        if action not in ACTION_MODES:
            raise SettingError(f"action={action!r} is unknown: use one of {', '.join(ACTION_MODES)}")
        if action == "film" and action_dim < 1:
            raise SettingError(f"action={action!r} needs a world with actions (action_dim={action_dim})")
        if window < 1:
            raise SettingError(f"window={window} is invalid: use 1 or more context frames")
        if N_S < 2 or N_S % 2 or N_T < 2:
            raise SettingError(f"N_S={N_S}, N_T={N_T}: use an even N_S of 2 or more (each pair of encoder layers halves the map) and N_T of 2 or more")
        if hid_S % 2:
            raise SettingError(f"hid_S={hid_S} is odd: use an even width (GroupNorm in 2 groups)")
        factor = 2 ** (N_S // 2)
        for name, size in (("height", height), ("width", width)):
            if size is not None and size % factor:
                raise SettingError(f"{name}={size} does not divide by 2^(N_S/2) = {factor}: use a multiple of {factor} or a smaller N_S")
        self.channels, self.window, self.hid_S, self.pixel_max = channels, window, hid_S, pixel_max
        self.sizes = dict(hid_S=hid_S, hid_T=hid_T, N_S=N_S, N_T=N_T, mlp_ratio=mlp_ratio)
        self.action_mode = action
        downs = [layer % 2 == 1 for layer in range(N_S)]  # the reference's [False, True, False, True, ...]
        self.encoder = nn.ModuleList(ConvSC(channels if i == 0 else hid_S, hid_S, kernel_size, down=d) for i, d in enumerate(downs))
        self.decoder = nn.ModuleList(ConvSC(hid_S, hid_S, kernel_size, up=u) for u in reversed(downs))
        self.readout = nn.Conv2d(hid_S, channels, 1)
        dims = [window * hid_S] + [hid_T] * (N_T - 1)  # each block's input width
        self.blocks = nn.ModuleList(GASubBlock(dim, mlp_ratio) for dim in dims)
        outs = dims[1:] + [hid_S]
        self.reductions = nn.ModuleList(nn.Conv2d(d_in, d_out, 1) if d_in != d_out else nn.Identity() for d_in, d_out in zip(dims, outs))
        if action == "film":
            self.film = nn.ModuleList(nn.Linear(window * action_dim, 2 * dim) for dim in dims)
            for linear in self.film:
                nn.init.zeros_(linear.weight)
                nn.init.zeros_(linear.bias)
        self.to(memory_format=torch.channels_last)

    def encode(self, frames: Tensor) -> tuple[Tensor, Tensor]:
        """Frames [N, C, H, W] to (latent [N, hid_S, h, w], skip [N, hid_S, H, W])."""
        skip = x = self.encoder[0](channels_last(frames))
        for layer in self.encoder[1:]:
            x = layer(x)
        return x, skip

    def translate_and_decode(self, latents: Tensor, skip: Tensor, actions: Tensor) -> Tensor:
        """Windows of latents [N, k, hid_S, h, w], the last frame's skip [N, hid_S, H, W] and the
        window's actions [N, k, A] to x̂ [N, C, H, W]."""
        z = channels_last(latents.flatten(1, 2))
        for index, (block, reduction) in enumerate(zip(self.blocks, self.reductions)):
            if self.action_mode == "film":
                gamma, beta = self.film[index](actions.flatten(1)).chunk(2, dim=1)
                z = z * (1 + gamma[:, :, None, None]) + beta[:, :, None, None]
            z = reduction(block(z))
        for layer in self.decoder[:-1]:
            z = layer(z)
        return satlu(self.readout(self.decoder[-1](z + skip)).float(), self.pixel_max)  # the readout in fp32, as the others'

    def forward(self, frames: Tensor, actions: Tensor, extrap_start: int | None = None) -> Tensor:
        """x̂_0..x̂_{T-1}: x̂_t from x_{t-k}..x_{t-1}; from `extrap_start` on, x̂_{t-1} replaces x_{t-1}."""
        batch, steps = frames.shape[:2]
        k = self.window
        open_steps = steps if extrap_start is None else min(steps, max(extrap_start, 0) + 1)  # x̂_t with every input true
        # index j of these holds x_{j-k} and a_{j-k}: k blank frames and null actions before the sequence
        inputs = torch.cat([frames.new_zeros(batch, k, *frames.shape[2:]), frames[:, : open_steps - 1]], dim=1)
        acts = torch.cat([actions.new_zeros(batch, k, actions.shape[-1]), actions[:, : steps - 1]], dim=1)
        latent, skip = self.encode(inputs.flatten(0, 1))
        latents = list(latent.unflatten(0, (batch, -1)).unbind(1))
        skips = list(skip.unflatten(0, (batch, -1)).unbind(1))
        windows = torch.stack([torch.stack(latents[j : j + open_steps], dim=1) for j in range(k)], dim=2)  # [B, S, k, ...]
        last_skips = torch.stack(skips[k - 1 : k - 1 + open_steps], dim=1)
        action_windows = torch.stack([acts[:, j : j + open_steps] for j in range(k)], dim=2)  # [B, S, k, A]
        predictions = list(self.translate_and_decode(windows.flatten(0, 1), last_skips.flatten(0, 1), action_windows.flatten(0, 1)).unflatten(0, (batch, -1)).unbind(1))
        for t in range(open_steps, steps):  # closed loop: x̂_{t-1} joins the window in place of x_{t-1}
            latent, skip = self.encode(predictions[t - 1])
            latents.append(latent)
            predictions.append(self.translate_and_decode(torch.stack(latents[t : t + k], dim=1), skip, acts[:, t : t + k]))
        return torch.stack(predictions, dim=1).contiguous()

    def deviations(self) -> list[str]:
        """Where this model departs from Gao et al. 2022 / Tan et al. 2022 / OpenSTL (logged with every run)."""
        s = self.sizes
        found = [
            f"hid_S={s['hid_S']}, hid_T={s['hid_T']}, N_S={s['N_S']}, N_T={s['N_T']}, mlp_ratio={s['mlp_ratio']:g} "
            "(OpenSTL's Moving MNIST gSTA: 64, 512, 4, 8, 8), scaled to the harness's parameter budget",
            f"one step ahead: x̂_t from the {self.window} frames before it (blank before x_0), where SimVP maps T frames to the next T; "
            "the decoder's skip is the last input frame's; in closed loop the window slides over the model's own predictions",
            "readout clipped to [0, pixel_max] with a straight-through gradient (the reference's: linear, unclipped); no stochastic depth "
            "(OpenSTL's translator keeps rates from 0.01 down to 0 on all but its last block even at drop_path=0)",
        ]
        if self.action_mode == "film":
            found.append("the action enters by this project's design (no reference exists): the window's actions scale and shift every gSTA block's input (FiLM)")
        return found
