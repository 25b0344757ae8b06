"""The LeRobotDataset v3.0 format on disk, read and written with pyarrow and PyAV.

The `lerobot` package itself pins torch < 2.12, so it cannot install beside this project's torch;
this module reads and writes the documented layout that its `LeRobotDataset` uses:

    meta/info.json                                   codebase_version "v3.0", fps, features, path templates
    meta/stats.json                                  per feature: min, max, mean, std, count, quantiles
    meta/tasks.parquet                               task_index, with the task string as pandas' index
    meta/episodes/chunk-000/file-000.parquet         one row per episode: length, where its rows and video lie
    data/chunk-000/file-000.parquet                  one row per frame: the vector features, timestamp, indices
    videos/<camera>/chunk-000/file-000.mp4           the camera's frames, episodes one after another

Episode e's frame i is the video frame at `videos/<camera>/from_timestamp` + its `timestamp` (what
lerobot's reader queries, within 1e-4 s).
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import torch

from data import SettingError

CODEBASE_VERSION = "v3.0"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-000/file-000.parquet"
TOLERANCE_S = 1e-4  # lerobot's tolerance_s: a frame further than this from its query time is an error
DEFAULT_FEATURES = {  # every v3.0 dataset has these (lerobot's DEFAULT_FEATURES)
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)


@dataclass(frozen=True)
class Recording:
    """A LeRobotDataset's metadata: info.json, stats.json (or {}) and the episodes table."""

    root: Path
    info: dict
    stats: dict
    episodes: pd.DataFrame  # one row per episode, by episode_index

    @property
    def cameras(self) -> list[str]:
        return [key for key, feature in self.info["features"].items() if feature.get("dtype") == "video"]

    @property
    def fps(self) -> int:
        return int(self.info["fps"])


def open_recording(root: str | os.PathLike) -> Recording:
    """The metadata of the LeRobotDataset v3.0 in folder `root`; a clear error if it is not one."""
    folder = Path(root).expanduser()
    if not folder.is_dir():
        raise SettingError(f"root={str(root)!r} is not a folder: give the folder of a LeRobotDataset (the one holding meta/info.json)")
    info_path = folder / "meta" / "info.json"
    if not info_path.is_file():
        raise SettingError(f"root={str(root)!r} is not a LeRobotDataset: it has no meta/info.json (give the dataset's own folder)")
    info = read_json(info_path, root)
    version = str(info.get("codebase_version", "?"))
    if not version.startswith("v3."):
        raise SettingError(
            f"root={str(root)!r} is a LeRobotDataset {version}, not v3.x: convert it with lerobot's "
            f"convert_dataset_v21_to_v30 script first"
        )
    for key, kind, what in (("features", dict, "the features' names, dtypes and shapes"), ("fps", (int, float), "the frames per second")):
        if not isinstance(info.get(key), kind) or (key == "fps" and not info[key] > 0):
            raise SettingError(f"root={str(root)!r}: meta/info.json has no valid {key!r} ({what}): it is not a LeRobotDataset v3.0's info; re-export the dataset")
    files = sorted((folder / "meta" / "episodes").glob("*/*.parquet"))
    if not files:
        raise SettingError(f"root={str(root)!r} is not a LeRobotDataset: it has no meta/episodes/*/*.parquet")
    columns = [name for name in pq.read_schema(files[0]).names if not name.startswith("stats/")]
    episodes = pd.concat([pq.read_table(path, columns=columns).to_pandas() for path in files])
    stats_path = folder / "meta" / "stats.json"
    stats = read_json(stats_path, root) if stats_path.is_file() else {}
    return Recording(folder, info, stats, episodes.sort_values("episode_index").reset_index(drop=True))


def read_json(path: Path, root) -> dict:
    """A meta/*.json file, or a one-line SettingError naming it and where it breaks."""
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as error:
        where = path.relative_to(Path(root).expanduser()).as_posix()
        raise SettingError(f"root={str(root)!r}: {where} is not valid JSON ({error.msg} at line {error.lineno}, column {error.colno}): repair or re-export the dataset") from None


