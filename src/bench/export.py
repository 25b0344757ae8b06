"""`python -m bench.export data=NAME [data.K=V ...] --out DIR`: a generated world's episodes as a
LeRobotDataset v3.0 (data/lerobot/format.py), which `data=lerobot data.root=DIR` reads back.

    python -m bench.export data=push data.seed=0 --out exports/push-0
    python -m bench model=afa data=lerobot data.root=exports/push-0 data.action_norm=none

Every split's episodes are written, train then val then test, and meta/info.json's `splits` says
which are which, so `data=lerobot` (data.split=auto) trains on the world's own splits. Frames go
into one video of camera `observation.image` (grey worlds as RGB with equal channels), actions into
`action`, and the world's other per-frame vectors (the push arm's tip) into `observation.<name>`.
The minimal world's sequences are episodes of seq_len frames each. What the format cannot hold:
the counterfactual probes (cf_*) and the step subsets (subset/*), so a run on the export has no cf
or subset metrics. By default the video is H.264 4:4:4 at crf 0, nearly lossless (RGB to YUV and
back); `--codec libsvtav1 --pix-fmt yuv420p --crf 30` gives lerobot's own defaults.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np
import torch

from bench import quiet
from bench.config.components import build, set_up
from bench.config.paths import compose_config
from bench.errors import ConfigError
from data import SettingError
from data.datamodule import SPLITS
from data.lerobot.format import write

CAMERA = "observation.image"


def episodes_of(datamodule) -> dict[str, list[dict[str, np.ndarray]]]:
    """Each split's episodes as the format's columns: frames uint8 [L, C, H, W], action, and the
    world's other per-frame vectors (keys of [E, L, n] float tensors, not cf_* or subset/*)."""
    set_up(datamodule)
    whole = getattr(datamodule, "episode_data", None) or datamodule.splits  # simulated episodes, else sequences
    out = {}
    for split in SPLITS:
        tensors = whole[split]
        frames = (tensors["frames"] * 255).round().clamp(0, 255).to(torch.uint8).numpy()
        extra = {
            f"observation.{key}": value.numpy() for key, value in tensors.items()
            if key not in ("frames", "actions") and not key.startswith(("cf_", "subset/")) and value.is_floating_point() and value.dim() == 3
        }  # fmt: skip
        out[split] = [
            {"frames": frames[e], "action": tensors["actions"][e].numpy(), **{key: value[e] for key, value in extra.items()}} for e in range(len(frames))
        ]
    return out


def export(overrides: list[str], out: str, codec: str, pix_fmt: str, crf: int) -> None:
    cfg = compose_config(overrides)
    world = cfg.data._target_.rsplit(".", 1)[-1]
    if world == "LeRobotDataModule":
        raise ConfigError("data=lerobot is already a LeRobotDataset: export a generated world (data=minimal, linetracer or push)")
    started = time.perf_counter()
    datamodule = build("data", cfg.data)
    splits = episodes_of(datamodule)
    dt = getattr(datamodule, "dt", None)
    fps = round(1 / dt) if dt else 10  # the minimal world has no clock: one frame per tenth of a second
    episodes, ranges, start = [], {}, 0
    for split in SPLITS:
        episodes += splits[split]
        ranges[split] = f"{start}:{start + len(splits[split])}"
        start += len(splits[split])
    name = next((o.split("=", 1)[1] for o in overrides if o.startswith("data=")), "minimal")
    try:
        folder = write(out, episodes, fps, CAMERA, task=f"bench world {name}", splits=ranges, codec=codec, pix_fmt=pix_fmt, crf=crf, robot_type=f"bench.{name}")
    except SettingError as error:
        raise ConfigError(str(error)) from None
    size = sum(path.stat().st_size for path in folder.rglob("*") if path.is_file())
    frames = sum(len(episode["frames"]) for episode in episodes)
    print(
        f"wrote {folder}: {len(episodes)} episodes ({', '.join(f'{s} {r}' for s, r in ranges.items())}), {frames} frames at {fps} fps, "
        f"{size / 1e6:.2f} MB, in {time.perf_counter() - started:.1f} s\n"
        f"read it back as the world's own windows and actions: python -m bench data=lerobot data.root={folder} data.height={datamodule.height} data.width={datamodule.width} "
        f"data.channels={datamodule.channels} data.seq_len={datamodule.seq_len} data.stride={getattr(datamodule, 'stride', 1)} "
        f"data.batch_size={datamodule.batch_size} data.action_norm=none"
    )


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m bench.export", description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("overrides", nargs="*", metavar="KEY=VALUE", help="data=NAME and data.* (or seed=N) settings of the world to export")
    parser.add_argument("--out", required=True, help="a new folder for the dataset")
    parser.add_argument("--codec", default="libx264", help="video encoder (libx264, libsvtav1, ...; default libx264)")
    parser.add_argument("--pix-fmt", default="yuv444p", help="video pixel format (default yuv444p; lerobot's default is yuv420p)")
    parser.add_argument("--crf", type=int, default=0, help="constant rate factor (default 0: nearly lossless; lerobot's default is 30)")
    args = parser.parse_args(argv)
    quiet.install()
    bad = [o for o in args.overrides if not o.startswith(("data=", "data.", "seed="))]
    try:
        if bad:
            raise ConfigError(f"{bad[0]!r}: bench.export takes data=NAME, data.KEY=VALUE and seed=N only")
        export(args.overrides, args.out, args.codec, args.pix_fmt, args.crf)
    except ConfigError as error:
        print(f"error: {error}", file=sys.stderr, flush=True)
        raise SystemExit(2) from None


if __name__ == "__main__":
    main()
