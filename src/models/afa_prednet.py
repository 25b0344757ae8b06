"""AFA-PredNet (Zhong, Cangelosi, Zhang & Ogata 2018): PredNet whose generative units are weighted
by an MLP of the motor action.

Each layer l holds `num_gu` ConvLSTM units, each with its own cell state. With the paper's Eq. 4-5:

    R_l^{d,k}(t) = ConvLSTM_k(E_l(t-1), R_l(t-1), DevConv(R_{l+1}(t)))     k = 1..num_gu   (Eq. 4)
    R_l(t)       = sum_k MLP_l(a)_k * R_l^{d,k}(t)                                          (Eq. 5)

and R_l(t) feeds Â_l (Eq. 2) and the top-down input of layer l-1. The units of a layer share
their input, so one convolution computes the gates of all of them (see PredNet.step); the mix is
an einsum. The action in Eq. 5 is a_{t-1}, the command that moved the world from x_{t-1} to x_t,
so x̂_t never sees an action taken after x_t (the paper's a(t) with its i_{t+1} target).

`gate` says how MLP outputs become unit weights: `softmax` (a convex mix, the default),
`sigmoid` (independent weights in (0, 1)) or `linear` (raw outputs). With num_gu = 1 and a weight
of 1 the model is exactly PredNet.

Unlike the authors' published code, the MLP is built once and trained, and the units' states are
separate rather than chained.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from models import SettingError
from models.prednet import PredNet

GATES = {
    "softmax": lambda logits: torch.softmax(logits, dim=-1),
    "sigmoid": torch.sigmoid,
    "linear": lambda logits: logits,
}


class AFAPredNet(PredNet):
    def __init__(self, num_gu: int = 2, mlp_hidden: int = 4, gate: str = "softmax", action_dim: int = 2, **prednet_kwargs):
        if num_gu < 1:
            raise SettingError(f"num_gu={num_gu} is invalid: use 1 or more generative units per layer")
        if mlp_hidden < 1:
            raise SettingError(f"mlp_hidden={mlp_hidden} is invalid: use 1 or more hidden units (the paper uses 4)")
        if gate not in GATES:
            raise SettingError(f"gate={gate!r} is unknown: use one of {', '.join(GATES)}")
        if action_dim < 1:
            raise SettingError(f"action_dim={action_dim}: AFA-PredNet needs a world with actions")
        self.num_units = num_gu
        super().__init__(action_dim=action_dim, **prednet_kwargs)
        self.gate = gate
        # One motor-modulation MLP per layer (the paper's MM unit), a -> num_gu weights.
        self.mlps = nn.ModuleList(
            nn.Sequential(nn.Linear(action_dim, mlp_hidden), nn.Tanh(), nn.Linear(mlp_hidden, num_gu)) for _ in range(self.num_layers)
        )

    def unit_weights(self, layer: int, action: Tensor) -> Tensor:
        return GATES[self.gate](self.mlps[layer](action).float())  # the gate in fp32 under bf16-mixed

    def deviations(self) -> list[str]:
        """PredNet's, and where this model departs from Zhong et al. 2018 (Eq. 1-5)."""
        return super().deviations() + [
            "the top-down input is nearest-neighbour upsampling of R_{l+1} (PredNet's), where the paper has a learned DevConv",
        ]