def check_frames(recording: Recording, table: pd.DataFrame) -> None:
    """Refuse, in one line, an episode whose data rows are not frames 0..length-1 of meta/episodes'
    `length`: a frame_index that skips (a window would span the gap as if the frames were
    contiguous) or a row count that disagrees with the episode's length."""
    lengths = recording.episodes.set_index("episode_index")["length"]
    for episode, frames in table.groupby("episode_index").frame_index:
        frames = frames.to_numpy()
        steps = np.flatnonzero(np.diff(frames) != 1)
        if len(steps):
            at = int(steps[0])
            raise SettingError(
                f"root={str(recording.root)!r}: episode {int(episode)}'s frame_index goes from {int(frames[at])} to {int(frames[at + 1])} "
                "(a gap, which windows would span as if its frames were contiguous): repair the recording or remove the episode"
            )
        if episode in lengths and len(frames) != int(lengths[episode]):
            raise SettingError(
                f"root={str(recording.root)!r}: episode {int(episode)} has {len(frames)} data rows but meta/episodes says length {int(lengths[episode])}: "
                "repair the recording or re-export it"
            )


def read_frames_table(recording: Recording, columns: list[str]) -> pd.DataFrame:
    """The data parquet's `columns` (with episode_index, frame_index, timestamp and index), one row
    per frame, in `index` order."""
    keys = list(dict.fromkeys(["index", "episode_index", "frame_index", "timestamp", *columns]))  # a column asked for twice would be read twice
    files = sorted((recording.root / "data").glob("*/*.parquet"))
    table = pa.concat_tables([pq.read_table(path, columns=keys) for path in files])
    return table.to_pandas().sort_values("index").reset_index(drop=True)


def vectors(column: pd.Series) -> np.ndarray:
    """A data column of fixed-size lists (or scalars) as a float32 [rows, n] array."""
    first = column.iloc[0]
    if np.ndim(first) == 0:
        return column.to_numpy(np.float32)[:, None]
    return np.stack(column.to_numpy()).astype(np.float32)


def decode_camera(recording: Recording, table: pd.DataFrame, camera: str, height: int, width: int, channels: int) -> torch.Tensor:
    """Every frame of `camera`, one per row of `table` (read_frames_table), resized to height x
    width (area averaging) and grey (ITU-R 601 luma) if `channels` is 1: uint8 [frames, C, H, W]."""
    import av  # only this world needs PyAV

    episodes = recording.episodes.set_index("episode_index")
    out = torch.empty((len(table), channels, height, width), dtype=torch.uint8)
    prefix = f"videos/{camera}/"
    for (chunk, file), rows in table.groupby([table.episode_index.map(episodes[prefix + "chunk_index"]), table.episode_index.map(episodes[prefix + "file_index"])]):
        path = recording.root / recording.info.get("video_path", VIDEO_PATH).format(video_key=camera, chunk_index=int(chunk), file_index=int(file))
        if not path.is_file():
            raise SettingError(f"camera={camera!r}: its video {path} is missing (meta/episodes names it): restore it or re-export the dataset")
        times, small, batch = [], [], []  # resized as decoded: a long video never sits in memory at full size
        try:
            with av.open(str(path)) as container:
                stream = container.streams.video[0]
                for frame in container.decode(stream):
                    if frame.pts is not None:
                        times.append(float(frame.pts * stream.time_base))
                        batch.append(torch.from_numpy(frame.to_ndarray(format="rgb24")))
                    if len(batch) == 256:
                        small.append(resize(torch.stack(batch).permute(0, 3, 1, 2), height, width, channels))
                        batch = []
        except (av.error.FFmpegError, IndexError) as error:  # IndexError: a file with no video stream
            why = getattr(error, "strerror", None) or str(error)
            raise SettingError(f"camera={camera!r}: its video {path} cannot be decoded ({type(error).__name__}: {why}): it is truncated or corrupt; re-encode or re-export it") from None
        if batch:
            small.append(resize(torch.stack(batch).permute(0, 3, 1, 2), height, width, channels))
        times = np.array(times)
        wanted = rows.episode_index.map(episodes[prefix + "from_timestamp"]).to_numpy() + rows.timestamp.to_numpy(np.float64)
        nearest = nearest_frames(times, wanted)
        off = np.abs(times[nearest] - wanted) if len(times) else np.full(len(wanted), np.inf)
        if (off > TOLERANCE_S).any():
            worst = int(off.argmax())
            raise SettingError(
                f"camera={camera!r}: {path} has no frame within {TOLERANCE_S} s of {wanted[worst]:.4f} s (episode "
                f"{int(rows.episode_index.iloc[worst])}, frame {int(rows.frame_index.iloc[worst])}): the video and meta/episodes disagree"
            )
        out[torch.tensor(rows.index.to_numpy())] = torch.cat(small)[torch.tensor(nearest)]
    return out


