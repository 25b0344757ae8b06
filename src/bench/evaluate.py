"""`python -m bench.evaluate RUN_ID [KEY=VALUE ...]`: evaluate a run's logged model again from the
tracking store alone (no checkpoint, no shared disk), on the test split it was trained for or on
another setting of its world, as a new run that points at the first (tag `evaluates_run`).

    python -m bench.evaluate RUN_ID                             # the same test split: the same test/mse
    python -m bench.evaluate RUN_ID data.seed=7                 # another draw of the world
    python -m bench.evaluate RUN_ID data.policy=sticky eval.horizon=6
    MLFLOW_TRACKING_URI=http://mlflow.lab:5000 python -m bench.evaluate RUN_ID

Overrides are keys of the trained run's config under data. and eval.; the weights are fixed, so
every other key is refused, but threads=N (the evaluation, like a training run, otherwise takes its
share of this machine's cores: bench.run.cores). The store is --tracking-uri, else
$MLFLOW_TRACKING_URI, else sqlite:///mlflow.db (the default of `python -m bench`).
"""

from __future__ import annotations

import argparse
import os
import sys

import mlflow
import mlflow.pytorch
from mlflow.exceptions import MlflowException
from omegaconf import OmegaConf

from bench import quiet
from bench.config.components import build, check_settings, set_up
from bench.config.identity import redact
from bench.errors import ConfigError
from bench.run.fitting import log_artifacts, print_results, test, tester
from bench.run.cores import SharedCores
from bench.run.metrics import Evaluation
from bench.run.task import PredictionTask
from bench.tracking import lineage
from bench.tracking.provenance import run_modules, source_tags
from bench.tracking.store import RetryingClient, log_config, log_results
from bench.tracking.uris import check_uri, where_to_view

OVERRIDABLE = ("data.", "eval.")


def apply_overrides(cfg, overrides: list[str]) -> None:
    """KEY=VALUE onto the trained run's config (OmegaConf's dotlist: YAML values), for existing
    data./eval. keys and threads only. The trained run's threads chose its own machine's share, so
    they are not kept: threads=N here, or this machine's share."""
    cfg.threads = None
    for override in overrides:
        key, equals, _ = override.partition("=")
        if not equals or not (key.startswith(OVERRIDABLE) or key == "threads"):
            raise ConfigError(f"{override!r}: only KEY=VALUE overrides of data.* and eval.* keys (and threads=N) apply to a trained model (its weights are fixed)")
        if OmegaConf.select(cfg, key, default=KeyError) is KeyError:
            raise ConfigError(f"{key} is not a key of the trained run's config: check the spelling against its config.yaml artifact")
    cfg.merge_with_dotlist(list(overrides))
    threads = cfg.threads
    if threads is not None and (isinstance(threads, bool) or not isinstance(threads, int) or threads < 1):
        raise ConfigError(f"threads={threads!r} is invalid: use a whole number of torch threads (1 or more), or leave it out for this machine's share")


def load_logged(run_id: str, uri: str, overrides: list[str]):
    """(a client of `uri`, the run, its logged model's URI, the model's config with `overrides`, the
    model on the CPU)."""
    check_uri(uri)
    client = RetryingClient(uri)
    try:
        source = client.get_run(run_id)
    except MlflowException:
        raise ConfigError(f"RUN_ID={run_id}: no such run at {redact(uri)}: copy the id from the run's page, or point --tracking-uri at its store") from None
    model_uri = lineage.logged_model_uri(source)
    if model_uri is None and lineage.model_left_out(source):
        raise ConfigError(f"run {run_id} has no logged model: it ran with tracking.log_model=false; retrain it with force=true tracking.log_model=true")
    if model_uri is None:
        raise ConfigError(f"run {run_id} has no logged model (it was trained before bench logged models, or did not finish): retrain it with force=true")
    mlflow.set_tracking_uri(uri)
    cfg = OmegaConf.create(mlflow.models.get_model_info(model_uri).metadata["config"])
    apply_overrides(cfg, overrides)
    cfg.tracking.uri = redact(uri)
    model = mlflow.pytorch.load_model(model_uri, map_location="cpu")
    if hasattr(model, "closed_loop"):  # the PredNet family's configured loop follows eval.closed_loop
        model.closed_loop = cfg.eval.closed_loop
    return client, source, model_uri, cfg, model


