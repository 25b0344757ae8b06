"""The PyBullet line-tracer world and its dataset cache (tiny configurations, a few seconds each)."""

from __future__ import annotations

import json
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import assert_same
from data import cache, episodes
from data.linetracer import policy as linetracer_policy, scene as linetracer_scene
from data.datamodule import SPLITS
from data.linetracer import LineTracerDataModule

pytestmark = pytest.mark.xdist_group("test_linetracer")  # its module fixtures are made once: one pytest-xdist worker runs the whole file

ROOT = Path(__file__).resolve().parents[1]

TINY = dict(
    height=8, width=12, seq_len=6, stride=4, batch_size=2, episode_length=20,
    episodes={"train": 2, "val": 1, "test": 1}, supersample=2, workers=1, seed=3,
)


def tiny(cache_dir, **overrides) -> LineTracerDataModule:
    return LineTracerDataModule(cache_dir=str(cache_dir), **{**TINY, **overrides})


@pytest.fixture(scope="module")
def generated(tmp_path_factory) -> LineTracerDataModule:
    module = tiny(tmp_path_factory.mktemp("cache"))
    module.setup()
    return module


def test_shapes_ranges_and_attributes(generated):
    windows = (TINY["episode_length"] - TINY["seq_len"]) // TINY["stride"] + 1
    assert generated.channels == 1 and generated.action_dim == 2 and generated.dt == 0.02
    for split, count in TINY["episodes"].items():
        data = generated.splits[split]
        n = count * windows
        assert generated.num_sequences[split] == n
        assert data["frames"].shape == (n, TINY["seq_len"], 1, 8, 12)
        assert data["actions"].shape == (n, TINY["seq_len"], 2)
        assert data["cf_actions"].shape == (n, 2)
        assert data["cf_frames"].shape == (n, 1, 8, 12)
        assert all(value.dtype == torch.float32 for value in data.values())
        for key in ("frames", "cf_frames"):
            assert data[key].min() >= 0 and data[key].max() <= 1
        assert data["actions"].abs().max() <= 1 and data["cf_actions"].abs().max() <= 1


def test_line_is_visible_and_anti_aliased(generated):
    frames = generated.splits["train"]["frames"].flatten(0, 1)  # [N*T, 1, H, W]
    assert frames.amax(dim=(1, 2, 3)).min() > 0.5, "every frame shows the line"
    assert frames.std(dim=(1, 2, 3)).min() > 0.1, "no frame is constant"
    grey = (frames > 0.05) & (frames < 0.95)
    assert grey.any(), "supersampling gives grey edges"


def test_windows_cut_episodes_in_time_order(generated):
    episodes, data = generated.episode_data["train"], generated.splits["train"]
    stride, seq_len = TINY["stride"], TINY["seq_len"]
    assert torch.equal(data["frames"][1], episodes["frames"][0, stride : stride + seq_len])
    assert torch.equal(data["actions"][1], episodes["actions"][0, stride : stride + seq_len])


def test_counterfactual_frames_follow_another_action(generated, tmp_path, monkeypatch):
    data = generated.splits["test"]
    shift = data["cf_actions"] - data["actions"][:, -2]
    assert (shift.abs().sum(dim=1) > 0.2).all(), "the counterfactual action is clearly different"
    inside = (data["cf_actions"].abs() < 1).all(dim=1)  # not clipped
    assert torch.allclose(shift[inside, 0], -shift[inside, 1]), "it changes the turn, not the speed"
    change = (data["cf_frames"] - data["frames"][:, -1]).abs().mean(dim=(1, 2, 3))
    assert (change > 0).all() and change.mean() > 0.005
    # The same probe given the factual a_{T-2} in place of the counterfactual one replays x_{T-1}
    # bit for bit, and the probes leave the factual episodes as they were.
    monkeypatch.setattr(linetracer_policy, "counterfactual", lambda action, shift, rng: action)
    factual = tiny(tmp_path)
    factual.setup()
    replay = factual.splits["test"]
    assert torch.equal(replay["frames"], data["frames"]) and torch.equal(replay["actions"], data["actions"])
    assert torch.equal(replay["cf_actions"], replay["actions"][:, -2])
    assert torch.equal(replay["cf_frames"], replay["frames"][:, -1]), "probing with a_{T-2} does not give x_{T-1}"