def nearest_frames(times: np.ndarray, wanted: np.ndarray) -> np.ndarray:
    """For each wanted time, the index of the decoded frame nearest to it (0 if none was decoded)."""
    if len(times) < 2:
        return np.zeros(len(wanted), int)
    order = np.argsort(times, kind="stable")
    ordered = times[order]
    right = np.searchsorted(ordered, wanted).clip(1, len(ordered) - 1)
    left = right - 1
    return order[np.where(wanted - ordered[left] <= ordered[right] - wanted, left, right)]


def resize(pixels: torch.Tensor, height: int, width: int, channels: int) -> torch.Tensor:
    """uint8 [N, 3, h, w] RGB to uint8 [N, channels, height, width]."""
    images = pixels.float()
    if channels == 1:
        images = (images * torch.tensor([0.299, 0.587, 0.114]).view(1, 3, 1, 1)).sum(1, keepdim=True)
    if images.shape[-2:] != (height, width):
        images = torch.nn.functional.interpolate(images, size=(height, width), mode="area")
    return images.round().clamp(0, 255).to(torch.uint8)


def feature_stats(values: np.ndarray) -> dict:
    """lerobot's stats of [N, ...] values: per entry over N for vectors, per channel over N, H and W
    for images ([C, 1, 1] each); min, max, mean, std, count and the quantiles q01 .. q99."""
    if values.ndim == 4:
        flat = values.transpose(1, 0, 2, 3).reshape(values.shape[1], -1).T  # [N * H * W, C]
        shape = (values.shape[1], 1, 1)
    else:
        flat, shape = values.reshape(len(values), -1), (-1,)
    stats = {"min": flat.min(0), "max": flat.max(0), "mean": flat.mean(0), "std": flat.std(0)}
    stats |= {f"q{round(q * 100):02d}": np.quantile(flat, q, axis=0) for q in QUANTILES}
    out = {key: np.asarray(value, np.float64).reshape(shape).tolist() for key, value in stats.items()}
    return out | {"count": [len(values)]}


def all_stats(columns: dict[str, np.ndarray], frames: np.ndarray, camera: str) -> dict[str, dict]:
    """feature_stats of every feature: the vectors, the default scalars and the camera (in 0..1) on
    frames sampled as lerobot's compute_stats does (evenly spaced, n^0.75 of n, 100 to 10,000; its
    count), where every pixel of a long recording in float32 outgrew memory."""
    sampled = np.round(np.linspace(0, len(frames) - 1, max(min(100, len(frames)), min(int(len(frames) ** 0.75), 10_000)))).astype(int)
    return {key: feature_stats(value) for key, value in columns.items()} | {camera: feature_stats(frames[sampled].astype(np.float32) / 255)}


