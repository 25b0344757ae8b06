"""Every `lightning.Trainer` argument as a key of the trainer group, so `trainer.NAME=value` needs no
`+`, and each value checked against Lightning before anything runs.

Hydra refuses to override a key that the composed config lacks. conf/trainer/default.yaml starts
from `lightning`, a config registered here from Trainer's own signature with Lightning's own
defaults, and sets the harness's values on top. `logger`, `callbacks` and `plugins` are left out:
they take objects, and the harness passes its own logger and callbacks.

The same signature gives each argument's type, so `check` answers `trainer.max_steps=abc` with the
key, the value and what would do, before a run is opened; then a Trainer is built and dropped, so
Lightning's own checks of values (accelerator and strategy names, devices, max_time's format) come
up front too.
"""

from __future__ import annotations

import functools
import inspect
import pathlib
import types
import typing
import warnings

import lightning as L
import torch
from hydra.core.config_store import ConfigStore
from lightning.fabric.utilities.exceptions import MisconfigurationException
from omegaconf import DictConfig, ListConfig, OmegaConf

from bench.errors import ConfigError

HARNESS_OWNED = ("self", "logger", "callbacks", "plugins")
# What a value means, where the type alone does not say it (Lightning's docstrings).
MEANING = {
    "max_steps": "a whole number, or -1 for no limit",
    "max_epochs": "a whole number, -1 for no limit, or null",
    "max_time": '"DD:HH:MM:SS" (e.g. "00:12:00:00"), a mapping such as {hours: 12}, or null',
    "devices": "a whole number of devices, a list of indices such as [0, 1], or auto",
}


@functools.cache
def lightning_defaults() -> dict:
    """{argument: Lightning's default} for every Trainer argument a config can set."""
    parameters = inspect.signature(L.Trainer.__init__).parameters.items()
    return {name: p.default for name, p in parameters if name not in HARNESS_OWNED and p.default is not p.empty}


@functools.cache
def lightning_types() -> dict:
    """{argument: its annotation} for the same arguments."""
    hints = typing.get_type_hints(L.Trainer.__init__)
    return {name: hints[name] for name in lightning_defaults() if name in hints}


def register() -> None:
    ConfigStore.instance().store(group="trainer", name="lightning", node=lightning_defaults())


def accepts(value, hint) -> bool:
    """Whether a config value (None, bool, int, float, str, a list or a mapping) fits the annotation."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        return any(accepts(value, arg) for arg in args)
    if origin is typing.Literal:
        return any(value == arg and type(value) is type(arg) for arg in args)
    if hint is type(None):
        return value is None
    if hint is bool:
        return isinstance(value, bool)
    if hint is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if hint is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if hint in (str, pathlib.Path):
        return isinstance(value, str)
    if origin is list:
        return isinstance(value, (list, ListConfig)) and all(accepts(item, args[0]) for item in value)
    if origin is dict:
        return isinstance(value, (dict, DictConfig)) and all(accepts(item, args[1]) for item in value.values())
    return isinstance(value, (dict, DictConfig)) and "_target_" in value  # an object: only Hydra's _target_ makes one


def describe(hint) -> str:
    """The annotation in words, for the fix of an error message."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):  # its Literals as one list of choices
        choices = [str(choice) for arg in args if typing.get_origin(arg) is typing.Literal for choice in typing.get_args(arg)]
        choices += ["true", "false"] if choices and bool in args else []
        words = [f"one of {', '.join(dict.fromkeys(choices))}"] if choices else []
        words += [describe(arg) for arg in args if typing.get_origin(arg) is not typing.Literal and not (choices and arg is bool) and describe(arg)]
        return ", ".join(words[:-1]) + (" or " if len(words) > 1 else "") + words[-1]
    if origin is typing.Literal:
        return "one of " + ", ".join(str(arg) for arg in args)
    if origin is list:
        return f"a list of {describe(args[0]).removeprefix('a ')}s"
    if origin is dict:
        return "a mapping"
    return {type(None): "null", bool: "true or false", int: "a whole number", float: "a number", str: "a string", pathlib.Path: "a path"}.get(hint, "")


