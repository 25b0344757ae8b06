"""Where the configs live: conf/ at the repository root (a checkout or an editable install), else
the copy that the wheel ships as the package bench.conf; and the config composed from them outside
`python -m bench` (bench.export, bench.perf)."""

from __future__ import annotations

from pathlib import Path


def config_dir() -> str:
    """conf/ at the repository root (source or editable install), else the copy in the wheel."""
    here = Path(__file__).resolve().parents[1]  # src/bench (or bench/ in the wheel)
    checkout = here.parents[1] / "conf"
    return str(checkout if (checkout / "config.yaml").is_file() else here / "conf")


def compose_config(overrides: list[str]):
    """conf/config.yaml with `overrides`, composed as `python -m bench` composes it: its trainer group
    starts from the `lightning` config that bench.config.trainer_args registers on import (imported
    here, not at the top, so that reading config_dir stays light)."""
    from hydra import compose, initialize_config_dir

    from bench.config import trainer_args  # noqa: F401 (registers trainer/lightning)

    with initialize_config_dir(config_dir=config_dir(), version_base="1.3"):
        return compose(config_name="config", overrides=list(overrides))
