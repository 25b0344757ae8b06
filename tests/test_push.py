"""The PyBullet push world: an arm pushing objects, RGB frames, contact flags (tiny configurations)."""

from __future__ import annotations

import warnings

import numpy as np
import pybullet
import pytest
import torch
from mlflow.tracking import MlflowClient
from PIL import Image

from data import cache, episodes
from data.push import policy as push_policy, scene as push_scene
from data.datamodule import split_seed
from data.push import PushDataModule
from conftest import assert_same, run_cli

pytestmark = pytest.mark.xdist_group("test_push")  # its module fixtures are made once: one pytest-xdist worker runs the whole file

TINY = dict(
    height=16, width=16, seq_len=6, stride=4, batch_size=2, episode_length=30,
    episodes={"train": 2, "val": 1, "test": 1}, supersample=2, workers=1, seed=3,
)


def tiny(cache_dir, **overrides) -> PushDataModule:
    return PushDataModule(cache_dir=str(cache_dir), **{**TINY, **overrides})


@pytest.fixture(scope="module")
def generated(tmp_path_factory) -> PushDataModule:
    module = tiny(tmp_path_factory.mktemp("cache"))
    module.setup()
    return module


def test_shapes_ranges_and_colour(generated):
    windows = (TINY["episode_length"] - TINY["seq_len"]) // TINY["stride"] + 1
    assert generated.channels == 3 and generated.action_dim == 2 and generated.dt == 0.1
    for split, count in TINY["episodes"].items():
        data, n, t = generated.splits[split], count * windows, TINY["seq_len"]
        assert data["frames"].shape == (n, t, 3, 16, 16) and data["cf_frames"].shape == (n, 3, 16, 16)
        assert data["actions"].shape == (n, t, 2) and data["cf_actions"].shape == (n, 2)
        for subset in ("subset/contact", "subset/moved"):
            assert data[subset].shape == (n, t) and data[subset].dtype == torch.bool
        for key in ("frames", "cf_frames"):
            assert data[key].min() >= 0 and data[key].max() <= 1
        assert data["actions"].abs().max() <= 1 and data["cf_actions"].abs().max() <= 1
    frames = generated.splits["train"]["frames"]
    spread = frames.amax(dim=2) - frames.amin(dim=2)  # per pixel, across R, G, B
    assert (spread.flatten(2).amax(-1) > 0.5).all(), "every frame shows a coloured object"
    assert (frames[:, 1:] != frames[:, :-1]).any(dim=(2, 3, 4)).float().mean() > 0.9, "the arm moves"
    assert sorted(generated.subsets) == ["contact", "moved"]


def test_contact_flags_mark_the_frames_a_push_made(generated):
    contact = generated.episode_data["train"]["subset/contact"]
    assert not contact[:, 0].any(), "x_0 was made by no step"
    assert 0.1 < generated.contact_share() < 0.9
    # In the simulator: the tip driven into a box touches it and moves it; in free space it does not.
    thing = push_scene.Thing("box", 0.03, push_scene.COLOURS[0], 0.3)
    with push_scene.Simulator(16, 16, 1) as sim:
        sim.reset([thing], np.array([[0.0, 0.0]]), np.array([0.0]), np.array([-0.11, 0.0]))  # 6.5 cm apart
        start = sim.positions()[0]
        touched = [sim.step(np.array([1.0, 0.0])) for _ in range(5)]  # 3 cm a step
        assert touched == [False, False, True, True, True], "a steady push: in touch from the third step on"
        assert sim.positions()[0, 0] > start[0] + 0.08, "the box was pushed along +x"
        sim.reset([thing], np.array([[0.1, 0.1]]), np.array([0.0]), np.array([-0.1, -0.1]))
        assert not any(sim.step(np.array([0.0, -1.0])) for _ in range(3)), "no object below the tip's path"


