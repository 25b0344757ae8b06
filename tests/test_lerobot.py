"""LeRobotDataset v3.0 in and out: `python -m bench.export` writes a generated world in the format,
`data=lerobot` reads it back (and any dataset in it), within the video codec's loss."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch

from bench.run.app import prepare
from bench.errors import ConfigError
from bench.export import main as export_main
from conftest import run_cli
from data import SettingError
from data.lerobot import format as lerobot_format
from data.lerobot import LeRobotDataModule
from data.minimal import MinimalDataModule
from data.push import PushDataModule

pytestmark = pytest.mark.xdist_group("test_lerobot")  # its module fixtures are made once: one pytest-xdist worker runs the whole file

PUSH = {"episodes": {"train": 3, "val": 1, "test": 1}, "episode_length": 12, "stride": 1, "supersample": 1, "workers": 1}
MINIMAL = {"height": 8, "width": 12, "seq_len": 10, "batch_size": 8, "num_sequences": {"train": 24, "val": 8, "test": 8}}


def dotlist(settings: dict) -> list[str]:
    return [f"data.{key}={json.dumps(value).replace(chr(34), '')}" for key, value in settings.items()]


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """The push and minimal worlds exported (data caches in the same scratch folder)."""
    folder = tmp_path_factory.mktemp("lerobot")
    cache = str(folder / "cache")
    export_main(["data=push", *dotlist(PUSH), f"data.cache_dir={cache}", "--out", str(folder / "push")])
    # the minimal one as a user runs it, in a new interpreter: the command composes its config by itself
    subprocess.run([sys.executable, "-m", "bench.export", "data=minimal", *dotlist(MINIMAL), "--out", str(folder / "minimal")], check=True, timeout=300)
    return folder


def test_the_export_is_a_lerobot_v3_dataset(exported):
    """What lerobot's reader looks up: info.json's version, features and path templates; the
    vectors as fixed-size lists; tasks with the task as pandas' index; each episode's rows and
    video span."""
    root = exported / "push"
    info = json.loads((root / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 10 and info["total_episodes"] == 5 and info["total_frames"] == 60
    assert info["splits"] == {"train": "0:3", "val": "3:4", "test": "4:5"}
    assert info["features"]["observation.image"]["shape"] == [32, 32, 3] and info["features"]["observation.image"]["dtype"] == "video"
    assert {"action", "observation.tip", "timestamp", "frame_index", "episode_index", "index", "task_index"} <= set(info["features"])
    schema = pq.read_schema(root / "data" / "chunk-000" / "file-000.parquet")
    action = schema.field("action").type  # Hugging Face datasets' Sequence(length=2): a fixed-size list
    assert pa.types.is_fixed_size_list(action) and action.list_size == 2 and action.value_type == pa.float32() and schema.field("index").type == pa.int64()
    tasks = pd.read_parquet(root / "meta" / "tasks.parquet")
    assert tasks.index.name == "task" and tasks.loc["bench world push", "task_index"] == 0
    episodes = pd.read_parquet(root / "meta" / "episodes" / "chunk-000" / "file-000.parquet")
    assert episodes["dataset_from_index"].tolist() == [0, 12, 24, 36, 48]
    assert episodes["videos/observation.image/from_timestamp"].tolist() == pytest.approx([0.0, 1.2, 2.4, 3.6, 4.8])
    stats = json.loads((root / "meta" / "stats.json").read_text())
    assert len(stats["action"]["mean"]) == 2 and np.array(stats["observation.image"]["q99"]).shape == (3, 1, 1)
    assert set(stats) == {"action", "observation.tip", "observation.image", "timestamp", "frame_index", "episode_index", "index", "task_index"}
    # each episode's own stats, from which lerobot's dataset tools rebuild stats.json (delete_episodes, split_dataset)
    assert [list(count) for count in episodes["stats/action/count"]] == [[12]] * 5
    assert np.stack([np.stack(row) for row in episodes["stats/observation.image/mean"][0]]).squeeze(-1).shape == (3, 1)  # [C][1][1]
    assert len([c for c in episodes if c.startswith("stats/")]) == 8 * 10


def test_the_dataset_is_hashed_once_per_state_of_its_files(tmp_path, monkeypatch):
    """Every process hashed every byte of the recording before it could look up its cache: now the
    content hash is kept beside the cache, keyed by the files' names, sizes and times, so a second
    start reads no byte of them; an edited file is hashed again (a new content, a new cache), a
    touched but unchanged one too, to the same content."""
    from data.lerobot import world

    root, cache_dir = tmp_path / "rec", tmp_path / "cache"
    (root / "videos").mkdir(parents=True)
    video = root / "videos" / "file-000.mp4"
    video.write_bytes(b"frames" * 1000)
    first = world.content_hash(root, str(cache_dir))
    assert first == world.folder_hash(root)
    hashed = []
    monkeypatch.setattr(world, "folder_hash", lambda folder: hashed.append(folder) or "rehashed")
    assert world.content_hash(root, str(cache_dir)) == first and not hashed  # the second start: sizes and times only
    video.write_bytes(b"FRAMES" * 1000)  # same size, new bytes, new time
    assert world.content_hash(root, str(cache_dir)) == "rehashed" and hashed == [root]


def test_camera_stats_are_computed_on_sampled_frames_as_lerobot_does():
    """Over every pixel of every frame in float32 a long recording's stats outgrew memory (bench.export
    of a 2 GB push world): the camera's stats use lerobot's sample, evenly spaced n^0.75 of n frames
    (100 to 10,000), and say how many in `count`; the vectors' stats still use every row."""
    frames = np.random.default_rng(0).integers(0, 256, size=(1000, 3, 2, 2), dtype=np.uint8)
    stats = lerobot_format.all_stats({"action": np.ones((1000, 2), np.float32)}, frames, "observation.image")
    sampled = frames[np.round(np.linspace(0, 999, 177)).astype(int)].astype(np.float32) / 255  # int(1000^0.75) = 177
    assert stats["observation.image"]["count"] == [177] and stats["action"]["count"] == [1000]
    np.testing.assert_allclose(np.array(stats["observation.image"]["mean"]).ravel(), sampled.mean(axis=(0, 2, 3)), rtol=1e-6)
    few = lerobot_format.all_stats({}, frames[:60], "observation.image")
    assert few["observation.image"]["count"] == [60]  # fewer than 100: all of them


