"""`python -m bench.control RUN_ID [plan.KEY=VALUE ...]`: does the model plan well? Control with the
run's logged model in the loop, scored by task success, as a new run that points at the first (tag
`controls_run`).

    python -m bench.control RUN_ID                        # conf/plan/cem.yaml's budget
    python -m bench.control RUN_ID plan.episodes=50 plan.horizon=6

On `plan.episodes` held-out episodes of the run's world (data/control.py: the goal is the frame the
episode's own actions reach `plan.horizon` steps after its first `plan.context` frames), the same
planner (control/planner.py: CEM, receding horizon) acts with three models of the world in turn,
from the same state and with the same random draws:
- `model`: the run's model, in its closed loop from the true frames seen so far;
- `random`: no planning, a uniformly random action each step (the floor);
- `oracle`: the world's own simulator, each candidate played and then restored (the ceiling).
Logged: `control/success` (share of episodes that reached the goal within the world's tolerance
in the step budget), `control/final_distance` (in the world's unit, tag `distance_unit`),
`control/plan_s` (seconds of planning per control step), each also as `control/random_*` and
`control/oracle_*`, and `control_strips.png` (a success and a failure of the model's). Random and
oracle do not use the model, so every model planned on the same world and plan shares them: they
are computed once and cached in `plan.cache_dir` (`references`). The store is --tracking-uri, else
$MLFLOW_TRACKING_URI, else sqlite:///mlflow.db.
"""

from __future__ import annotations

import importlib.metadata
import time
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path

import numpy as np
import torch
from hydra.experimental.callback import Callback
from omegaconf import OmegaConf

import data
from bench.config.components import build
from bench.config.identity import config_hash
from bench.config.paths import config_dir
from bench.control.planner import CEM, frame_cost, model_costs, simulator_costs
from bench.errors import ConfigError
from bench.evaluate import load_logged, run_command
from bench.run import figures, ranks
from bench.run.cores import SharedCores
from bench.tracking.provenance import run_modules, source_tags
from bench.tracking.selection import EPISODE_FIELDS, EPISODES_ARTIFACT
from bench.tracking.store import RetryingClient, ensure_experiment, latest_run, log_config, log_results
from bench.tracking.uris import where_to_view
from data import cache
from data.control import ControlEpisode
from data.episodes import source_hash

PLANNERS = ("model", "random", "oracle")
REFERENCES = ("random", "oracle")  # the planners that do not use the model


def plan_config(overrides: list[str]):
    """conf/plan/cem.yaml with plan.KEY=VALUE overrides (existing keys only)."""
    plan = OmegaConf.load(Path(config_dir()) / "plan" / "cem.yaml")
    for override in overrides:
        key, equals, _ = override.partition("=")
        if not equals or not key.startswith("plan.") or key.removeprefix("plan.") not in plan:
            raise ConfigError(f"{override!r}: use plan.KEY=VALUE with a key of conf/plan/cem.yaml ({', '.join(plan)}), or threads=N")
    plan = OmegaConf.merge({"plan": plan}, OmegaConf.from_dotlist(overrides)).plan
    for key in ("episodes", "context", "horizon", "samples", "iterations", "elites"):
        if not isinstance(plan[key], int) or plan[key] < 1:
            raise ConfigError(f"plan.{key}={plan[key]!r} is invalid: use a whole number, 1 or more")
    if not isinstance(plan.blur, (int, float)) or plan.blur < 0:
        raise ConfigError(f"plan.blur={plan.blur!r} is invalid: use a width in pixels, 0 (plain pixel MSE) or more")
    if plan.split not in ("val", "test"):
        raise ConfigError(f"plan.split={plan.split!r} is invalid: use val (to choose the plan's settings) or test (the final numbers)")
    if plan.elites > plan.samples:
        raise ConfigError(f"plan.elites={plan.elites} is more than plan.samples={plan.samples}: keep at most as many elites as samples")
    return plan


def act(episode: ControlEpisode, planner: str, model, cem: CEM, space, horizon: int, blur: float, generator: np.random.Generator) -> dict:
    """One episode with one planner: the simulator is put back where it started afterwards."""
    simulator, start = episode.simulator, episode.simulator.save()
    frames, actions, plan_s, tied = list(episode.frames), list(episode.actions), [], 0
    cost = frame_cost(episode.goal, blur)
    for step in range(horizon):
        if simulator.distance() <= episode.tolerance:
            break
        started = time.perf_counter()
        if planner == "random":
            action = space.sample(generator, ())
        else:
            past = torch.stack(actions) if actions else episode.actions  # [c - 1, A], empty at c = 1
            costs = model_costs(model, torch.stack(frames), past, cost) if planner == "model" else simulator_costs(simulator, cost)
            action = cem.plan(costs, space, horizon - step, generator)[0]
            plan_s.append(time.perf_counter() - started)
            tied += cem.tied
        simulator.act(action)
        frames.append(simulator.observe())
        actions.append(action)
    distance = simulator.distance()
    simulator.restore(start)
    executed = actions[len(episode.actions) :]
    return {
        "success": distance <= episode.tolerance, "distance": distance, "plan_s": plan_s, "tied": tied, "redrawn": episode.redrawn,
        "frames": frames, "actions": executed, "goal": episode.goal,
    }  # fmt: skip