def cpuinfo(field: str) -> str:
    """The first `field` line of /proc/cpuinfo ("model name", "flags"), or "" where there is none."""
    try:
        for line in pathlib.Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(field):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return ""


def bf16_support() -> dict:
    """Whether this CPU computes bf16 natively: AMX (amx_bf16) or AVX512-BF16 (avx512_bf16).
    Without either, oneDNN emulates bf16 in fp32 and bf16-mixed only adds conversions."""
    flags = sorted(set(cpuinfo("flags").split()) & {"amx_bf16", "amx_tile", "avx512_bf16", "avx512f"})
    return {"native": bool({"amx_bf16", "avx512_bf16"} & set(flags)), "flags": flags}

def precision_note(node: DictConfig) -> str | None:
    """One line for a bf16 precision on a CPU that has no bf16 arithmetic (no AMX, no AVX512-BF16):
    oneDNN then emulates it in fp32 and the run only adds conversions (the default afa run took
    105 s an epoch in bf16-mixed against 17 s in fp32 on an AVX2 AMD EPYC). None where the run is on
    a GPU, in another precision, or on a CPU with native bf16."""
    precision, accelerator = str(node.get("precision")), str(node.get("accelerator"))
    if not precision.startswith("bf16") or accelerator not in ("cpu", "auto") or (accelerator == "auto" and torch.cuda.is_available()):
        return None
    support = bf16_support()
    if support["native"]:
        return None
    cpu = cpuinfo("model name") or "this CPU"
    return (f"trainer.precision={precision} on {cpu}, which has no native bf16 (no AMX, no AVX512-BF16): oneDNN emulates it in fp32, "
            "so it only adds conversions (about 6x slower for the default afa run on an AVX2 AMD EPYC); use trainer.precision=32-true")


def check(node: DictConfig) -> None:
    """Each trainer.* value against Lightning's signature, then Lightning's own checks (a Trainer built
    and dropped, 0.03 s), each failure a one-line ConfigError naming the key, the value and the fix.
    Lightning's message does not always name its argument (`Timer(duration='abc')`): the culprit is
    the one changed key whose reset to Lightning's default makes the Trainer build."""
    settings = {key: value for key, value in OmegaConf.to_container(node, resolve=True).items() if not key.startswith("_")}
    for key, value in settings.items():
        hint = lightning_types().get(key)
        if hint is not None and not accepts(value, hint):
            raise ConfigError(f"trainer.{key}={value!r} is invalid: use {MEANING.get(key) or describe(hint)}")
    accelerator = settings.get("accelerator")
    if accelerator in ("gpu", "cuda") and not torch.cuda.is_available():
        raise ConfigError(f"trainer.accelerator={accelerator} needs a CUDA GPU, and torch sees none here: use trainer.accelerator=cpu (or auto)")
    if (message := refusal(settings)) is None:
        return
    defaults = lightning_defaults()
    culprits = [key for key, value in settings.items() if key in defaults and value != defaults[key] and refusal({**settings, key: defaults[key]}) is None]
    if len(culprits) != 1:
        raise ConfigError(f"trainer settings are refused by Lightning: {message}")
    key = culprits[0]
    fix = f": use {MEANING[key]}" if key in MEANING else ""
    raise ConfigError(f"trainer.{key}={settings[key]!r} is invalid: {message.rstrip('.')}{fix}")


def refusal(settings: dict) -> str | None:
    """The first line of Lightning's error for a Trainer of these arguments, or None if it builds."""
    try:
        with warnings.catch_warnings():  # its warnings about a setting come once, from the real Trainer
            warnings.simplefilter("ignore")
            L.Trainer(**{**settings, "logger": False, "callbacks": []})
    except (ValueError, TypeError, MisconfigurationException) as error:
        return str(error).strip().splitlines()[0]
    return None


register()
