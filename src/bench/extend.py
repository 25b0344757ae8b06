"""`python -m bench.extend SWEEP KEY=VALUE ...`: a finished sweep's runs trained on under another
stopping rule or budget, each from its last checkpoint, as the sweep `SWEEP` + the overrides.

    python -m bench.extend model_comparison train.patience=30 train.min_delta=0.002
    python -m bench.extend model_comparison-20261220-212842-ab12 trainer.max_epochs=400

Early stopping decides only when training stops: up to the old run's end, a run under a rule that
would not have fired there (a stricter one: more patience, a smaller min_delta, a larger budget)
has trained the same epochs. So each FINISHED training run of the sweep is continued instead of
retrained, from its last.ckpt: the harness writes it at every validation, but older code wrote it
only with each new best, so in an older run it can lie some epochs before the end, and those epochs
are trained again (the same batches, the same numbers), now judged by the new rule. The
configuration with the overrides (a new config_hash) gets a new run holding the old run's params,
and its training curves and checkpoints up to that step, with the rule's state replayed on the
val/loss seen by then (bench.report.stats.replay), tagged `extends_run`; then the sweep's own
command runs with the overrides, and the harness resumes each such run as it resumes a killed one.
A run the new rule would have stopped before that checkpoint, a copy-last run (nothing to train)
and a run of other code are not continued: the sweep trains them anew. The continuations' sweep
can be extended in turn (a budget raised again): each continuation is continued from its end. A
run continued from a resumed checkpoint matches one trained straight through to about 1e-6
(tests/test_extend.py).
"""

from __future__ import annotations

import io
import shlex
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import torch
from mlflow.entities import Metric, Param
from omegaconf import OmegaConf

from bench.config.identity import config_hash
from bench.errors import ConfigError
from bench.evaluate import run_command
from bench.report.stats import plateau_at, replay
from bench.tracking import selection
from bench.tracking.provenance import code_version, run_modules, source_tags
from bench.tracking.store import RetryingClient, latest_run, log_config
from data.cache import write_atomic

# What a continuation may change: when training stops, nothing about what is trained.
EXTENDABLE = ("train.patience", "train.min_delta", "trainer.max_epochs", "trainer.max_steps")
# The metrics a run logs while it trains (bench.run.task; `epoch` is Lightning's): copied to the
# continuation, whose report curves and convergence judgement read the whole training.
TRAINING_METRICS = ("train/", "val/", "epoch")
# Tags of the old run that describe how it ended or which sweep it joined: the continuation's own
# come from its own training and sweep.
ENDED_TAGS = ("best_step", "stopped_step", "stopping_reason", "converged", "evaluated_checkpoint", "train_processes", selection.REUSED_IN_TAG)
SWEEP_TAGS = ("sweep_id", "sweep_job", "overrides", "job_dir", "mlflow.parentRunId", "mlflow.runName")


def check_overrides(overrides: list[str]) -> None:
    if not overrides:
        raise ConfigError(f"give the new rule or budget as KEY=VALUE, e.g. train.patience=30 train.min_delta=0.002 (keys: {', '.join(EXTENDABLE)})")
    for override in overrides:
        key, equals, _ = override.partition("=")
        if not equals or key not in EXTENDABLE:
            raise ConfigError(
                f"{override!r}: a continuation changes only when training stops ({', '.join(EXTENDABLE)}); "
                f"anything else changes what is trained: sweep it anew with python -m bench"
            )


def continued_state(checkpoint: dict, old_dir: Path, new_dir: Path, patience: int | None, min_delta: float, losses: list[float]) -> dict:
    """`checkpoint` (a last.ckpt) as the continuation resumes it: ModelCheckpoint's paths moved to
    `new_dir` (Lightning forgets the best checkpoint of another folder), and PlateauStopping's
    state what the new rule would hold after these val/loss values (none if patience is None)."""
    callbacks = {}
    for key, state in checkpoint["callbacks"].items():
        if key.startswith("ModelCheckpoint"):
            moved = lambda value: str(value).replace(str(old_dir), str(new_dir)) if isinstance(value, str) else value  # noqa: E731
            state = {name: ({moved(k): v for k, v in value.items()} if isinstance(value, dict) else moved(value)) for name, value in state.items()}
        elif key.startswith("PlateauStopping"):
            if patience is None:
                continue
            best, waited = replay(losses, min_delta)[-1]
            state = {**state, "wait_count": waited, "best_score": torch.tensor(best), "patience": patience, "stopped_epoch": 0, "stopping_reason": 0, "stopping_reason_message": None}
        callbacks[key] = state
    return {**checkpoint, "callbacks": callbacks}


def seen(history, step: int) -> list[float]:
    """The val/loss values, in order, of the validations a checkpoint at training step `step` has
    seen: those logged before it (Lightning logs a validation at the step before the next; the
    epochs after the checkpoint are trained and validated again when the run resumes)."""
    return [metric.value for metric in sorted(history, key=lambda m: (m.step, m.timestamp)) if metric.step < step]


