"""Building a model, a world or a Trainer from its config node, telling the user's bad settings
(one line, exit code 2) from bugs (a traceback); the checks of a run's own keys and of the settings
that involve several components."""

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
# reuse=...: which earlier run of a configuration a rerun may skip to (FINISHED) or resume (unfinished).
REUSE_MODES = {"same_code": "only a run of this code_version", "any_code": "a run of any code, as before runs recorded their code"}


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


def check_run_keys(cfg: DictConfig) -> None:
    """The top-level keys of conf/config.yaml, before any of them is used."""
    seed, threads, force, reuse = cfg.seed, cfg.threads, cfg.force, cfg.reuse
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2**32:
        raise ConfigError(f"seed={seed!r} is invalid: use a whole number from 0 to {2**32 - 1}, e.g. seed=0")
    if threads is not None and (isinstance(threads, bool) or not isinstance(threads, int) or threads < 1):
        raise ConfigError(f"threads={threads!r} is invalid: use a whole number of torch threads (1 or more), or threads=null for torch's default")
    if not isinstance(force, bool):
        raise ConfigError(f"force={force!r} is invalid: use force=true to rerun a FINISHED configuration, or force=false")
    if reuse not in REUSE_MODES:
        raise ConfigError(
            f"reuse={reuse!r} is unknown: use reuse=same_code (skip to or resume only a run of this code_version) "
            "or reuse=any_code (any earlier run of the configuration, whatever its code)"
        )


def check_settings(cfg: DictConfig, datamodule, model) -> None:
    """Harness-level settings that involve more than one component."""
    seq_len = datamodule.seq_len
    if not 1 <= cfg.eval.context < seq_len:
        raise ConfigError(f"eval.context={cfg.eval.context} must be at least 1 and below data.seq_len={seq_len}: lower eval.context")
    if cfg.eval.horizon < 1 or cfg.eval.context + cfg.eval.horizon > seq_len:
        raise ConfigError(
            f"eval.horizon={cfg.eval.horizon} needs 1 <= horizon and data.seq_len >= eval.context + eval.horizon "
            f"({cfg.eval.context} + {cfg.eval.horizon} > {seq_len}): lower eval.horizon or raise data.seq_len"
        )
    extrap_start, from_epoch = cfg.train.extrap_start, cfg.train.extrap_from_epoch
    if extrap_start is not None and not 1 <= extrap_start < seq_len:
        raise ConfigError(
            f"train.extrap_start={extrap_start} must be at least 1 and below data.seq_len={seq_len}: "
            f"use the number of true frames before the closed loop, e.g. train.extrap_start={cfg.eval.context}, or null"
        )
    if not isinstance(from_epoch, int) or from_epoch < 0:
        raise ConfigError(f"train.extrap_from_epoch={from_epoch} is invalid: use 0 or more one-step epochs before closed-loop training")
    patience, min_delta = cfg.train.patience, cfg.train.min_delta
    if patience is not None and (isinstance(patience, bool) or not isinstance(patience, int) or patience < 1):
        raise ConfigError(f"train.patience={patience!r} is invalid: use a whole number of validations (1 or more), or null for no early stopping")
    if isinstance(min_delta, bool) or not isinstance(min_delta, (int, float)) or not 0 <= min_delta < 1:
        raise ConfigError(f"train.min_delta={min_delta!r} is invalid: use a relative improvement in [0, 1), e.g. 0.01 for 1%")
    if not cfg.optim.lr > 0:
        raise ConfigError(f"optim.lr={cfg.optim.lr} is invalid: use a positive learning rate such as 0.001")
    channels = getattr(model, "channels", None)  # models without inputs of their own (copy-last) have none
    if channels is not None and channels != datamodule.channels:
        key = "model.stack_sizes[0]" if hasattr(model, "stack_sizes") else "model.channels"
        raise ConfigError(f"{key}={channels} must equal the data's channel count ({datamodule.channels}): set {key}={datamodule.channels}")