def play(episodes: Iterable[ControlEpisode], planners: tuple[str, ...], model, cem: CEM, space, plan) -> dict[str, list[dict]]:
    """Each planner on each episode, from the same state and with the same draws (episode i's
    generator is seeded by (plan.seed, i)). The episodes come one at a time and each is closed
    before the next is built: fifty open line-tracer episodes held about 4 GB."""
    done = {planner: [] for planner in planners}
    for index, episode in enumerate(episodes):
        try:
            for planner in planners:
                done[planner].append(act(episode, planner, model, cem, space, plan.horizon, plan.blur, np.random.default_rng([plan.seed, index])))
        finally:
            episode.simulator.close()
    return done


def outcome(done: list[dict]) -> dict[str, torch.Tensor]:
    """Episodes' results as tensors: success and final distance per episode, planning seconds per step."""
    return {
        "success": torch.tensor([r["success"] for r in done]),
        "distance": torch.tensor([r["distance"] for r in done], dtype=torch.float64),
        "plan_s": torch.tensor([s for r in done for s in r["plan_s"]], dtype=torch.float64),
    }


def episodes_table(planned: list[dict], shared: dict[str, dict[str, torch.Tensor]]):
    """One row per episode and planner (EPISODES_ARTIFACT): whether it reached the goal and the
    distance left; for the model also the steps it acted, those on which CEM's candidates all tied,
    and the draws left out before the episode. The planners played the same episodes from the same
    state, so a report pairs them (and two models) episode by episode."""
    import pandas as pd

    rows = [{"episode": i, "planner": "model", "success": bool(r["success"]), "final_distance": r["distance"], "steps": len(r["actions"]),
             "tied_steps": r["tied"], "redrawn": r["redrawn"]} for i, r in enumerate(planned)]  # fmt: skip
    for planner, result in shared.items():
        rows += [{"episode": i, "planner": planner, "success": bool(s), "final_distance": float(d)} for i, (s, d) in enumerate(zip(result["success"], result["distance"]))]
    return pd.DataFrame(rows, columns=EPISODE_FIELDS)


def code_hash() -> str:
    """Hash of what the reference planners' results follow from besides the settings: the worlds
    (the data package, its assets included), the planner and this file."""
    files = sorted(path for path in Path(data.__file__).parent.rglob("*") if path.is_file() and "__pycache__" not in path.parts)
    return source_hash([*files, Path(__file__).with_name("planner.py"), Path(__file__)])


def references(cfg_data, plan, episodes: Callable[[], Iterable[ControlEpisode]], cem: CEM, space) -> tuple[dict[str, dict[str, torch.Tensor]], str]:
    """Random actions and the oracle on the episodes that `episodes()` builds (only when they are not
    cached yet), and the name of their cache entry. Neither uses
    the model, so they are computed once per world and plan and read back after: a study planning
    six models per seed plays the oracle once per seed, not six times. Keyed by the world's settings,
    the plan, the code (code_hash) and PyBullet's version; their plan_s is the first run's."""
    settings = {
        "data": {key: value for key, value in OmegaConf.to_container(cfg_data, resolve=True).items() if key != "cache_dir"},
        "plan": {key: value for key, value in OmegaConf.to_container(plan).items() if key != "cache_dir"},
        "code": code_hash(),
        "pybullet": importlib.metadata.version("pybullet"),
    }
    name = f"control-{cache.settings_key(settings)}"
    with cache.locked(plan.cache_dir, name):  # the jobs of a sweep: one plays them, the others wait
        tensors = cache.load(plan.cache_dir, name, settings)
        if tensors is None:
            cache.ensure_writable(plan.cache_dir)  # before spending the time
            done = play(episodes(), REFERENCES, None, cem, space, plan)
            tensors = {f"{planner}/{key}": value for planner in REFERENCES for key, value in outcome(done[planner]).items()}
            cache.save(plan.cache_dir, name, tensors, settings)
    return {planner: {key: tensors[f"{planner}/{key}"] for key in ("success", "distance", "plan_s")} for planner in REFERENCES}, name


