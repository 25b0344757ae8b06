"""Action-concat PredNet: the action tiled over the map and concatenated to every ConvLSTM input.

The additive counterpart of AFA-PredNet (Finn et al. 2016 inject actions this way): everything
else is PredNet, so `concat` against `afa` isolates how the action enters, by added channels or
by multiplicative weighting of generative units. The action is a_{t-1}, as for every model.
"""

from __future__ import annotations

from torch import Tensor

from models import SettingError
from models.prednet import PredNet


class ConcatPredNet(PredNet):
    def __init__(self, action_dim: int = 2, **prednet_kwargs):
        if action_dim < 1:
            raise SettingError(f"action_dim={action_dim}: the action-concat model needs a world with actions")
        self._extra_channels = action_dim
        super().__init__(action_dim=action_dim, **prednet_kwargs)

    def cell_extra_channels(self) -> int:
        return self._extra_channels

    def cell_extra_input(self, action: Tensor, height: int, width: int) -> list[Tensor]:
        return [action[:, :, None, None].expand(-1, -1, height, width)]
