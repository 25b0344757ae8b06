"""Sweeps: a Hydra multirun is one MLflow parent run with a child run per job, and ends with its report.

`SweepCallback` (registered under `hydra.callbacks` in conf/config.yaml) runs in the launching
process: before any job it creates the MLflow database, the experiment and the parent run (parallel
jobs on a new SQLite file otherwise race in its schema migration); after the last job it writes the
report (bench.report), closes the parent run, and exits non-zero if a job failed. The jobs run in
that process (basic launcher) or in joblib's worker processes (`hydra/launcher=joblib`); they learn
their sweep from environment variables the callback sets, which the workers inherit, and join it
(bench.run.job).

Threads: joblib's workers get OMP_NUM_THREADS = cores // n_jobs from joblib itself, and torch
follows it, so parallel jobs do not oversubscribe the CPU (1 thread each with n_jobs=2 on 2 cores).
`threads=N` still overrides it per job.
"""

from __future__ import annotations

import atexit
import contextlib
import copy
import json
import logging
import os
import secrets
import shlex
import signal
import socket
import sys
import threading
import time
from pathlib import Path

from filelock import FileLock, Timeout
from hydra._internal.config_loader_impl import ConfigLoaderImpl
from hydra._internal.core_plugins.basic_sweeper import BasicSweeper
from hydra.core.global_hydra import GlobalHydra
from hydra.core.override_parser.overrides_parser import OverridesParser
from hydra.experimental.callback import Callback
import pandas as pd
from omegaconf import DictConfig, OmegaConf, open_dict

from bench.config.identity import config_hash, redact
from bench.errors import ConfigError
from bench.report.build import write_report
from bench.run.job import PARENT_RUN_ID, SWEEP_ID
from bench.tracking import selection
from bench.tracking.provenance import code_changed, code_version, run_modules, source_tags
from bench.tracking.store import RetryingClient, ensure_experiment, latest_run
from bench.tracking.uris import check_uri, ui_url, where_to_view

log = logging.getLogger("bench")

BASIC_SWEEPER = f"{BasicSweeper.__module__}.{BasicSweeper.__name__}"


def job_overrides(config: DictConfig) -> list[list[str]]:
    """The override list of every job of the multirun `config`, in job order: Hydra's basic
    sweeper's own split of hydra.sweeper.params (a preset's lists) and the command line's overrides."""
    sweeper = config.hydra.sweeper.get("_target_")
    if sweeper != BASIC_SWEEPER:
        raise LookupError(f"hydra.sweeper {sweeper} chooses its jobs as it runs")
    arguments = [f"{key}={value}" for key, value in (config.hydra.sweeper.params or {}).items()]  # as BasicSweeper._parse_config
    arguments += list(config.hydra.overrides.task)
    overrides = OverridesParser.create(config_loader=GlobalHydra.instance().config_loader()).parse_overrides(arguments)
    return [list(job) for batch in BasicSweeper.split_arguments(overrides, None) for job in batch]


def job_configs(config: DictConfig, compose_each: bool = False) -> list[DictConfig]:
    """The config of every job of the multirun `config`, as its job will see it (without `hydra`),
    composed by the running Hydra's config loader as the launchers compose it
    (ConfigLoader.load_sweep_config). One composition takes about 0.2 s, so jobs that choose the
    same config groups share one, composed with their group overrides (model=..., experiment=...),
    and each applies its value overrides (seed=1, model.num_gu=4) to a copy, as Hydra applies them
    after composing; `compose_each` composes every job (tests check both agree)."""
    loader = GlobalHydra.instance().config_loader()
    parser = OverridesParser.create(config_loader=loader)
    bases, jobs = {}, []
    for job in job_overrides(config):
        if compose_each:
            cfg = loader.load_sweep_config(config, job)
        else:
            parsed = parser.parse_overrides(job)
            groups = tuple(o.input_line for o in parsed if loader.repository.group_exists(o.key_or_group))
            if groups not in bases:
                bases[groups] = loader.load_sweep_config(config, list(groups))
            cfg = copy.deepcopy(bases[groups])
            ConfigLoaderImpl._apply_overrides_to_config([o for o in parsed if o.input_line not in groups], cfg)
        with open_dict(cfg):
            del cfg["hydra"]  # as hydra's run_job hands it to the task
        jobs.append(cfg)
    return jobs


