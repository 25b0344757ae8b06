"""The push world as a datamodule: windows of episodes, their cache, control episodes and examples."""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from pathlib import Path

import torch

from data import SettingError
from data.control import ActionSpace, ControlEpisode, drawn
from data.datamodule import split_seed
from data.episodes import EpisodeDataModule, positive_int
from data.push.control import control_episode
from data.push.policy import EpisodeSettings, run_episode
from data.push.scene import ASSETS, DT, MAX_OBJECTS, MAX_STEP, VIEW

EXAMPLE_STEPS = (1, 2, 3, 4, 5, 6, 7, 8)


class PushDataModule(EpisodeDataModule):
    """Windows of pushing episodes; every split is whole episodes with scenes of its own.

    Settings are described in conf/data/push.yaml; `subset/contact` and `subset/moved` make every
    run log test/mse_contact and test/mse_moved, the error on the frames that a push made and on
    those in which an object moved (and copy-last's on the same frames).
    """

    world = "push"
    sources = (Path(__file__), Path(__file__).with_name("policy.py"), Path(__file__).with_name("scene.py"), ASSETS / "pusharm.urdf")
    run_episode = staticmethod(run_episode)
    dt = DT

    def __init__(
        self,
        height: int = 32,
        width: int = 32,
        channels: int = 3,
        seq_len: int = 10,
        batch_size: int = 8,
        episodes: Mapping[str, int] | None = None,
        episode_length: int = 60,
        stride: int = 5,
        supersample: int = 4,
        objects: int = 3,
        noise_std: float = 0.2,
        noise_corr: float = 0.5,
        switch_prob: float = 0.03,
        cf_angle: float = 90.0,
        cache_dir: str = ".cache/bench",
        workers: int = 2,
        seed: int = 0,
        loader_workers: int = 0,
    ):
        if channels != 3:
            raise SettingError(f"channels={channels} is invalid: the push world renders RGB, set channels=3")
        positive_int("objects", objects)
        if objects > MAX_OBJECTS:
            raise SettingError(f"objects={objects} is invalid: use 1 to {MAX_OBJECTS} (more may not fit in the tray)")
        if height != width:
            raise SettingError(f"height={height}, width={width} is invalid: the camera sees a square, use equal sizes (e.g. 32 or 64)")
        if not 0 <= switch_prob <= 1:
            raise SettingError(f"switch_prob={switch_prob} is invalid: use a probability in [0, 1]")
        if not 0 < cf_angle <= 180:
            raise SettingError(f"cf_angle={cf_angle} is invalid: use a turn in (0, 180] degrees")
        super().__init__(
            height=height, width=width, seq_len=seq_len, batch_size=batch_size,
            episodes=episodes if episodes is not None else {"train": 96, "val": 12, "test": 24},
            episode_length=episode_length, stride=stride, supersample=supersample, noise_std=noise_std, noise_corr=noise_corr,
            cache_dir=cache_dir, workers=workers, seed=seed, loader_workers=loader_workers,
        )
        self.channels, self.action_dim = channels, 2
        self.objects = objects
        self.switch_prob, self.cf_angle = float(switch_prob), float(cf_angle)

    def episode_settings(self) -> EpisodeSettings:
        return EpisodeSettings(
            self.height, self.width, self.supersample, self.episode_length, self.probes(),
            self.objects, self.noise_std, self.noise_corr, self.switch_prob, self.cf_angle,
        )

    def deviations(self) -> list[str]:
        """Where this world departs from the data it stands in for (logged with every run)."""
        return [
            "simulated in PyBullet (a two-link arm whose vertical pusher moves in the table plane, "
            f"{self.objects} objects in a tray, a scripted pushing policy) in place of the recorded real-robot video of "
            "Finn et al. 2016's push data and BAIR robot pushing, which cannot be downloaded here; "
            f"{self.height} x {self.width} RGB frames, 2-D actions (the end effector's planar displacement); "
            "its numbers are not comparable with results published on those data sets"
        ]

    action_space = ActionSpace("box", 2)
    distance_unit = "cm"

    def control_episodes(self, count: int, context: int, horizon: int, seed: int, split: str = "test") -> Iterator[ControlEpisode]:
        """`count` new episodes of the `split` part (seeded from that split's seed and `seed`), each
        at a push (data/push/control.py)."""
        settings = self.episode_settings()
        return drawn(count, lambda index: control_episode(settings, (split_seed(self.seed, split), seed, index), context, horizon),
                     f"no push of an object within {horizon} steps: lower plan.horizon or raise episode_length")  # fmt: skip

    def contact_share(self, split: str = "train") -> float:
        """The share of frames x_t, t >= 1, that a push made."""
        self.setup()
        return float(self.episode_data[split]["subset/contact"][:, 1:].float().mean())

    def moved_share(self, split: str = "train") -> float:
        """The share of frames x_t, t >= 1, in which an object moved (by more than MOVED)."""
        self.setup()
        return float(self.episode_data[split]["subset/moved"][:, 1:].float().mean())

    def example_sequences(self) -> dict[str, dict]:
        """Test episode 0's first frames, with the tip's position for the action arrows."""
        self.setup()
        episode = self.episode_data["test"]
        steps = [t for t in EXAMPLE_STEPS if t < self.seq_len]
        arrows = torch_arrows(episode["tip"][0], episode["actions"][0], self.height / VIEW * MAX_STEP)
        return {
            "push": {
                "frames": episode["frames"][0, : self.seq_len], "actions": episode["actions"][0, : self.seq_len],
                "steps": steps, "labels": [f"t={t}" + (" (push)" if episode["subset/contact"][0, t] else "") for t in steps],
                "arrows": arrows[: self.seq_len],
            }
        }  # fmt: skip


def torch_arrows(tip: torch.Tensor, actions: torch.Tensor, scale: float) -> torch.Tensor:
    """[L, 4] arrows (column, row, d column, d row) in pixels: from the tip along the commanded displacement."""
    return torch.cat([tip, torch.stack([actions[:, 0], -actions[:, 1]], dim=1) * scale], dim=1)