def test_probe_with_the_factual_action_replays_it_exactly():
    track = linetracer_scene.Track.random("ellipse", np.random.default_rng(0))
    with linetracer_scene.Simulator(8, 12, 2) as sim:
        sim.reset(track, *track.points[0], 0.0)
        action = np.array([0.5, 0.3])
        for _ in range(3):
            sim.step(action)
        probed = sim.probe(action)
        sim.step(action)
        assert np.array_equal(probed, sim.render())


def test_same_seed_same_bytes_whatever_the_workers(tmp_path):
    one, two = tiny(tmp_path / "one", workers=1), tiny(tmp_path / "two", workers=2)
    one.setup(), two.setup()
    for split in one.splits:
        assert_same(one.splits[split], two.splits[split])
    assert one.data_hash == two.data_hash
    other = tiny(tmp_path / "other", seed=4)
    assert other.data_hash != one.data_hash


def test_splits_use_different_tracks(generated):
    # Episodes are seeded from (split seed, index): the splits' seeds, as their cache entries record them, differ.
    manifests = [json.loads(path.read_text())["settings"] for path in Path(generated.cache_dir).glob("*.json")]
    seeds = {manifest["split"]: manifest["seed"] for manifest in manifests}
    assert len(manifests) == 3 and sorted(seeds) == sorted(SPLITS) and len(set(seeds.values())) == 3, seeds
    # No window (frames and actions together) and no whole episode of one split occurs in another.
    for left in SPLITS:
        for right in SPLITS:
            if left == right:
                continue
            for key, data in (("window", generated.splits), ("episode", generated.episode_data)):
                others = {f.numpy().tobytes() + a.numpy().tobytes() for f, a in zip(data[right]["frames"], data[right]["actions"])}
                for index, (f, a) in enumerate(zip(data[left]["frames"], data[left]["actions"])):
                    assert f.numpy().tobytes() + a.numpy().tobytes() not in others, f"{left} {key} {index} is also in {right}"


def test_second_setup_loads_the_cache(tmp_path, monkeypatch):
    first = tiny(tmp_path)
    first.setup()
    manifests = sorted(tmp_path.glob("*.json"))
    assert len(manifests) == 3
    manifest = json.loads(manifests[0].read_text())
    assert manifest["settings"]["pybullet"] and len(manifest["sha256"]) == 64 and manifest["shapes"]["frames"][2:] == [1, 8, 12]

    def fail(*args, **kwargs):
        raise AssertionError("regenerated although the cache is valid")

    monkeypatch.setattr(episodes, "run_episodes", fail)
    second = tiny(tmp_path, workers=2)  # workers does not change the data, so not the cache key
    with warnings.catch_warnings():
        warnings.simplefilter("error", cache.CacheWarning)
        second.setup()
    assert first.data_hash == second.data_hash


