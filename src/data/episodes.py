"""What the simulated worlds share: episodes run in worker processes, cut into windows, cached.

A simulated world (the line tracer, the push arm) is a `run_episode(settings, seed)` function that
drives one episode and returns numpy arrays, [L, ...] per frame and [P, ...] per counterfactual
probe, and an `EpisodeDataModule` subclass that says which settings change the data. This module
runs the episodes of a split in `workers` processes (bit-identical for a seed whatever their
number: each episode is seeded from (split seed, episode index) and results are kept in order),
caches the whole episodes through data/cache.py (atomic, locked, keyed by every setting, the
PyBullet version and a hash of the world's source files) and cuts them into windows.
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import logging
import multiprocessing
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pybullet
import torch
from tqdm import tqdm

from data import SettingError, cache
from data.datamodule import SPLITS, SequenceDataModule

log = logging.getLogger(__name__)

Episode = dict[str, np.ndarray]


def positive_int(name: str, value) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise SettingError(f"{name}={value!r} is invalid: use an integer, 1 or more")
    return value


def _run_job(job: tuple[Callable, object, tuple[int, int]]) -> Episode:
    run_episode, settings, seed = job
    return run_episode(settings, seed)


def run_episodes(run_episode: Callable, settings, seeds: list[tuple[int, int]], workers: int, desc: str) -> dict[str, torch.Tensor]:
    """Run `run_episode(settings, seed)` for each seed in `workers` processes (in this one if 1) and
    stack the results: [E, ...] per key."""
    jobs = [(run_episode, settings, seed) for seed in seeds]
    results = []
    with tqdm(total=len(jobs) * settings.length, unit="frame", desc=desc, dynamic_ncols=True) as bar:
        if workers == 1:
            for job in jobs:
                results.append(_run_job(job))
                bar.update(settings.length)
        else:
            # fork: the workers need only numpy and pybullet, and re-importing torch and
            # lightning in every spawned process would cost seconds.
            method = "fork" if "fork" in multiprocessing.get_all_start_methods() else "spawn"
            with multiprocessing.get_context(method).Pool(min(workers, len(jobs))) as pool:
                for episode in pool.imap(_run_job, jobs):  # in order: the result does not depend on `workers`
                    results.append(episode)
                    bar.update(settings.length)
    return {key: torch.from_numpy(np.stack([episode[key] for episode in results])) for key in results[0]}


def windows(episodes: dict[str, torch.Tensor], seq_len: int, stride: int) -> dict[str, torch.Tensor]:
    """Cut [E, L, ...] episodes into [E * W, seq_len, ...] windows starting every `stride` frames.

    Keys starting with `cf_` hold one entry per window already ([E, W, ...]) and are flattened.
    """
    count, length = episodes["frames"].shape[:2]
    starts = torch.arange(0, length - seq_len + 1, stride)
    index = starts[:, None] + torch.arange(seq_len)  # [W, T]
    rows = count * len(starts)
    return {
        key: value.reshape(rows, *value.shape[2:]) if key.startswith("cf_") else value[:, index].reshape(rows, seq_len, *value.shape[2:])
        for key, value in episodes.items()
    }


def source_hash(paths: Sequence[Path]) -> str:
    """Hash of the code and assets that generate the data: any change to them misses old caches."""
    digest = hashlib.sha256()
    for path in (Path(__file__), *paths):
        digest.update(path.read_bytes())
    return digest.hexdigest()[:16]


class EpisodeDataModule(SequenceDataModule):
    """Windows of simulated episodes; every split is whole episodes of its own.

    `episodes` gives the number of episodes per split, each `episode_length` frames long, cut into
    windows of `seq_len` frames every `stride` frames, rendered `supersample` times larger and
    box-averaged down, the policy's commands with AR(1) noise (`noise_std`, `noise_corr`). Every window carries a counterfactual
    (cf_actions, cf_frames) for its last step: the world records one at each step in `probes()`.
    Subclasses set `world` (the cache's name for it), `sources` (the files that generate the data)
    and `run_episode` (a module-level function, as a staticmethod), and implement `episode_settings()`.
    """

    world: str
    sources: tuple[Path, ...]
    run_episode: Callable

    def __init__(
        self,
        height: int,
        width: int,
        seq_len: int,
        batch_size: int,
        episodes: Mapping[str, int],
        episode_length: int,
        stride: int,
        supersample: int,
        noise_std: float,
        noise_corr: float,
        cache_dir: str,
        workers: int,
        seed: int,
        loader_workers: int,
    ):
        self.supersample = positive_int("supersample", supersample)  # renders supersample x larger, box-averaged down
        if not noise_std >= 0:  # the controllers' AR(1) exploration noise
            raise SettingError(f"noise_std={noise_std} is invalid: use 0 or more (action units)")
        if not 0 <= noise_corr < 1:
            raise SettingError(f"noise_corr={noise_corr} is invalid: use a correlation in [0, 1)")
        self.noise_std, self.noise_corr = float(noise_std), float(noise_corr)
        episodes = dict(episodes)
        if set(episodes) != set(SPLITS):
            raise SettingError(f"episodes={episodes} is invalid: give a count for each of {', '.join(SPLITS)}")
        for split in SPLITS:
            positive_int(f"episodes.{split}", episodes[split])
        self.workers = positive_int("workers", workers)
        self.stride = positive_int("stride", stride)
        self.episode_length = positive_int("episode_length", episode_length)
        if episode_length < seq_len:
            raise SettingError(f"episode_length={episode_length} is shorter than seq_len={seq_len}: an episode must hold a window")
        self.windows_per_episode = (episode_length - seq_len) // stride + 1
        train_windows = episodes["train"] * self.windows_per_episode
        if train_windows < batch_size:
            raise SettingError(
                f"episodes.train={episodes['train']} gives {train_windows} training windows, fewer than "
                f"batch_size={batch_size}: raise episodes.train or episode_length, or lower stride or batch_size"
            )
        super().__init__(
            height=height, width=width, seq_len=seq_len, batch_size=batch_size,
            num_sequences={split: count * self.windows_per_episode for split, count in episodes.items()},
            seed=seed, loader_workers=loader_workers,
        )
        self.episodes = episodes
        self.cache_dir = cache_dir
        self.episode_data: dict[str, dict[str, torch.Tensor]] = {}  # split -> whole episodes, [E, L, ...]

    def probes(self) -> tuple[int, ...]:
        """Steps t whose counterfactual x_{t+1} is recorded: window w ends at frame
        w * stride + seq_len - 1, which a_{that - 1} makes."""
        return tuple(w * self.stride + self.seq_len - 2 for w in range(self.windows_per_episode))

    def episode_settings(self):
        """What an episode's data depends on besides its seed: a frozen dataclass with `length`
        and `probes` fields (a picklable argument of `run_episode`)."""
        raise NotImplementedError

    def cache_settings(self, split: str, seed: int) -> dict:
        """Everything that changes a split's data: its cache entry is keyed by this."""
        settings = asdict(self.episode_settings())
        settings.pop("probes")  # follows from seq_len, stride and length
        return {
            "world": self.world, "source": source_hash(self.sources), "pybullet": importlib.metadata.version("pybullet"),
            "split": split, "seed": seed, "episodes": self.episodes[split],
            "seq_len": self.seq_len, "stride": self.stride, **settings,
        }

    def generate(self, split: str, seed: int) -> dict[str, torch.Tensor]:
        settings = self.cache_settings(split, seed)
        name = f"{self.world}-{split}-{cache.settings_key(settings)}"
        with cache.locked(self.cache_dir, name):  # parallel jobs generate an entry once
            tensors = cache.load(self.cache_dir, name, settings)  # whole episodes, [E, L, ...]
            if tensors is None:
                cache.ensure_writable(self.cache_dir)  # before spending the time to generate
                started = time.perf_counter()
                seeds = [(seed, index) for index in range(self.episodes[split])]
                tensors = run_episodes(self.run_episode, self.episode_settings(), seeds, self.workers, desc=f"{self.world} {split}")
                info = {"generation_s": round(time.perf_counter() - started, 2), "workers": self.workers}
                cache.save(self.cache_dir, name, tensors, settings, info)
                log.info("%s %s: generated in %.1f s and cached as %s/%s.pt", self.world, split, info["generation_s"], self.cache_dir, name)
            else:
                log.info("%s %s: loaded %s/%s.pt", self.world, split, self.cache_dir, name)
        self.episode_data[split] = tensors
        return windows(tensors, self.seq_len, self.stride)


class BulletScene:
    """A PyBullet world in DIRECT mode (headless) that renders `height` x `width` frames, drawn
    `supersample` times larger and box-averaged down. A world's Simulator subclasses it with its
    `reset`, `step` and `render`. Use as a context manager: it owns a physics client."""

    def __init__(self, height: int, width: int, supersample: int):
        self.height, self.width, self.supersample = height, width, supersample
        self.client = pybullet.connect(pybullet.DIRECT)

    def __enter__(self):
        return self

    def __exit__(self, *exc_info) -> None:
        pybullet.disconnect(self.client)

    def probe(self, action: np.ndarray) -> np.ndarray:
        """The frame that `action` would produce from the current state, which is left unchanged."""
        state = pybullet.saveState(physicsClientId=self.client)
        self.step(action)
        frame = self.render()
        pybullet.restoreState(state, physicsClientId=self.client)
        pybullet.removeState(state, physicsClientId=self.client)
        return frame


class BulletSimulator:
    """A PyBullet world as a control Simulator (data/control.py): acts through the world's own
    `step`, saves and restores PyBullet's in-memory states; a world adds `observe` and `distance`."""

    def __init__(self, sim):
        self.sim = sim

    def act(self, action: torch.Tensor) -> None:
        self.sim.step(action.numpy())

    def save(self) -> int:
        return pybullet.saveState(physicsClientId=self.sim.client)

    def restore(self, saved: int) -> None:
        """Back to `saved`, which is then freed: each saved state is restored once."""
        pybullet.restoreState(saved, physicsClientId=self.sim.client)
        pybullet.removeState(saved, physicsClientId=self.sim.client)

    def close(self) -> None:
        """Disconnect the client (a line-tracer episode's holds about 75 MB: its floor's texture)."""
        self.sim.__exit__(None, None, None)


def cut(client: int, recording: dict[str, list], found: int, context: int, horizon: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """A PyBullet world's played episode (`recording`: per step its saved `states`, `frames` and
    `actions`) cut at step `found`: the simulator restored to it, the other states freed; returns
    the context frames x_{found-c+1}..x_found, the actions between them and the goal frame
    x_{found+horizon}."""
    pybullet.restoreState(recording["states"][found], physicsClientId=client)
    for state in recording["states"]:
        pybullet.removeState(state, physicsClientId=client)
    frames = recording["frames"]
    window = torch.from_numpy(np.stack(frames[found - context + 1 : found + 1]))
    past = np.asarray(recording["actions"][found - context + 1 : found], dtype=np.float32).reshape(context - 1, -1)
    return window, torch.from_numpy(past), torch.from_numpy(frames[found + horizon])