def test_moved_flags_mark_the_frames_in_which_a_step_moved_an_object(generated, tmp_path, monkeypatch):
    """subset/moved[t + 1] is exactly: step t moved an object seen in the frame (centre within
    +-VIEW/2 before or after) by more than MOVED in the table plane. The objects' positions are
    recorded here around every step of the episodes (not reset's settling steps, not the probes)."""
    steps, busy = [], []  # steps: per episode, (before, after) of each step
    step, reset, probe = push_scene.Simulator.step, push_scene.Simulator.reset, push_scene.Simulator.probe

    def recorded_step(self, action):
        before = self.positions()
        touched = step(self, action)
        if not busy:
            steps[-1].append((before, self.positions()))
        return touched

    def unrecorded(method, new_episode=False):
        def run(self, *args):
            busy.append(True)
            try:
                return method(self, *args)
            finally:
                busy.pop()
                if new_episode:
                    steps.append([])
        return run

    monkeypatch.setattr(push_scene.Simulator, "step", recorded_step)
    monkeypatch.setattr(push_scene.Simulator, "reset", unrecorded(reset, new_episode=True))
    monkeypatch.setattr(push_scene.Simulator, "probe", unrecorded(probe))
    module = tiny(tmp_path)  # workers=1: the episodes run in this process
    module.setup()
    flags = torch.cat([module.episode_data[split]["subset/moved"] for split in ("train", "val", "test")]).numpy()
    assert len(steps) == len(flags) and all(len(episode) == TINY["episode_length"] for episode in steps)
    expected = np.zeros_like(flags)
    for e, episode in enumerate(steps):
        for t, (before, after) in enumerate(episode[:-1]):  # step t makes x_{t+1}; the last makes no frame
            seen = (np.abs(before) <= push_scene.VIEW / 2).all(axis=1) | (np.abs(after) <= push_scene.VIEW / 2).all(axis=1)
            expected[e, t + 1] = bool((np.linalg.norm(after - before, axis=1)[seen] > push_scene.MOVED).any())
    assert expected.any() and not expected.all()
    assert np.array_equal(flags, expected), f"{(flags != expected).sum()} of {flags.size} flags differ"
    for split in module.splits:  # recording changed nothing
        assert_same(module.splits[split], generated.splits[split])
    assert 0.1 < generated.moved_share() < 0.9
    assert generated.moved_share("test") == float(torch.from_numpy(expected[-1:, 1:]).float().mean())


def test_moved_and_contact_are_different_subsets():
    """Neither holds the other: a touch in passing moves nothing, and an object sliding on after a
    push moves with no touch (12% and 3% of the default world's frames at seed 0)."""
    thing = push_scene.Thing("box", 0.03, push_scene.COLOURS[0], 0.3)
    with push_scene.Simulator(16, 16, 1) as sim:
        sim.reset([thing], np.array([[0.0, 0.0]]), np.array([0.0]), np.array([-0.046, -0.09]))  # 1 mm from the box's side
        grazes = []
        for _ in range(6):  # the tip slides past the box along +y
            before = sim.positions()
            grazes.append((sim.step(np.array([0.0, 1.0])), push_scene.displacement(before, sim.positions())))
        assert any(touched for touched, _ in grazes), "it touches the box"
        assert max(moved for _, moved in grazes) < push_scene.MOVED / 10, "and moves it by less than a tenth of MOVED"
        sim.reset([thing], np.array([[0.0, 0.0]]), np.array([0.0]), np.array([-0.1, -0.1]))
        pybullet.resetBaseVelocity(sim.objects[0], [0.5, 0.0, 0.0], physicsClientId=sim.client)  # flung by a push
        before = sim.positions()
        assert not sim.step(np.zeros(2)), "the tip stands still, away from the box"
        assert push_scene.displacement(before, sim.positions()) > 3 * push_scene.MOVED, "the box slides on"
    assert push_scene.displacement(np.array([[0.25, 0.0], [0.0, 0.0]]), np.array([[0.35, 0.0], [0.0, 0.001]])) == pytest.approx(0.001), "out of view: not counted"


@pytest.mark.parametrize("count", [3, push_scene.MAX_OBJECTS])
def test_objects_are_placed_apart_inside_the_tray(count):
    # Seed 567 with 3 objects puts the first two where the third has no room (placed again, not a hang).
    for seed in (*range(50), 567):
        things, positions, _, tip = push_scene.place(count, np.random.default_rng(seed))
        circles = [*zip(positions, [thing.radius for thing in things]), (tip, push_scene.PUSHER_RADIUS)]
        for i, (centre, radius) in enumerate(circles):
            assert np.abs(centre).max() + radius <= push_scene.TRAY, (seed, i)
            assert all(np.linalg.norm(centre - other) > radius + r for other, r in circles[:i]), (seed, i)
        assert len({thing.colour for thing in things}) == count