def write(
    root: str | os.PathLike,
    episodes: list[dict[str, np.ndarray]],
    fps: int,
    camera: str,
    task: str,
    splits: dict[str, str],
    codec: str = "libx264",
    pix_fmt: str = "yuv444p",
    crf: int = 0,
    robot_type: str | None = None,
) -> Path:
    """Write `episodes` as a LeRobotDataset v3.0 in the new folder `root` (written beside it, then
    renamed into place: an interrupted export leaves no half dataset).

    Each episode is {"frames": uint8 [L, C, H, W] (C 1 or 3), "action": float32 [L, A], and any
    other per-frame float32 [L, n] vector under its feature name, e.g. "observation.state"}.
    The camera's frames go into one mp4 (`codec`, `pix_fmt`, `crf`, one frame every 1/fps s),
    grey frames as RGB with equal channels (lerobot's videos are RGB)."""
    import av

    target = Path(root)
    if target.exists():
        raise SettingError(f"--out {str(root)!r} exists: give a new folder (the export never writes into an existing one)")
    target.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(dir=target.parent, prefix=f".{target.name}."))
    try:
        lengths = [len(episode["frames"]) for episode in episodes]
        starts = np.concatenate([[0], np.cumsum(lengths)])
        frames = np.concatenate([episode["frames"] for episode in episodes])
        if frames.shape[1] == 1:
            frames = np.repeat(frames, 3, axis=1)
        height, width = frames.shape[2:]
        vector_keys = [key for key in episodes[0] if key != "frames"]

        video = staging / VIDEO_PATH.format(video_key=camera, chunk_index=0, file_index=0)
        video.parent.mkdir(parents=True)
        with av.open(str(video), "w", format="mp4") as container:
            stream = container.add_stream(codec, rate=fps, options={"crf": str(crf), "g": "2"})
            stream.width, stream.height, stream.pix_fmt = width, height, pix_fmt
            stream.time_base = Fraction(1, fps)
            for index, image in enumerate(frames):
                frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(image.transpose(1, 2, 0)), format="rgb24")
                frame.pts = index
                container.mux(stream.encode(frame))
            container.mux(stream.encode())

        frame_index = np.concatenate([np.arange(length) for length in lengths])
        episode_index = np.repeat(np.arange(len(episodes)), lengths)
        columns = {key: np.concatenate([episode[key] for episode in episodes]).astype(np.float32) for key in vector_keys}
        defaults = {
            "timestamp": (frame_index / fps).astype(np.float32), "frame_index": frame_index,
            "episode_index": episode_index, "index": np.arange(len(frames)), "task_index": np.zeros(len(frames), np.int64),
        }  # fmt: skip
        scalars = {key: value[:, None].astype(np.float64) for key, value in defaults.items()}
        table = pa.table(
            {key: pa.FixedSizeListArray.from_arrays(pa.array(value.reshape(-1)), value.shape[1]) for key, value in columns.items()}
            | {key: pa.array(value) for key, value in defaults.items()}
        )
        (staging / "data" / "chunk-000").mkdir(parents=True)
        pq.write_table(table, staging / DATA_PATH.format(chunk_index=0, file_index=0), compression="snappy")

        duration = [length / fps for length in lengths]
        prefix = f"videos/{camera}/"
        meta = pd.DataFrame({
            "episode_index": np.arange(len(episodes)), "tasks": [[task]] * len(episodes), "length": lengths,
            "data/chunk_index": 0, "data/file_index": 0, "dataset_from_index": starts[:-1], "dataset_to_index": starts[1:],
            prefix + "chunk_index": 0, prefix + "file_index": 0,
            prefix + "from_timestamp": starts[:-1] / fps, prefix + "to_timestamp": starts[:-1] / fps + np.array(duration),
            "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0,
        })  # fmt: skip
        # each episode's own stats, as lerobot's dataset tools (delete_episodes, split_dataset) rebuild stats.json from them
        per_episode = [all_stats({k: v[a:b] for k, v in (columns | scalars).items()}, frames[a:b], camera) for a, b in zip(starts[:-1], starts[1:])]
        meta = meta.assign(**{f"stats/{key}/{stat}": [done[key][stat] for done in per_episode] for key in per_episode[0] for stat in per_episode[0][key]})
        (staging / EPISODES_PATH).parent.mkdir(parents=True)
        pq.write_table(pa.Table.from_pandas(meta, preserve_index=False), staging / EPISODES_PATH, compression="snappy")
        pd.DataFrame({"task_index": [0]}, index=pd.Index([task], name="task")).to_parquet(staging / "meta" / "tasks.parquet")

        features = {key: {"dtype": "float32", "shape": [value.shape[1]], "names": None} for key, value in columns.items()}
        features[camera] = {
            "dtype": "video", "shape": [height, width, 3], "names": ["height", "width", "channels"],
            "info": {
                "video.height": height, "video.width": width, "video.codec": av.codec.Codec(codec, "w").canonical_name,
                "video.pix_fmt": pix_fmt, "video.fps": fps, "video.channels": 3, "has_audio": False, "video.g": 2, "video.crf": crf,
                "is_depth_map": False,
            },
        }  # fmt: skip
        info = {
            "codebase_version": CODEBASE_VERSION, "fps": fps, "features": features | DEFAULT_FEATURES,
            "total_episodes": len(episodes), "total_frames": len(frames), "total_tasks": 1,
            "chunks_size": 1000, "data_files_size_in_mb": 100, "video_files_size_in_mb": 200,
            "data_path": DATA_PATH, "video_path": VIDEO_PATH, "robot_type": robot_type, "splits": splits,
        }  # fmt: skip
        (staging / "meta" / "info.json").write_text(json.dumps(info, indent=4))
        (staging / "meta" / "stats.json").write_text(json.dumps(all_stats(columns | scalars, frames, camera), indent=4))
        os.replace(staging, target)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return target
