"""A configuration as its runs record it: the resolved config without secrets (resolved_config,
redact), flattened into params (flat_params), hashed into config_hash, and the params that follow
the seed (seeded_params)."""

from __future__ import annotations

import hashlib
import json
import re

import pandas as pd
from omegaconf import DictConfig, OmegaConf

from bench.config.trainer_args import lightning_defaults


# Settings that change where results go, how a run looks while it trains or is reported, or whether
# an old run is reused, never the results: left out of config_hash, so that changing them neither
# retrains nor splits a configuration (a preset's job and the same job on the command line share
# one). Dotted paths name nested keys; data.workers is the simulated worlds' generator processes,
# whose data are bit-identical for any number of them (data/episodes.py).
UNHASHED_KEYS = (
    "tracking", "force", "reuse", "threads", "checkpoint_dir", "report", "data.workers", "trainer.enable_progress_bar",
    "trainer.enable_model_summary",
)  # fmt: skip


def config_hash(cfg: DictConfig) -> str:
    """12 hex digits of the resolved config without UNHASHED_KEYS and without Trainer arguments left
    at Lightning's default (a Lightning release that adds an argument changes no hash)."""
    container = OmegaConf.to_container(cfg, resolve=True)
    trainer = container.get("trainer", {})
    for name, default in lightning_defaults().items():
        if name in trainer and trainer[name] == default:
            del trainer[name]
    for key in UNHASHED_KEYS:
        *parents, leaf = key.split(".")
        node = container
        for parent in parents:
            node = node.get(parent) if isinstance(node, dict) else None
        if isinstance(node, dict):
            node.pop(leaf, None)
    return hashlib.sha256(json.dumps(container, sort_keys=True).encode()).hexdigest()[:12]


def seeded_params(cfg: DictConfig) -> list[str]:
    """The params that follow `seed` (`data.seed: ${seed}`, or `data.root=exports/push-${seed}`):
    those whose resolved value changes when the seed does. A report counts them as part of the seed,
    not as settings that tell configurations apart (tag `seeded_params`)."""
    if not isinstance(cfg.get("seed"), int):
        return []
    mine, other = flat_params(resolved_config(cfg)), flat_params(resolved_config(OmegaConf.merge(cfg, {"seed": cfg.seed + 1})))
    return sorted(key for key in mine if key != "seed" and str(mine[key]) != str(other.get(key)))


def redact(uri: str) -> str:
    """A URI without its user:password@ part, fit to be logged."""
    return re.sub(r"//[^/@]*@", "//", uri)


def resolved_config(cfg: DictConfig) -> dict:
    """The resolved config as plain containers, fit to be logged (no user:password@ in the URI)."""
    container = OmegaConf.to_container(cfg, resolve=True)
    container["tracking"]["uri"] = redact(container["tracking"]["uri"])
    return container


def flat_params(container: dict) -> dict:
    """A resolved config as params named like overrides: {"model.num_gu": 2, ...}."""
    return pd.json_normalize(container, sep=".").iloc[0].to_dict()