def evaluate(run_id: str, overrides: list[str], uri: str) -> dict[str, float]:
    client, source, model_uri, cfg, model = load_logged(run_id, uri, overrides)
    with SharedCores(cfg.threads) as cores:  # a slot of the machine's cores, as a training run holds one (bench.run.cores)
        datamodule = build("data", cfg.data)
        check_settings(cfg, datamodule, model)
        set_up(datamodule)
        task = PredictionTask(model, None, Evaluation(datamodule.seq_len, cfg.eval.context, cfg.eval.horizon, datamodule.subsets))
        trainer = tester(cfg, logger=False, callbacks=[cores], enable_progress_bar=False, enable_checkpointing=False)

        known = source.data.tags
        tags = {key: known[key] for key in ("model", "data") if key in known} | {"seed": str(cfg.data.get("seed", known.get("seed", "")))}
        tags |= {"data_hash": datamodule.data_hash, **source_tags(("bench.evaluate", *run_modules(cfg)[1:])), "evaluates_run": run_id, "evaluated_model": model_uri}
        tags |= {"evaluate_overrides": " ".join(overrides)} if overrides else {}
        tags |= {"torch_threads_why": cores.why}
        run_id_new = client.create_run(source.info.experiment_id, run_name=f"eval-{source.info.run_name}", tags=tags).info.run_id
        try:
            log_config(client, run_id_new, cfg)
            client.log_inputs(run_id_new, datasets=lineage.dataset_inputs(tags.get("data", "data"), OmegaConf.to_container(cfg.data), datamodule, splits=("test",)))
            task.eval()
            scalars, curves = test(trainer, task, datamodule)
            log_results(client, run_id_new, scalars, curves)
            client.set_tag(run_id_new, "torch_threads", cores.used_tag)
            log_artifacts(client, run_id_new, model, datamodule, curves)
        except BaseException:
            client.set_terminated(run_id_new, "FAILED")
            raise
        client.set_terminated(run_id_new, "FINISHED")
        print(f"evaluated {model_uri} of run {run_id} as run {run_id_new}", flush=True)
        trained = f"{known.get('config_hash', '?')} (the trained run's)"
        print_results(scalars, {**tags, "config_hash": trained}, where_to_view(uri, source.info.experiment_id, run_id_new))
        return scalars


def run_command(prog: str, doc: str, action, run_help: str, metavar: str, overrides_help: str, argv: list[str] | None, target: str = "RUN_ID") -> None:
    """The command line of a command on a logged run (bench.evaluate, bench.control) or sweep
    (bench.extend, target="SWEEP"): `action(target, overrides, uri)`, bad input as one line and exit code 2."""
    parser = argparse.ArgumentParser(prog=prog, description=doc.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run_id", metavar=target, help=run_help)
    parser.add_argument("overrides", nargs="*", metavar=metavar, help=overrides_help)
    parser.add_argument("--tracking-uri", default=os.environ.get("MLFLOW_TRACKING_URI", "sqlite:///mlflow.db"), help=f"the tracking store holding the {target.lower().replace('_id', '')}")
    args = parser.parse_args(argv)
    quiet.install()
    try:
        action(args.run_id, args.overrides, args.tracking_uri)
    except ConfigError as error:
        print(f"error: {error}", file=sys.stderr, flush=True)
        raise SystemExit(2) from None


def main(argv: list[str] | None = None) -> None:
    run_command("python -m bench.evaluate", __doc__, evaluate, "the MLflow run whose logged model to evaluate", "KEY=VALUE", "data.* and eval.* settings to evaluate under", argv)


if __name__ == "__main__":
    main()