def continue_run(client: RetryingClient, run, overrides: list[str]) -> str:
    """Open the continuation of FINISHED training run `run` under `overrides`; what was done, in words."""
    old_id = run.info.run_id
    with tempfile.TemporaryDirectory() as folder:
        cfg = OmegaConf.load(client.download_artifacts(old_id, "config.yaml", folder))
    old_dir = Path(cfg.checkpoint_dir).resolve() / run.data.tags["config_hash"]
    cfg.merge_with_dotlist(list(overrides))
    new_hash, version = config_hash(cfg), code_version(run_modules(cfg))
    new_dir = Path(cfg.checkpoint_dir).resolve() / new_hash
    if run.data.tags.get("code_version") != version:
        return f"{run.info.run_name} {old_id}: trained anew, it ran other code (code_version {run.data.tags.get('code_version')}, this is {version})"
    if latest_run(client, run.info.experiment_id, new_hash) is not None:
        return f"{run.info.run_name} {old_id}: config_hash {new_hash} has a run already, which the sweep reuses or resumes"
    if not (old_dir / "last.ckpt").is_file():
        return f"{run.info.run_name} {old_id}: trained anew, it has no {old_dir / 'last.ckpt'}"
    checkpoint = torch.load(old_dir / "last.ckpt", map_location="cpu", weights_only=False)
    step = checkpoint["global_step"]
    losses = seen(client.get_metric_history(old_id, "val/loss"), step)
    patience, min_delta = cfg.train.patience, cfg.train.min_delta
    if patience is not None and plateau_at(losses, patience, min_delta) is not None:
        return f"{run.info.run_name} {old_id}: trained anew, train.patience={patience} train.min_delta={min_delta} would have stopped it before step {step}"
    new_dir.mkdir(parents=True, exist_ok=True)
    if (old_dir / "best.ckpt").is_file():
        shutil.copyfile(old_dir / "best.ckpt", new_dir / "best.ckpt")
    state = continued_state(checkpoint, old_dir, new_dir, patience, min_delta, losses)
    buffer = io.BytesIO()
    torch.save(state, buffer)
    write_atomic(new_dir / "last.ckpt", buffer.getvalue())

    skipped = {*ENDED_TAGS, *SWEEP_TAGS}
    tags = {key: value for key, value in run.data.tags.items() if key not in skipped}
    # this checkout's commit and source (the code_version is the old run's, checked above): the commit that trains it on
    tags |= source_tags(run_modules(cfg)) | {"config_hash": new_hash, "extends_run": old_id, "extends_step": str(step)}
    new_id = client.create_run(run.info.experiment_id, run_name=run.info.run_name, tags=tags).info.run_id
    log_config(client, new_id, cfg)
    logged = {key for key in client.get_run(new_id).data.params}
    extra = [Param(key, value) for key, value in run.data.params.items() if key not in logged]  # the model's deviation.N
    for start in range(0, len(extra), 100):
        client.log_batch(new_id, params=extra[start : start + 100])
    client.log_inputs(new_id, datasets=run.inputs.dataset_inputs)
    history = [Metric(m.key, m.value, m.timestamp, m.step) for key in run.data.metrics if key.startswith(TRAINING_METRICS) for m in client.get_metric_history(old_id, key) if m.step < step]
    for start in range(0, len(history), 1000):
        client.log_batch(new_id, metrics=history[start : start + 1000])
    client.set_terminated(new_id, "KILLED")  # unfinished, with a last.ckpt: the sweep's job resumes it
    return f"{run.info.run_name} {old_id}: continued as run {new_id} (config_hash {new_hash}) from step {step} (it stopped at {run.data.tags.get('stopped_step', '?')})"


def extend(target: str, overrides: list[str], uri: str) -> None:
    check_overrides(overrides)
    client = RetryingClient(uri)
    try:
        chosen = selection.select_runs(client, uri, target)
    except LookupError as error:
        raise ConfigError(f"SWEEP={target!r}: {error}") from None
    if not chosen.command:
        raise ConfigError(f"SWEEP={target!r} is no sweep (an experiment's runs have no command to rerun): name a sweep id or a preset with a sweep")
    # a continuation is continued again like any run (a budget raised twice), but not a run whose
    # continuation the sweep holds as well
    continued = set(selection.column(chosen.runs, "tags.extends_run"))
    runs = chosen.runs[(chosen.runs.status == "FINISHED") & ~chosen.runs.run_id.isin(continued)]
    for run_id in runs.run_id:
        print(continue_run(client, client.get_run(run_id), overrides), flush=True)
    keys = {override.partition("=")[0] for override in overrides}  # a continuation's sweep names them already
    command = [arg for arg in shlex.split(chosen.command)[3:] if arg.partition("=")[0] not in keys] + overrides  # after `python -m bench`
    print(f"running: python -m bench {shlex.join(command)}", flush=True)
    raise SystemExit(subprocess.run([sys.executable, "-m", "bench", *command], check=False).returncode)


def main(argv: list[str] | None = None) -> None:
    run_command(
        "python -m bench.extend", __doc__, extend, "the sweep (its id, or a preset's name: its latest sweep) whose runs to continue",
        "KEY=VALUE", f"the new stopping rule or budget: {', '.join(EXTENDABLE)}", argv, target="SWEEP",
    )  # fmt: skip


if __name__ == "__main__":
    main()