def code_changes(config: DictConfig) -> str:
    """How many configurations of the multirun `config` will be retrained as new runs because the
    newest run of their config_hash ran other code (provenance.code_changed: it would have been
    reused or resumed otherwise), and which commits those runs came from; '' if none."""
    jobs, stores, stale = job_configs(config), {}, []
    for cfg in jobs:
        uri = cfg.tracking.uri
        if cfg.get("reuse") != "same_code" or (uri.startswith("sqlite:///") and not Path(uri[len("sqlite:///") :].split("?")[0]).expanduser().exists()):
            continue  # reuse=any_code (or a bad value, which the job refuses), or a new database: no runs to replace
        if (uri, cfg.tracking.experiment) not in stores:
            client = RetryingClient(uri)
            experiment = client.get_experiment_by_name(cfg.tracking.experiment)
            stores[uri, cfg.tracking.experiment] = client, experiment and experiment.experiment_id
        client, experiment_id = stores[uri, cfg.tracking.experiment]
        key = config_hash(cfg)
        run = latest_run(client, experiment_id, key) if experiment_id else None
        if code_changed(run, cfg, Path(cfg.checkpoint_dir) / key / "last.ckpt", code_version(run_modules(cfg))):
            stale.append(run)
    if not stale:
        return ""
    shas = {run.data.tags.get("git_sha", "unknown") for run in stale}
    commits = ", ".join(sorted(sha[:7] + ("-dirty" if sha.endswith("-dirty") else "") if sha != "unknown" else "an unknown commit" for sha in shas))
    return f"{len(stale)} of {len(jobs)} configurations retrained, their code changed (old runs from {commits})"


def code_note(config: DictConfig) -> str:
    """code_changes(config), or why it could not be counted; never raises (the sweep goes on)."""
    started = time.perf_counter()
    try:
        note = code_changes(config)
    except Exception as error:  # the jobs still decide for themselves, each saying so on its `retraining:` line
        log.debug("could not count the configurations retrained for changed code", exc_info=error)
        return f"configurations retrained for changed code not counted ({type(error).__name__}: {str(error).strip().splitlines()[0] if str(error).strip() else ''})"
    log.debug("counted the configurations retrained for changed code in %.2f s", time.perf_counter() - started)
    return note


@contextlib.contextmanager
def stop_on_error():
    """Hydra turns a callback's exception into a warning and carries on; a sweep that cannot have
    its parent run must stop instead: one line for a ConfigError (exit 2), a traceback otherwise."""
    try:
        yield
    except ConfigError as error:
        print(f"error: {error}", file=sys.stderr, flush=True)
        raise SystemExit(2) from None
    except Exception:
        log.exception("the sweep could not start")
        raise SystemExit(1) from None


def interrupt(signum, frame) -> None:
    raise KeyboardInterrupt(f"signal {signal.Signals(signum).name}")


def terminate_as_interrupt() -> None:
    """SIGTERM (`kill`, `scancel`, a container stopping) ends the sweep as ^C does: through every
    handler that marks a run KILLED or FAILED, where by default it ended the process at once and
    left its runs RUNNING. Lightning adds its own handler during a fit and calls this one after it."""
    if threading.current_thread() is threading.main_thread() and signal.getsignal(signal.SIGTERM) is signal.SIG_DFL:
        signal.signal(signal.SIGTERM, interrupt)


def fail_orphans(client: RetryingClient, experiment_id: str, sweep_id: str, wait_s: float = 10.0) -> list[str]:
    """Mark FAILED the runs of sweep `sweep_id` left RUNNING whose configuration lock no process
    holds (bench.run.app.config_lock: the kernel frees it when its holder dies), waiting up to
    `wait_s` for a worker that is still dying; returns their ids. A run whose lock is held stays
    as it is: a live process is training it."""
    jobs = selection.sweep_runs(client, [experiment_id], sweep_id)
    failed = []
    running = jobs[(jobs.status == "RUNNING") & (selection.column(jobs, "tags.sweep_parent") != "true")]
    for run in running.to_dict("records"):
        if not isinstance(run.get("params.checkpoint_dir"), str) or not isinstance(run.get("tags.config_hash"), str):
            continue  # not yet a training run's (its params come first)
        folder = Path(run["params.checkpoint_dir"])
        lock = FileLock(folder / f"{run['tags.config_hash']}.lock", fallback_to_soft=False, preserve_lock_file=True)  # config_lock's file
        try:
            lock.acquire(timeout=wait_s)
        except Timeout:
            continue
        try:
            client.set_terminated(run["run_id"], "FAILED")
            failed.append(run["run_id"])
        finally:
            lock.release()
    return failed