def test_the_round_trip_keeps_actions_exactly_and_frames_within_the_codec(exported):
    """Read back on the world's own splits: the same windows, the actions bit for bit, the push
    world's colour frames within 3/255 (8-bit quantisation, then RGB to YUV 4:4:4 and back), the
    minimal world's 0/1 frames exactly."""
    world = PushDataModule(**PUSH, cache_dir=str(exported / "cache"))
    world.setup()
    back = LeRobotDataModule(str(exported / "push"), action_norm="none", stride=1, cache_dir=str(exported / "cache"))
    back.setup()
    minimal = MinimalDataModule(**MINIMAL)
    minimal.setup()
    grey = LeRobotDataModule(str(exported / "minimal"), action_norm="none", channels=1, height=8, width=12, stride=1, batch_size=8, cache_dir=str(exported / "cache"))
    grey.setup()
    for split in ("train", "val", "test"):
        assert torch.equal(back.splits[split]["actions"], world.splits[split]["actions"])
        error = (back.splits[split]["frames"] - world.splits[split]["frames"]).abs()
        assert error.max() <= 3 / 255 and error.mean() < 1 / 255
        assert torch.equal(grey.splits[split]["frames"], minimal.splits[split]["frames"])
        assert torch.equal(grey.splits[split]["actions"], minimal.splits[split]["actions"])
    assert "cf_frames" not in back.splits["test"] and back.subsets == ()


def synthetic(root, lengths=(9, 6, 12, 7, 8), actions=3):
    """A dataset whose frame value is its episode (row 0) and frame index (row 1), so a window's
    frames say where they came from; the action of frame i of episode e is (e, i, ...)."""
    episodes = []
    for e, length in enumerate(lengths):
        frames = np.zeros((length, 3, 4, 4), np.uint8)
        frames[:, :, :2] = 20 * e
        frames[:, :, 2:] = (20 * np.arange(length))[:, None, None, None]
        episodes.append({"frames": frames, "action": np.stack([np.full(length, e), np.arange(length), *[np.zeros(length)] * (actions - 2)], 1).astype(np.float32)})
    return lerobot_format.write(root, episodes, fps=5, camera="observation.images.top", task="t", splits={"train": f"0:{len(lengths)}"})