def test_the_action_moves_the_tip_as_commanded():
    with push_scene.Simulator(16, 16, 1) as sim:
        sim.reset([push_scene.Thing("cylinder", 0.03, push_scene.COLOURS[1], 0.3)], np.array([[0.12, 0.12]]), np.array([0.0]), np.array([-0.05, -0.05]))
        start = sim.tip()
        sim.step(np.array([0.5, -1.0]))
        moved = (sim.tip() - start) / push_scene.MAX_STEP
        assert np.allclose(moved, [0.5, -1.0], atol=0.15), moved
        pixel = push_scene.pixels(sim.tip(), 16, 16)
        assert 0 <= pixel[0] < 16 and 0 <= pixel[1] < 16


def test_counterfactual_is_the_action_turned_and_its_frame_differs(generated):
    data = generated.splits["test"]
    factual, other = data["actions"][:, -2], data["cf_actions"]
    inside = (other.abs() < 1).all(dim=1) & (factual.norm(dim=1) > 0.1)
    assert inside.any()
    dot = (factual * other).sum(dim=1)
    assert torch.allclose(dot[inside], torch.zeros_like(dot[inside]), atol=1e-5), "turned by 90 degrees"
    assert torch.allclose(other[inside].norm(dim=1), factual[inside].norm(dim=1), atol=1e-5), "of the same length"
    change = (data["cf_frames"] - data["frames"][:, -1]).abs().mean(dim=(1, 2, 3))
    assert change[inside].min() > 0


def test_the_factual_probe_reproduces_the_next_frame_bit_for_bit(generated, tmp_path, monkeypatch):
    monkeypatch.setattr(push_policy, "counterfactual", lambda action, angle, rng: action)
    factual = tiny(tmp_path)
    factual.setup()
    for split in factual.splits:
        replay, data = factual.splits[split], generated.splits[split]
        assert torch.equal(replay["frames"], data["frames"]) and torch.equal(replay["actions"], data["actions"])
        assert torch.equal(replay["cf_actions"], replay["actions"][:, -2])
        assert torch.equal(replay["cf_frames"], replay["frames"][:, -1]), f"{split}: probing with a_(T-2) does not give x_(T-1)"


def test_same_seed_same_bytes_whatever_the_workers(tmp_path):
    one, two = tiny(tmp_path / "one", workers=1), tiny(tmp_path / "two", workers=2)
    one.setup(), two.setup()
    for split in one.splits:
        assert_same(one.splits[split], two.splits[split])
    assert one.data_hash == two.data_hash
    assert tiny(tmp_path / "other", seed=4).data_hash != one.data_hash