def end_dead_sweeps(client: RetryingClient, experiment_id: str) -> list[tuple[str, list[str]]]:
    """Mark KILLED the parent runs that sweeps on this machine left RUNNING when their process died
    with no handler run (kill -9, the OOM killer, a restart): the kernel has dropped each one's
    sweep lock. A dead sweep with local workers (basic, joblib) also has the runs it was training
    FAILED, as `abandon` fails them; a SLURM or Ray sweep's jobs may go on without it and are left
    as they are. Returns each ended sweep's id with the runs failed."""
    host = socket.gethostname()  # a lock is judged only where it was taken: flock over a network filesystem may not be seen
    found = client.search_runs([experiment_id], f"tags.sweep_parent = 'true' and attributes.status = 'RUNNING' and tags.sweep_host = '{host}'")
    ended = []
    for parent in found:
        path = Path(parent.data.tags.get("sweep_lock", ""))
        if not path.is_file():
            continue  # its folder is gone, or not on this machine: it cannot be judged
        lock = FileLock(path, fallback_to_soft=False)
        try:
            lock.acquire(blocking=False)
        except Timeout:
            continue  # its process is alive
        try:
            if client.get_run(parent.info.run_id).info.status != "RUNNING":
                continue  # it ended as the lock was taken
            client.set_terminated(parent.info.run_id, "KILLED")
            path.unlink(missing_ok=True)
            sweep_id = parent.data.tags["sweep_id"]
            local = parent.data.tags.get("sweep_workers") == "local"
            ended.append((sweep_id, fail_orphans(client, experiment_id, sweep_id, wait_s=0) if local else []))
        finally:
            lock.release()
    return ended