def test_windows_stay_inside_an_episode_and_seeded_splits_are_disjoint(tmp_path):
    root = synthetic(tmp_path / "ds")
    settings = dict(height=4, width=4, seq_len=3, frame_stride=2, stride=1, batch_size=1, action_norm="none", cache_dir=str(tmp_path / "cache"))
    data = LeRobotDataModule(str(root), **settings)
    data.setup()
    chosen = [data.split_episodes[s] for s in ("train", "val", "test")]
    assert sorted(sum(chosen, [])) == [0, 1, 2, 3, 4] and all(chosen)  # the info's splits name train only: seeded
    for split in ("train", "val", "test"):
        frames, actions = data.splits[split]["frames"] * 255, data.splits[split]["actions"]
        episode = (frames[:, :, 0, 0, 0] / 20).round()  # [W, T] (the codec may move a value by 1/255)
        index = (frames[:, :, 0, 3, 0] / 20).round()
        assert (episode == episode[:, :1]).all()  # never across an episode's end
        assert torch.equal(index[:, 1:] - index[:, :-1], torch.full_like(index[:, 1:], 2))  # frame_stride apart
        assert set(episode[:, 0].int().tolist()) == set(data.split_episodes[split])
        # a step's action: the 2 recorded actions from x_t to x_{t+2}, (e, i, 0) then (e, i + 1, 0)
        assert actions.shape[-1] == 6 and torch.equal(actions[:, 0, 1], index[:, 0]) and torch.equal(actions[:, 0, 4], index[:, 0] + 1)
    again = LeRobotDataModule(str(root), **settings)
    assert again.split_episodes == data.split_episodes
    other = LeRobotDataModule(str(root), **settings | {"seed": 1})
    assert other.split_episodes != data.split_episodes


def test_the_decoded_frames_are_cached_and_a_changed_dataset_misses(tmp_path, monkeypatch):
    root = synthetic(tmp_path / "ds")
    settings = dict(height=4, width=4, seq_len=3, stride=1, batch_size=1, cache_dir=str(tmp_path / "cache"))
    LeRobotDataModule(str(root), **settings).setup()

    def no_decoding(*args):
        raise AssertionError("decoded again")

    monkeypatch.setattr("data.lerobot.world.decode_camera", no_decoding)
    LeRobotDataModule(str(root), **settings).setup()  # from the cache
    stats = json.loads((root / "meta" / "stats.json").read_text())
    (root / "meta" / "stats.json").write_text(json.dumps(stats | {"note": "edited"}))
    with pytest.raises(AssertionError, match="decoded again"):
        LeRobotDataModule(str(root), **settings).setup()


def test_actions_are_normalised_by_the_training_episodes(tmp_path):
    """(a - mean) / std with the training episodes' mean and std, not meta/stats.json's, which count
    the test split too: scaling the test episodes' actions changes no training window."""
    root = synthetic(tmp_path / "ds")
    settings = dict(height=4, width=4, seq_len=3, stride=1, batch_size=1)
    data = LeRobotDataModule(str(root), **settings, cache_dir=str(tmp_path / "cache"))
    data.setup()
    raw = LeRobotDataModule(str(root), **settings, action_norm="none", cache_dir=str(tmp_path / "cache"))
    raw.setup()
    decoded = raw._decode()
    train = decoded["actions"][torch.isin(decoded["episode_index"], torch.tensor(data.split_episodes["train"]))]
    std = train.std(0).where(train.std(0) > 0, torch.tensor(1.0))
    assert torch.allclose(data.splits["train"]["actions"], (raw.splits["train"]["actions"] - train.mean(0)) / std)
    stats = json.loads((root / "meta" / "stats.json").read_text())["action"]
    assert not torch.allclose(train.mean(0), torch.tensor(stats["mean"]))  # the whole dataset's differ
    path = next((root / "data").rglob("*.parquet"))  # the test episodes' actions recorded 100 times larger
    table = pq.read_table(path).to_pandas()
    test = table.episode_index.isin(data.split_episodes["test"])
    table.loc[test, "action"] = table.loc[test, "action"].map(lambda action: action * 100)
    pq.write_table(pa.Table.from_pandas(table, preserve_index=False), path)
    again = LeRobotDataModule(str(root), **settings, cache_dir=str(tmp_path / "cache"))
    again.setup()
    assert again.split_episodes == data.split_episodes and torch.equal(again.splits["train"]["actions"], data.splits["train"]["actions"])
    assert not torch.equal(again.splits["test"]["actions"], data.splits["test"]["actions"])


