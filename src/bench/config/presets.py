"""The command line before Hydra reads it: `+experiment=NAME` and `experiment=NAME` both choose a
preset (an unknown one ends in one line), and the old `+trainer.NAME=value` form still works."""

from __future__ import annotations

import functools
import sys
from pathlib import Path

from bench.config.trainer_args import lightning_defaults


def accept_presets(conf_dir: str):
    """Decorate the `@hydra.main` entry so that `+experiment=NAME` and `experiment=NAME` both work
    and an unknown NAME ends with one line naming the key (and old `+trainer.NAME=` forms work).

    conf/config.yaml has `experiment: null` in its defaults, so Hydra takes only `experiment=NAME`
    (`+experiment=NAME` would add a second entry); the '+' is dropped from sys.argv before Hydra
    parses it, which is the only place a Hydra app can rewrite its command line.
    """
    presets = Path(conf_dir) / "experiment"

    def decorate(entry):
        @functools.wraps(entry)
        def checked(*args, **kwargs):
            sys.argv[1:] = [normalise_preset(arg, presets) for arg in sys.argv[1:]]
            return entry(*args, **kwargs)

        return checked

    return decorate


def normalise_preset(arg: str, presets: Path) -> str:
    """`+experiment=NAME` as `experiment=NAME`, after checking that every NAME (a,b sweeps) exists;
    `+trainer.NAME=value` (needed before every Trainer argument was a key) as `trainer.NAME=value`."""
    key, _, value = arg.lstrip("+").partition("=")
    if arg.startswith("+trainer.") and key.removeprefix("trainer.") in lightning_defaults():
        return arg[1:]
    if key != "experiment" or not value:
        return arg
    for name in value.split(","):
        if not (presets / f"{name}.yaml").is_file():
            known = ", ".join(sorted(path.stem for path in presets.glob("*.yaml")))
            print(f"error: experiment={name}: no such preset in conf/experiment/; choose one of: {known}", file=sys.stderr, flush=True)
            raise SystemExit(2)
    return f"experiment={value}"
