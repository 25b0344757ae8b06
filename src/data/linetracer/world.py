"""The line tracer as a datamodule: windows of episodes, their cache, control episodes and examples."""

from __future__ import annotations

from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path

from data import SettingError
from data.control import ActionSpace, ControlEpisode, drawn
from data.datamodule import split_seed
from data.episodes import EpisodeDataModule
from data.linetracer.control import control_episode
from data.linetracer.policy import EpisodeSettings, run_episode
from data.linetracer.scene import ASSETS, DT, TRACK_KINDS

EXAMPLE_STEPS = (0, 40, 80, 120, 140)  # the paper's Fig. 9: 0, 0.8, 1.6, 2.4 and 2.8 s


class LineTracerDataModule(EpisodeDataModule):
    """Windows of line-tracer episodes; every split is whole episodes on tracks of its own.

    `episodes` gives the number of episodes per split, each `episode_length` frames long, cut into
    windows of `seq_len` frames every `stride` frames. Every window carries a counterfactual
    (cf_actions, cf_frames) for its last step. Settings are described in conf/data/linetracer.yaml.
    """

    world = "linetracer"
    sources = (Path(__file__), Path(__file__).with_name("policy.py"), Path(__file__).with_name("scene.py"), ASSETS / "linetracer.urdf", ASSETS / "floor.obj")
    run_episode = staticmethod(run_episode)
    channels = 1
    dt = DT

    def __init__(
        self,
        height: int = 8,
        width: int = 12,
        seq_len: int = 10,
        batch_size: int = 32,
        episodes: Mapping[str, int] | None = None,
        episode_length: int = 200,
        stride: int = 5,
        supersample: int = 4,
        noise_std: float = 0.3,
        noise_corr: float = 0.8,
        cf_shift: float = 0.5,
        tracks: Sequence[str] = TRACK_KINDS,
        cache_dir: str = ".cache/bench",
        workers: int = 2,
        seed: int = 0,
        loader_workers: int = 0,
    ):
        if not 0 < cf_shift <= 2:
            raise SettingError(f"cf_shift={cf_shift} is invalid: use a turn in (0, 2] action units")
        tracks = tuple(tracks)
        if not tracks or not set(tracks) <= set(TRACK_KINDS):
            raise SettingError(f"tracks={list(tracks)} is invalid: use a non-empty list of {', '.join(TRACK_KINDS)}")
        super().__init__(
            height=height, width=width, seq_len=seq_len, batch_size=batch_size,
            episodes=episodes if episodes is not None else {"train": 60, "val": 8, "test": 16},
            episode_length=episode_length, stride=stride, supersample=supersample, noise_std=noise_std, noise_corr=noise_corr,
            cache_dir=cache_dir, workers=workers, seed=seed, loader_workers=loader_workers,
        )
        self.action_dim = 2
        self.cf_shift, self.tracks = float(cf_shift), tracks

    def episode_settings(self) -> EpisodeSettings:
        return EpisodeSettings(
            self.height, self.width, self.supersample, self.episode_length, self.probes(),
            self.noise_std, self.noise_corr, self.cf_shift, self.tracks,
        )

    action_space = ActionSpace("box", 2)
    distance_unit = "cm"

    def control_episodes(self, count: int, context: int, horizon: int, seed: int, split: str = "test") -> Iterator[ControlEpisode]:
        """`count` new episodes of the `split` part (seeded from that split's seed and `seed`), each at a
        step of its own (data/linetracer/control.py); one that starts within tolerance of its goal is
        drawn again (it would count as a success without acting)."""
        settings = self.episode_settings()
        return drawn(count, lambda index: control_episode(settings, (split_seed(self.seed, split), seed, index), context, horizon),
                     f"no episode that starts away from its goal within {horizon} steps: raise plan.horizon")  # fmt: skip

    def example_sequences(self) -> dict[str, dict]:
        """The paper's Fig. 9: test episode 0 at 0, 0.8, 1.6, 2.4 and 2.8 s (steps that the episode holds)."""
        self.setup()
        steps = [t for t in EXAMPLE_STEPS if t < self.episode_length]
        episode = {key: value[0, : steps[-1] + 1] for key, value in self.episode_data["test"].items() if key in ("frames", "actions")}
        return {"track": {**episode, "steps": steps, "labels": [f"{t * DT:g} s" for t in steps]}}
