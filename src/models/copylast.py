"""Copy-last, the zero line: x̂_t = x_{t-1} (x̂_0 is blank and never scored).

No parameters and no training; it goes through the same evaluation as every model.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn


class CopyLast(nn.Module):
    def __init__(self, action_dim: int = 0):
        super().__init__()

    def forward(self, frames: Tensor, actions: Tensor, extrap_start: int | None = None) -> Tensor:
        """In closed loop from `extrap_start`, the last true frame is repeated."""
        previous = torch.cat([torch.zeros_like(frames[:, :1]), frames[:, :-1]], dim=1)
        if extrap_start is not None and extrap_start < frames.shape[1]:
            previous[:, extrap_start:] = frames[:, extrap_start - 1 : extrap_start]
        return previous