def control(run_id: str, overrides: list[str], uri: str) -> dict[str, float]:
    threads = [override for override in overrides if override.partition("=")[0] == "threads"]  # as bench.evaluate takes it
    plan = plan_config([override for override in overrides if override not in threads])
    client, source, model_uri, cfg, model = load_logged(run_id, uri, threads)
    with SharedCores(cfg.threads) as cores:  # a slot of the machine's cores, as a training run holds one (bench.run.cores)
        datamodule = build("data", cfg.data)
        world = source.data.tags.get("data", "this world")
        if not hasattr(datamodule, "control_episodes"):
            raise ConfigError(f"data={world} has no control episodes: a world needs control_episodes() for bench.control (data/control.py; minimal, push and linetracer have them)")
        model.eval()

        def episodes() -> Iterator[ControlEpisode]:  # each played at this process's share of the cores as it is then
            for episode in datamodule.control_episodes(plan.episodes, plan.context, plan.horizon, plan.seed, plan.split):
                cores.recount()
                yield episode

        cem, space = CEM(plan.samples, plan.iterations, plan.elites, plan.smoothing), datamodule.action_space
        planned = play(episodes(), ("model",), model, cem, space, plan)["model"]
        shared, entry = references(cfg.data, plan, episodes, cem, space)
        outcomes = {"model": outcome(planned), **shared}

        scalars = {}
        for planner, result in outcomes.items():
            prefix = "control/" if planner == "model" else f"control/{planner}_"
            scalars[f"{prefix}success"] = float(result["success"].double().mean())
            scalars[f"{prefix}final_distance"] = float(result["distance"].mean())
            if planner != "random":
                scalars[f"{prefix}plan_s"] = float(result["plan_s"].mean()) if len(result["plan_s"]) else 0.0
        steps = sum(len(r["plan_s"]) for r in planned)
        scalars["control/tied_share"] = sum(r["tied"] for r in planned) / steps if steps else 0.0  # 1: the model ignores the action
        scalars["control/redrawn_episodes"] = float(sum(r["redrawn"] for r in planned))

        known = source.data.tags
        tags = {key: known[key] for key in ("model", "data", "seed") if key in known}
        tags |= {**source_tags(("bench.control.loop", *run_modules(cfg)[1:])), "controls_run": run_id, "evaluated_model": model_uri, "distance_unit": datamodule.distance_unit, "control_references": entry}
        tags |= {"torch_threads": cores.used_tag, "torch_threads_why": cores.why}
        new_id = client.create_run(source.info.experiment_id, run_name=f"control-{source.info.run_name}", tags=tags).info.run_id
        try:
            log_config(client, new_id, OmegaConf.merge(cfg, {"plan": plan}))
            log_results(client, new_id, scalars, {})
            client.log_text(new_id, episodes_table(planned, shared).to_csv(index=False), EPISODES_ARTIFACT)
            shown = [(f"{'success' if r['success'] else 'failure'} (episode {i})", r) for i, r in first_of_each(planned)]
            if shown:
                client.log_figure(new_id, figures.control_strips(shown, space), "control_strips.png")
        except BaseException:
            client.set_terminated(new_id, "FAILED")
            raise
        client.set_terminated(new_id, "FINISHED")
        print(f"controlled with {model_uri} of run {run_id} as run {new_id}: {plan.episodes} episodes, goal {plan.horizon} steps ahead", flush=True)
        for planner in PLANNERS:
            prefix = "control/" if planner == "model" else f"control/{planner}_"
            print(f"  {planner:<7} success {scalars[prefix + 'success']:.2f}  final distance {scalars[prefix + 'final_distance']:.2f} {datamodule.distance_unit}", flush=True)
        print(f"view it: {where_to_view(uri, source.info.experiment_id, new_id)}", flush=True)
        return scalars


def first_of_each(done: list[dict]) -> list[tuple[int, dict]]:
    """The first success and the first failure, by episode. A success that took no action (an
    episode that starts within tolerance of its goal: 0-2 of 50 on the line tracer) shows nothing
    of the plan, so the first one that acted is preferred."""
    found = {}
    for index, result in enumerate(done):
        key = result["success"]
        if key not in found or (key and not found[key][1]["actions"] and result["actions"]):
            found[key] = (index, result)
    return [found[key] for key in (True, False) if key in found]


class ControlEachJob(Callback):
    """A Hydra callback: after each job of a sweep, its run's model plans (`control`), unless a
    FINISHED control run of that run with the same plan exists, so a rerun sweep adds none. Set by
    `hydra.callbacks.control` (conf/experiment/control_comparison.yaml), with `overrides` of plan.*."""

    def __init__(self, overrides: list[str] = ()):
        self.overrides = list(overrides)

    def on_job_end(self, config, job_return, **kwargs) -> None:
        cfg = job_return.cfg  # the job's config without hydra's node, as the task saw it
        if job_return.status.name != "COMPLETED" or not ranks.is_leader():
            return
        uri, plan = cfg.tracking.uri, plan_config(self.overrides)
        client = RetryingClient(uri)
        run = latest_run(client, ensure_experiment(uri, cfg.tracking.experiment), config_hash(cfg))
        if run is None or run.info.status != "FINISHED":
            return
        wanted = {f"plan.{key}": str(value) for key, value in plan.items()}
        done = client.search_runs([run.info.experiment_id], f"tags.controls_run = '{run.info.run_id}' and attributes.status = 'FINISHED'")
        if any(wanted.items() <= other.data.params.items() for other in done):
            print(f"control: run {run.info.run_id} already has a FINISHED control run with this plan", flush=True)
            return
        control(run.info.run_id, self.overrides, uri)


def main(argv: list[str] | None = None) -> None:
    run_command("python -m bench.control", __doc__, control, "the MLflow run whose logged model plans", "plan.KEY=VALUE", "keys of conf/plan/cem.yaml", argv)


if __name__ == "__main__":
    main()