class SweepCallback(Callback):
    """One MLflow parent run per multirun, its report when the last job ends, and a non-zero exit
    listing the jobs that failed."""

    def __init__(self, reports_dir: str = "reports"):
        self.reports_dir = reports_dir

    def on_multirun_start(self, config: DictConfig, **kwargs) -> None:
        uri = config.tracking.uri
        preset = config.hydra.runtime.choices.get("experiment")
        # the random part keeps two sweeps started in the same second apart (runs, report folders)
        self.sweep_id = f"{preset or 'sweep'}-{time.strftime('%Y%m%d-%H%M%S')}-{secrets.token_hex(2)}"
        launcher = str(config.hydra.launcher.get("_target_", ""))
        # joblib's workers run on this machine and die with the sweep; a SLURM or Ray job may outlive it, still training
        self.local_workers = "joblib" in launcher
        # held until the sweep ends, or dropped by the kernel when its process dies: how a later sweep tells a dead one
        self.lock = FileLock(Path(config.checkpoint_dir).resolve() / "sweeps" / f"{self.sweep_id}.lock", fallback_to_soft=False)
        tags = {
            "sweep_id": self.sweep_id,
            "sweep_parent": "true",
            "command": redact(shlex.join(["python", "-m", "bench", *sys.argv[1:]])),  # no user:password@ of a URI
            **source_tags(),  # git_sha among them
            **({"preset": preset} if preset else {}),
            **({selection.CONTRASTS_TAG: json.dumps(list(config.report.contrasts))} if OmegaConf.select(config, "report.contrasts") else {}),
            "sweep_lock": self.lock.lock_file,
            "sweep_host": socket.gethostname(),
            "sweep_workers": "local" if self.local_workers or launcher.endswith(".BasicLauncher") else "remote",
        }
        first = f"sweep {self.sweep_id} from {tags['git_sha']}"
        notes = ["UNCOMMITTED changes to code or config; every run is tagged git_dirty=true"] if tags.get("git_dirty") == "true" else []
        with stop_on_error():
            try:
                check_uri(uri)
            except ConfigError:
                print(": ".join([first, *notes]), flush=True)
                raise
            notes += list(filter(None, [code_note(config)]))  # reads MLflow, but creates nothing
            print(": ".join([first, "; ".join(notes)]) if notes else first, flush=True)  # the first line, before MLflow's
            self.experiment_id = ensure_experiment(uri, config.tracking.experiment)  # creates the database, once, here
            Path(self.lock.lock_file).parent.mkdir(parents=True, exist_ok=True)
            self.lock.acquire()  # before the parent run exists: no sweep sees it RUNNING with a free lock
            client = RetryingClient(uri)
            self.parent_id = client.create_run(self.experiment_id, run_name=self.sweep_id, tags=tags).info.run_id
            for sweep_id, failed in end_dead_sweeps(client, self.experiment_id):
                print(f"  marked KILLED sweep {sweep_id}, whose process died without ending it" + (f", and FAILED what it was training: run {', '.join(failed)}" if failed else ""), flush=True)
        os.environ[SWEEP_ID], os.environ[PARENT_RUN_ID] = self.sweep_id, self.parent_id
        atexit.register(self.abandon, uri)  # an interrupted sweep never reaches on_multirun_end, which unregisters it
        terminate_as_interrupt()
        print(f"  parent run: {where_to_view(uri, self.experiment_id, self.parent_id)}", flush=True)
        print(f"  its runs: {ui_url(uri, self.experiment_id)} (search tags.sweep_id = '{self.sweep_id}')", flush=True)
        print(f"  the report goes to {Path(self.reports_dir) / self.sweep_id}/", flush=True)

    def __getstate__(self) -> dict:
        """joblib's launcher sends the callbacks to its workers: the lock stays in the sweep's process."""
        return {key: value for key, value in self.__dict__.items() if key != "lock"}

    def unlock(self) -> None:
        """The sweep has ended its parent run: its lock (and the lock's file) can go."""
        self.lock.release()
        Path(self.lock.lock_file).unlink(missing_ok=True)

    def abandon(self, uri: str) -> None:
        """At exit without on_multirun_end (^C, SIGTERM, an exception out of the launcher): the
        parent run is KILLED, not left RUNNING; running the sweep again finishes its jobs. joblib's
        workers die with the sweep by SIGKILL (loky's), so the runs they were training are FAILED
        here, as a job's run in this process is by its own handler."""
        client = RetryingClient(uri)
        client.set_terminated(self.parent_id, "KILLED")
        self.unlock()
        if self.local_workers and (failed := fail_orphans(client, self.experiment_id, self.sweep_id)):
            print(f"sweep {self.sweep_id}: marked FAILED what its stopped workers were training: run {', '.join(failed)}", file=sys.stderr, flush=True)

    def on_multirun_end(self, config: DictConfig, **kwargs) -> None:
        atexit.unregister(self.abandon)
        for name in (SWEEP_ID, PARENT_RUN_ID):
            os.environ.pop(name, None)
        uri = config.tracking.uri
        client = RetryingClient(uri)
        folder = self.write_report(uri)
        jobs = selection.sweep_runs(client, [self.experiment_id], self.sweep_id)
        jobs = jobs[jobs.run_id != self.parent_id]
        failed = jobs[jobs.status != "FINISHED"]
        client.set_terminated(self.parent_id, "FINISHED" if folder and not len(failed) else "FAILED")
        self.unlock()
        if len(failed):
            failed = failed.assign(
                job=pd.to_numeric(selection.column(failed, "tags.sweep_job")).fillna(0),
                what=selection.column(failed, "tags.overrides").where(lambda overrides: overrides != "", failed.run_name),
                why=selection.column(failed, "tags.error").where(lambda error: error != "", failed.status),
            ).sort_values("job")
            lines = [f"sweep {self.sweep_id}: {len(failed)} of {len(jobs)} jobs failed:"]
            lines += [f"  [{run.what}] {run.why}" for run in failed.itertuples()]
            print("\n".join(lines), file=sys.stderr, flush=True)
        if len(failed) or folder is None:
            raise SystemExit(1)

    def write_report(self, uri: str) -> Path | None:
        """The sweep's report folder, or None (logged) if it could not be written."""
        try:
            folder = write_report(uri, self.sweep_id, self.reports_dir)
        except Exception:
            log.exception("sweep %s: the report could not be written; retry with `python -m bench.report %s`", self.sweep_id, self.sweep_id)
            return None
        print(f"report: {folder / 'report.md'} (also report.html, results.csv, summary.csv, contrasts.csv); view the sweep: {where_to_view(uri, self.experiment_id, self.parent_id)}", flush=True)
        return folder