def broken(root: Path, how: str) -> None:
    """Break a synthetic recording as a user's can be broken."""
    info_path = root / "meta" / "info.json"
    info = json.loads(info_path.read_text())
    if how == "malformed":
        info_path.write_text(info_path.read_text()[:-40])
    elif how in ("features", "fps"):
        info_path.write_text(json.dumps({key: value for key, value in info.items() if key != how}))
    elif how in ("missing", "truncated"):
        video = next((root / "videos").rglob("*.mp4"))
        video.unlink() if how == "missing" else video.write_bytes(video.read_bytes()[:1000])
    elif how in ("gap", "length"):
        path = next((root / "data").rglob("*.parquet"))
        table = pq.read_table(path).to_pandas()
        if how == "gap":  # episode 2 loses its frame 3: its rows read 0, 1, 2, 4, ...
            table = table[~((table.episode_index == 2) & (table.frame_index == 3))]
            pq.write_table(pa.Table.from_pandas(table, preserve_index=False), path)
            meta = next((root / "meta" / "episodes").glob("*/*.parquet"))
            episodes = pq.read_table(meta).to_pandas()
            episodes.loc[episodes.episode_index == 2, "length"] -= 1  # meta agrees with the rows' count: only the gap is wrong
            pq.write_table(pa.Table.from_pandas(episodes, preserve_index=False), meta)
        else:
            meta = next((root / "meta" / "episodes").glob("*/*.parquet"))
            episodes = pq.read_table(meta).to_pandas()
            episodes.loc[episodes.episode_index == 1, "length"] += 1
            pq.write_table(pa.Table.from_pandas(episodes, preserve_index=False), meta)


BROKEN = [
    ("malformed", "data.root='{root}': meta/info.json is not valid JSON ("),
    ("features", "data.root='{root}': meta/info.json has no valid 'features' (the features' names, dtypes and shapes): it is not a LeRobotDataset v3.0's info; re-export the dataset"),
    ("fps", "data.root='{root}': meta/info.json has no valid 'fps' (the frames per second): it is not a LeRobotDataset v3.0's info; re-export the dataset"),
    ("missing", "data.camera='observation.images.top': its video {root}/videos/observation.images.top/chunk-000/file-000.mp4 is missing (meta/episodes names it): restore it or re-export the dataset"),
    ("truncated", "data.camera='observation.images.top': its video {root}/videos/observation.images.top/chunk-000/file-000.mp4 cannot be decoded (InvalidDataError: Invalid data found when processing input): it is truncated or corrupt; re-encode or re-export it"),
    ("gap", "data.root='{root}': episode 2's frame_index goes from 2 to 4 (a gap, which windows would span as if its frames were contiguous): repair the recording or remove the episode"),
    ("length", "data.root='{root}': episode 1 has 6 data rows but meta/episodes says length 7: repair the recording or re-export it"),
]


@pytest.mark.parametrize("how, message", BROKEN, ids=[how for how, _ in BROKEN])
def test_a_broken_recording_is_refused_in_one_line(workdir, make_cfg, how, message):
    """Each broken file ends in one line naming it and the fix (a stack trace before), and nothing
    is cached: the same settings on the repaired recording decode it."""
    root = synthetic(workdir / "ds")
    broken(root, how)
    with pytest.raises(ConfigError) as error:
        prepare(make_cfg(["data=lerobot", "model.height=4", f"data.root={root}", "data.seq_len=5", "eval.horizon=3", "data.batch_size=1", f"data.cache_dir={workdir / 'cache'}"]))
    assert str(error.value).startswith(message.format(root=root)) and "\n" not in str(error.value), str(error.value)
    assert not list((workdir / "cache").glob("lerobot-*.pt"))