def test_the_cache_is_reused_and_a_corrupt_entry_regenerated(tmp_path, monkeypatch):
    first = tiny(tmp_path)
    first.setup()
    assert len(list(tmp_path.glob("push-*.json"))) == 3

    def fail(*args, **kwargs):
        raise AssertionError("regenerated although the cache is valid")

    with monkeypatch.context() as patch:
        patch.setattr(episodes, "run_episodes", fail)
        second = tiny(tmp_path, workers=2)
        with warnings.catch_warnings():
            warnings.simplefilter("error", cache.CacheWarning)
            second.setup()
    assert first.data_hash == second.data_hash
    path = next(tmp_path.glob("push-test-*.pt"))
    payload = bytearray(path.read_bytes())
    payload[len(payload) // 2] ^= 0xFF
    path.write_bytes(bytes(payload))
    with pytest.warns(cache.CacheWarning, match="checksum mismatch"):
        third = tiny(tmp_path)
        third.setup()
    assert third.data_hash == first.data_hash
    tiny(tmp_path, objects=2).setup()  # another setting is another entry
    assert len(list(tmp_path.glob("push-*.json"))) == 6


def test_example_has_arrows_from_the_tip(generated):
    example = generated.example_sequences()["push"]
    assert example["frames"].shape == (6, 3, 16, 16) and example["arrows"].shape == (6, 4)
    assert torch.equal(example["frames"], generated.splits["test"]["frames"][0])
    tip = generated.episode_data["test"]["tip"][0, :6]
    assert torch.equal(example["arrows"][:, :2], tip)
    scale = 16 / push_scene.VIEW * push_scene.MAX_STEP
    assert torch.allclose(example["arrows"][:, 2], example["actions"][:, 0] * scale)
    assert torch.allclose(example["arrows"][:, 3], -example["actions"][:, 1] * scale), "image rows run down, y runs up"


@pytest.mark.parametrize(
    "key, value",
    [
        ("channels", 1),
        ("height", 24),
        ("objects", 0),
        ("objects", 7),
        ("supersample", 0),
        ("noise_corr", 1.0),
        ("switch_prob", 1.5),
        ("cf_angle", 0),
        ("episode_length", 4),
    ],
)
def test_bad_settings_name_their_key(tmp_path, key, value):
    with pytest.raises(ValueError, match=rf"^{key}=") as error:
        tiny(tmp_path, **{key: value})
    assert "\n" not in str(error.value)


TINY_RUN = [
    "data=push", "data.height=16", "data.width=16", "data.episode_length=20", "data.stride=5", "data.supersample=1",
    "data.episodes={train: 2, val: 1, test: 1}", "data.batch_size=2", "data.workers=1",
    "trainer.max_steps=2", "trainer.limit_val_batches=1", "trainer.enable_progress_bar=false",
]


@pytest.mark.parametrize("model", ["afa", "convlstm_concat"])
def test_a_run_on_the_push_world_logs_the_contact_error_and_colour_strips(workdir, model):
    result = run_cli([f"model={model}", *TINY_RUN], workdir)
    assert result.returncode == 0, result.stderr[-3000:]
    client = MlflowClient(f"sqlite:///{workdir / 'mlflow.db'}")
    [run] = client.search_runs([experiment.experiment_id for experiment in client.search_experiments()])
    metrics = run.data.metrics
    for key in ("test/mse", "test/mse_contact", "test/mse_moved", "baseline/copylast_mse_moved", "baseline/copylast_mse", "cf/mse", "cf/sensitivity", "rollout/mse"):
        assert key in metrics, key
    assert metrics["test/mse_contact"] != metrics["test/mse"]
    channels = run.data.params.get("model.stack_sizes", run.data.params.get("model.channels"))
    assert run.data.params["data.channels"] == "3" and channels in ("[3, 16]", "3"), "the model's input channels follow the data"
    assert "in place of the recorded real-robot video" in run.data.params["deviation.data.1"], "the world declares what it stands in for"
    strip = np.asarray(Image.open(client.download_artifacts(run.info.run_id, "frames/predictions.png", str(workdir))).convert("RGB"))
    assert np.abs(strip[..., 0].astype(int) - strip[..., 2]).max() > 100, "frames drawn in colour"


def test_no_object_leaves_the_tray():
    """The servos are force-limited (push_scene.JOINT_FORCE): a push that pins an object against the rim
    stalls instead of squeezing it over. Physics only (no frames), the first 40 training episodes of
    seed 0 as run_episode steps them; with the old 200 N m, 10 of them lost an object."""
    settings = PushDataModule(cache_dir="unused").episode_settings()
    lost = []
    for index in range(40):
        scene_rng, policy_rng, _ = (np.random.default_rng(s) for s in np.random.SeedSequence([split_seed(0, "train"), index]).spawn(3))
        things, positions, yaws, tip = push_scene.place(settings.objects, scene_rng)
        policy = push_policy.Pusher(things, settings.noise_std, settings.noise_corr, settings.switch_prob, policy_rng)
        with push_scene.Simulator(8, 8, 1) as sim:
            sim.reset(things, positions, yaws, tip)
            for _ in range(settings.length):
                sim.step(policy(sim.tip(), sim.positions()))
                if np.abs(sim.positions()).max() > push_scene.TRAY:  # an object's centre beyond the rim's inner face
                    lost.append(index)
                    break
    assert lost == []
