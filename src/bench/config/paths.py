"""Where the configs live: conf/ at the repository root (a checkout or an editable install), else
the copy that the wheel ships as the package bench.conf."""

from __future__ import annotations

from pathlib import Path


def config_dir() -> str:
    """conf/ at the repository root (source or editable install), else the copy in the wheel."""
    here = Path(__file__).resolve().parents[1]  # src/bench (or bench/ in the wheel)
    checkout = here.parents[1] / "conf"
    return str(checkout if (checkout / "config.yaml").is_file() else here / "conf")