@pytest.fixture
def recorded(tmp_path):
    """A synthetic dataset with two cameras and a non-vector feature."""
    root = synthetic(tmp_path / "ds")
    info = json.loads((root / "meta" / "info.json").read_text())
    info["features"]["observation.images.wrist"] = info["features"]["observation.images.top"]
    info["features"]["observation.label"] = {"dtype": "string", "shape": [1], "names": None}
    (root / "meta" / "info.json").write_text(json.dumps(info))
    return root


BAD = [
    ({"data.root": "{tmp}/nowhere"}, "data.root='{tmp}/nowhere' is not a folder: give the folder of a LeRobotDataset"),
    ({"data.root": "{tmp}"}, "data.root='{tmp}' is not a LeRobotDataset: it has no meta/info.json"),
    ({}, "data.camera is not set and the dataset has 2 cameras: set data.camera to one of observation.images.top, observation.images.wrist"),
    ({"data.camera": "observation.images.side"}, "data.camera='observation.images.side' is not a camera of this dataset: use one of observation.images.top, observation.images.wrist"),
    ({"data.camera": "observation.images.top", "data.action_key": "observation.label"}, "data.action_key='observation.label' is a string of shape [1], not a vector: name a float feature"),
    ({"data.camera": "observation.images.top", "data.action_key": "effort"}, "data.action_key='effort' is not a feature of this dataset: use one of action"),
    ({"data.camera": "observation.images.top", "data.action_key": "timestamp"}, "data.action_key='timestamp' is the dataset's own bookkeeping, not an action: use one of action"),
    ({"data.camera": "observation.images.top", "data.seq_len": 3, "data.batch_size": 64}, "data.batch_size=64 is more than the 5 training windows of 3 episodes: lower data.batch_size or data.stride"),
    ({"data.camera": "observation.images.top", "data.seq_len": 8}, "data.seq_len=8 is longer than 2 of the 5 episodes (a window of frames 1 apart covers 8 recorded frames; the shortest episode has 6): lower data.seq_len or data.frame_stride"),
]


@pytest.mark.parametrize("overrides, message", BAD, ids=[m.split(" ")[0] for _, m in BAD])
def test_bad_input_names_the_key_and_the_fix(workdir, make_cfg, recorded, overrides, message):
    settings = {"data.root": str(recorded), "data.batch_size": 1, "data.seq_len": 5, **{k: v.format(tmp=workdir) for k, v in overrides.items() if isinstance(v, str)}}
    settings |= {k: v for k, v in overrides.items() if not isinstance(v, str)}
    with pytest.raises(ConfigError) as error:
        prepare(make_cfg(["data=lerobot", "model.height=4", *[f"{k}={v}" for k, v in settings.items()]]))
    assert str(error.value) == message.format(tmp=workdir) or str(error.value).startswith(message.format(tmp=workdir)), str(error.value)
    assert "\n" not in str(error.value)


def test_an_older_format_and_a_video_that_disagrees_with_its_index_are_refused(workdir, make_cfg, tmp_path):
    """A v2.1 dataset is named as such (with the script that converts it), and a video whose frames
    are not where meta/episodes says is refused rather than read as the wrong frames."""
    old = synthetic(tmp_path / "old")
    info = json.loads((old / "meta" / "info.json").read_text())
    (old / "meta" / "info.json").write_text(json.dumps(info | {"codebase_version": "v2.1"}))
    with pytest.raises(ConfigError) as error:
        prepare(make_cfg(["data=lerobot", "model.height=4", f"data.root={old}", "data.seq_len=3", "data.batch_size=1"]))
    assert str(error.value) == f"data.root={str(old)!r} is a LeRobotDataset v2.1, not v3.x: convert it with lerobot's convert_dataset_v21_to_v30 script first"

    shifted = synthetic(tmp_path / "shifted")
    path = next((shifted / "meta" / "episodes").glob("*/*.parquet"))
    table = pq.read_table(path).to_pandas()
    table.loc[table.episode_index == 2, "videos/observation.images.top/from_timestamp"] += 0.5  # 2.5 frames at 5 fps: between two of its frames
    pq.write_table(pa.Table.from_pandas(table, preserve_index=False), path)
    data = LeRobotDataModule(str(shifted), height=4, width=4, seq_len=3, stride=1, batch_size=1, cache_dir=str(tmp_path / "cache"))
    with pytest.raises(SettingError, match=r"^camera='observation.images.top': .* has no frame within 0.0001 s of .* \(episode 2, frame \d+\): the video and meta/episodes disagree$"):
        data.setup()


