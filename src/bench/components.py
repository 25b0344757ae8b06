"""Building a model, a world or a Trainer from its config node, telling the user's bad settings
(one line, exit code 2) from bugs (a traceback)."""

from __future__ import annotations

import contextlib
import difflib
import inspect

from hydra.errors import InstantiationException
from hydra.utils import get_object, instantiate
from omegaconf import DictConfig

from bench.errors import ConfigError
from data import SettingError as DataSettingError
from models import SettingError as ModelSettingError

# The errors a component raises for its own settings (its checks name the argument and the fix).
SETTING_ERRORS = (ModelSettingError, DataSettingError)
# Lightning checks the Trainer's arguments with ValueError and TypeError ("Precision 'bogus' is
# invalid. Allowed ..."); those of trainer.* stay one line as before.
THIRD_PARTY_SETTING_ERRORS = {"trainer": (ValueError, TypeError)}


def build(group: str, node: DictConfig, **kwargs):
    """instantiate(node). A key its constructor does not take (check_arguments) and a component's
    own setting check (models.SettingError, data.SettingError) end in a one-line ConfigError naming
    the key; any other exception is a bug and propagates with its traceback."""
    check_arguments(group, node, kwargs)
    try:
        return instantiate(node, **kwargs)
    except InstantiationException as error:  # Hydra's wrapper of what the constructor raised
        cause = error.__cause__
        if isinstance(cause, SETTING_ERRORS + THIRD_PARTY_SETTING_ERRORS.get(group, ())):
            raise ConfigError.from_component(group, cause) from error
        if cause is None:
            raise
    raise cause  # a bug: itself, with its traceback (Hydra prints only its wrapper's message), outside the wrapper's handler


def check_arguments(group: str, node: DictConfig, kwargs: dict) -> None:
    """A key of `node` that its target does not take (`+model.num_gus=4`) or a required argument it
    lacks, as a one-line ConfigError before the target is called (a TypeError raised inside it is a
    bug). Keys a class passes on through **kwargs count if a base class in its MRO names them
    (AFA-PredNet's **prednet_kwargs go to PredNet)."""
    try:
        target = get_object(node._target_)
        parameters = inspect.signature(target).parameters.values()
    except Exception:  # an unknown _target_ or no signature: instantiate says what is wrong
        return
    given = {key for key in node if not str(key).startswith("_")} | set(kwargs)  # not _target_, _recursive_, ...
    named = {p.name for p in parameters if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)}
    if isinstance(target, type) and any(p.kind is p.VAR_KEYWORD for p in parameters):
        for base in target.__mro__[1:]:
            if "__init__" in vars(base):
                with contextlib.suppress(TypeError, ValueError):
                    named |= {p.name for p in inspect.signature(base.__init__).parameters.values() if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)}
    named.discard("self")
    for key in sorted(given - named):
        value = kwargs[key] if key in kwargs else node.get(key)
        close = difflib.get_close_matches(key, sorted(named), n=1)
        hint = f"did you mean {group}.{close[0]}? " if close else ""
        raise ConfigError(
            f"{group}.{key}={value!r} is not a setting of {target.__module__}.{target.__qualname__}: {hint}"
            f"use a key of its conf/{group}/ file, or drop +{group}.{key}"
        )
    for p in parameters:
        if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY) and p.default is p.empty and p.name not in given:
            raise ConfigError(f"{group}.{p.name} is missing: {target.__qualname__} needs it; set {group}.{p.name}=VALUE")


def set_up(datamodule) -> None:
    """datamodule.setup(), with the world's checks that need its generated data (the minimal world's
    sequences per split, a cache_dir it cannot write) as a one-line ConfigError."""
    try:
        datamodule.setup()
    except DataSettingError as error:
        raise ConfigError.from_component("data", error) from error
