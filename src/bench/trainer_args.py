"""Every `lightning.Trainer` argument as a key of the trainer group, so `trainer.NAME=value` needs no `+`.

Hydra refuses to override a key that the composed config lacks. conf/trainer/default.yaml starts
from `lightning`, a config registered here from Trainer's own signature with Lightning's own
defaults, and sets the harness's values on top. `logger`, `callbacks` and `plugins` are left out:
they take objects, and the harness passes its own logger and callbacks.
"""

from __future__ import annotations

import functools
import inspect

import lightning as L
from hydra.core.config_store import ConfigStore

HARNESS_OWNED = ("self", "logger", "callbacks", "plugins")


@functools.cache
def lightning_defaults() -> dict:
    """{argument: Lightning's default} for every Trainer argument a config can set."""
    parameters = inspect.signature(L.Trainer.__init__).parameters.items()
    return {name: p.default for name, p in parameters if name not in HARNESS_OWNED and p.default is not p.empty}


def register() -> None:
    ConfigStore.instance().store(group="trainer", name="lightning", node=lightning_defaults())


register()