def test_parallel_setups_generate_each_entry_once(tmp_path):
    """Two processes (two jobs of a sweep) set up the same new dataset at once: one generates
    each split, the other waits for its lock and loads it, without a warning."""
    script = (
        "import logging, sys, warnings; logging.basicConfig(level=logging.INFO, stream=sys.stdout); "
        "warnings.simplefilter('error'); sys.path.insert(0, 'tests'); from test_linetracer import tiny; tiny(sys.argv[1]).setup()"
    )
    jobs = [subprocess.Popen([sys.executable, "-c", script, str(tmp_path)], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in range(2)]
    outputs = [job.communicate(timeout=120) for job in jobs]
    assert all(job.returncode == 0 for job in jobs), [stderr[-2000:] for _, stderr in outputs]
    logs = "".join(stdout for stdout, _ in outputs)
    assert logs.count(": generated in") == 3 and logs.count(": loaded") == 3, logs


def test_a_changed_setting_or_simulator_misses_the_cache(tmp_path, monkeypatch):
    tiny(tmp_path).setup()
    tiny(tmp_path, noise_std=0.1).setup()
    assert len(list(tmp_path.glob("*.json"))) == 6
    monkeypatch.setattr(episodes, "source_hash", lambda paths: "edited")
    tiny(tmp_path).setup()
    assert len(list(tmp_path.glob("*.json"))) == 9


def test_corrupt_cache_is_reported_and_regenerated(tmp_path):
    first = tiny(tmp_path)
    first.setup()
    path = next(tmp_path.glob("linetracer-train-*.pt"))
    payload = bytearray(path.read_bytes())
    payload[len(payload) // 2] ^= 0xFF
    path.write_bytes(bytes(payload))
    second = tiny(tmp_path)
    with pytest.warns(cache.CacheWarning, match="checksum mismatch"):
        second.setup()
    assert first.data_hash == second.data_hash
    with warnings.catch_warnings():
        warnings.simplefilter("error", cache.CacheWarning)
        tiny(tmp_path).setup()  # the regenerated entry is valid again


def test_interrupted_write_leaves_nothing_that_looks_complete(tmp_path, monkeypatch):
    def interrupt(*args):
        raise KeyboardInterrupt

    monkeypatch.setattr(cache.os, "replace", interrupt)
    with pytest.raises(KeyboardInterrupt):
        cache.save(tmp_path, "entry", {"x": torch.zeros(3)}, {"a": 1})
    assert list(tmp_path.iterdir()) == []
    monkeypatch.undo()
    cache.save(tmp_path, "entry", {"x": torch.zeros(3)}, {"a": 1})
    (tmp_path / "entry.json").unlink()  # as if killed between the data and the manifest
    with pytest.warns(cache.CacheWarning, match="no manifest"):
        assert cache.load(tmp_path, "entry", {"a": 1}) is None


def test_example_sequence_is_the_papers_figure_9(tmp_path):
    module = tiny(tmp_path, episode_length=141, stride=45, episodes={"train": 1, "val": 1, "test": 1}, batch_size=1)
    example = module.example_sequences()["track"]
    assert example["steps"] == [0, 40, 80, 120, 140]
    assert example["labels"] == ["0 s", "0.8 s", "1.6 s", "2.4 s", "2.8 s"]
    assert example["frames"].shape == (141, 1, 8, 12) and example["actions"].shape == (141, 2)
    assert torch.equal(example["frames"][:6], module.splits["test"]["frames"][0])


@pytest.mark.parametrize(
    "key, value",
    [
        ("supersample", 0),
        ("workers", 0),
        ("stride", 0),
        ("episode_length", 5),
        ("noise_std", -0.1),
        ("noise_corr", 1.0),
        ("cf_shift", 0.0),
        ("tracks", ["square"]),
        ("episodes", {"train": 2, "val": 1}),
        ("episodes.val", {"train": 2, "val": 0, "test": 1}),
        ("episodes.train", {"train": 1, "val": 1, "test": 1}),  # 4 windows < batch_size 8
    ],
)
def test_bad_inputs_name_their_key(tmp_path, key, value):
    overrides = {key.split(".")[0]: value}
    if key == "episodes.train":
        overrides["batch_size"] = 8
    with pytest.raises(ValueError, match=rf"^{key}="):
        tiny(tmp_path, **overrides)


def test_unwritable_cache_dir_says_how_to_fix_it(tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    with pytest.raises(ValueError, match=r"^cache_dir=.*set cache_dir to a folder you can write to"):
        tiny(blocker / "cache").setup()


@pytest.mark.parametrize("world", ["linetracer", "push"])
def test_data_package_does_not_import_the_harness(world):
    code = f"import sys, data.{world}; sys.exit(any(m == 'bench' or m.startswith('bench.') for m in sys.modules))"
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0