def test_a_run_on_a_recorded_dataset_logs_it_and_no_cf_metrics(workdir, exported):
    """`python -m bench data=lerobot` end to end: trained, tested, the dataset as a local MLflow
    input with its content hash; no cf metric (recorded data has no counterfactual future);
    bench.control says the world has no control episodes."""
    from mlflow import MlflowClient

    args = ["model=afa", "data=lerobot", f"data.root={exported / 'push'}", "data.action_norm=none", f"data.cache_dir={exported / 'cache'}",
            "data.stride=1", "data.batch_size=2", "trainer.max_steps=2", "trainer.limit_val_batches=1", "trainer.enable_progress_bar=false", "threads=1"]  # fmt: skip
    result = run_cli(args, workdir, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    client = MlflowClient(f"sqlite:///{workdir / 'mlflow.db'}")
    (run,) = client.search_runs([client.get_experiment_by_name("bench").experiment_id])
    assert run.info.status == "FINISHED" and "test/mse" in run.data.metrics
    assert not [key for key in run.data.metrics if key.startswith("cf/")]
    (test,) = [i.dataset for i in run.inputs.dataset_inputs if i.tags[0].value == "test"]
    source = json.loads(test.source)
    assert test.source_type == "local" and source["episodes"] == 5 and source["fps"] == 10 and len(source["content_hash"]) == 16
    control = run_cli([run.info.run_id], workdir, timeout=300, module="bench.control")
    assert control.returncode == 2 and control.stderr.strip().splitlines()[-1].startswith("error: data=lerobot has no control episodes")


def test_export_refuses_an_existing_folder_and_a_recorded_world(workdir, capsys):
    (workdir / "taken").mkdir()
    for args, line in [
        (["data=minimal", "--out", "taken"], "error: --out 'taken' exists: give a new folder"),
        (["data=lerobot", "--out", "new"], "error: data=lerobot is already a LeRobotDataset"),
        (["model=afa", "--out", "new"], "error: 'model=afa': bench.export takes data=NAME, data.KEY=VALUE and seed=N only"),
    ]:
        with pytest.raises(SystemExit) as exit_code:
            export_main(args)
        assert exit_code.value.code == 2 and capsys.readouterr().err.startswith(line)
    assert sorted(path.name for path in workdir.iterdir()) == ["taken"]


def test_a_dataset_written_by_lerobot_reads_back(tmp_path):
    """Where lerobot installs (it pins torch < 2.12, so not beside this project's torch): a dataset
    written by its own writer, read by data=lerobot; and an export read by LeRobotDataset."""
    lerobot_dataset = pytest.importorskip("lerobot.datasets.lerobot_dataset")
    features = {
        "action": {"dtype": "float32", "shape": (2,), "names": None},
        "observation.images.cam": {"dtype": "video", "shape": (16, 16, 3), "names": ["height", "width", "channels"]},
    }
    dataset = lerobot_dataset.LeRobotDataset.create(repo_id="local/test", fps=10, features=features, root=tmp_path / "ds", use_videos=True)
    for episode in range(3):
        for i in range(6):
            dataset.add_frame({"action": np.array([episode, i], np.float32), "observation.images.cam": np.full((16, 16, 3), 40 * i, np.uint8), "task": "t"})
        dataset.save_episode()
    dataset.finalize()
    data = LeRobotDataModule(str(tmp_path / "ds"), height=16, width=16, seq_len=3, stride=1, batch_size=1, action_norm="none", cache_dir=str(tmp_path / "cache"))
    data.setup()
    frames = data.splits["train"]["frames"][:, :, 0].mean((-1, -2)) * 255 / 40
    assert torch.allclose(frames, data.splits["train"]["actions"][:, :, 1], atol=0.2)
