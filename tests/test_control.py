"""bench.control: the planner with the world's own simulator (the oracle) reaches goals that random
actions do not, a model blind to the action plans no better than random, and a run's logged model
plans from the tracking store as a run of its own."""

from __future__ import annotations

import functools

import numpy as np
import pandas as pd
import pybullet
import pytest
import torch
from conftest import JOB_QUICK, LOGGED, QUICK, run_cli
from mlflow import MlflowClient

from bench.config.components import build
from bench.control.loop import act, control, first_of_each, outcome, plan_config, play, references
from bench.control.planner import CEM, frame_cost
from bench.run.cores import SharedCores
from bench.tracking.selection import EPISODES_ARTIFACT
from data import SettingError
from data.control import ActionSpace, ControlEpisode, drawn
from data.minimal import MinimalSimulator
from models.copylast import CopyLast


@pytest.fixture
def minimal(make_cfg):
    return build("data", make_cfg(["data=minimal"]).data)


def success(world, planner: str, model=None, episodes: int = 40) -> float:
    plan = plan_config([])
    cem = CEM(plan.samples, plan.iterations, plan.elites, plan.smoothing)
    done = play(world.control_episodes(episodes, plan.context, plan.horizon, plan.seed), (planner,), model, cem, world.action_space, plan)[planner]
    return float(np.mean([result["success"] for result in done]))


def test_the_oracle_reaches_goals_random_actions_do_not(minimal):
    """The goal is 5 moves of right or down away: random actions find the one order of them with
    probability C(10, 5) / 4^5 = 0.25 on average; CEM playing candidates in the simulator finds it."""
    (episode,) = minimal.control_episodes(1, 2, 5, 0)
    start = episode.simulator.save()
    assert 0 < episode.simulator.distance() <= 5  # reachable in the budget
    oracle, random = success(minimal, "oracle"), success(minimal, "random")
    assert oracle == 1.0 and random < 0.5, (oracle, random)
    assert episode.simulator.save() == start  # each planner starts from the episode's state


def test_a_model_blind_to_the_action_plans_no_better_than_random(minimal):
    blind, random = success(minimal, "model", CopyLast()), success(minimal, "random")
    assert blind < 0.5 and abs(blind - random) < 0.2, (blind, random)


def test_a_blind_model_ties_every_candidate_and_says_so(minimal):
    """CopyLast predicts the same frames whatever the action: CEM scores every candidate the same at
    every step, and the episode counts those steps (a report then labels such models' rows one
    measurement); the oracle's candidates differ."""
    plan = plan_config([])
    (episode,) = minimal.control_episodes(1, plan.context, plan.horizon, plan.seed)
    cem = CEM(plan.samples, plan.iterations, plan.elites, plan.smoothing)
    blind = act(episode, "model", CopyLast(), cem, minimal.action_space, plan.horizon, plan.blur, np.random.default_rng(0))
    oracle = act(episode, "oracle", None, cem, minimal.action_space, plan.horizon, plan.blur, np.random.default_rng(0))
    assert blind["tied"] == len(blind["plan_s"]) > 0 and oracle["tied"] < len(oracle["plan_s"])


def test_continuous_cem_refits_its_sampling_distribution():
    """A box action space: each iteration's elites move the Gaussian's mean and shrink its spread.
    The goal sequence (0.9, -0.9) three times is far out in the first Gaussian (mean 0, std 0.5):
    the best of 320 draws from it costs 0.84-1.77 (seeds 0-5; a CEM that never refits), while 10
    refits of 32 draws each reach 0.007-0.32."""
    target = torch.tensor([0.9, -0.9]).expand(3, 2)
    costs = lambda candidates: ((candidates - target) ** 2).flatten(1).sum(-1)  # noqa: E731
    for seed in range(6):
        best = CEM(samples=32, iterations=10, elites=4).plan(costs, ActionSpace("box", 2), 3, np.random.default_rng(seed))
        unrefit = CEM(samples=320, iterations=1, elites=4).plan(costs, ActionSpace("box", 2), 3, np.random.default_rng(seed))
        assert best.shape == (3, 2) and float(costs(best[None])[0]) < 0.5 < float(costs(unrefit[None])[0]), seed


def test_draws_without_a_goal_are_redrawn_and_counted():
    """A world's draw that has no goal worth acting for (push: no push; line tracer: within
    tolerance at the start, a success without acting) is left out and counted in the next episode."""
    marks = [None, "a", None, None, "b", "c"]
    episodes = list(drawn(3, lambda i: None if marks[i] is None else ControlEpisode(None, torch.zeros(1), torch.zeros(0), torch.zeros(1), 0.0), "never"))
    assert [episode.redrawn for episode in episodes] == [1, 2, 0]
    with pytest.raises(SettingError, match=r"^no goal: raise plan.horizon \(40 draws\)$"):
        list(drawn(2, lambda i: None, "no goal: raise plan.horizon"))


def test_a_blurred_cost_prefers_an_object_near_its_goal_to_one_out_of_view():
    """A bright pixel 2 px from its goal place, 6 px from it, and gone: plain pixel MSE ranks gone
    best and cannot tell near from far; blurred by 2 px, near is best and far is worst."""
    goal = torch.zeros(1, 16, 16)
    goal[0, 8, 8] = 1.0
    frames = torch.stack([goal.roll(2, -1), goal.roll(6, -1), torch.zeros_like(goal)])[:, None]  # [N, h=1, C, H, W]
    near, far, gone = frame_cost(goal)(frames)
    assert near == far > gone
    near, far, gone = frame_cost(goal, blur=2.0)(frames)
    assert near < gone < far
    assert frame_cost(goal, blur=2.0)(goal[None, None]) == 0


def test_random_and_oracle_are_played_once_per_world_and_plan(minimal, make_cfg, tmp_path, monkeypatch):
    """Every model planned on a world shares its random and oracle results: the first call plays
    them (as act does), a second one reads them back, and another plan or world seed plays anew."""
    world = make_cfg(["data=minimal"]).data
    plan = plan_config([f"plan.cache_dir={tmp_path}", "plan.episodes=6", "plan.samples=16", "plan.elites=4"])
    episodes = functools.partial(minimal.control_episodes, plan.episodes, plan.context, plan.horizon, plan.seed, plan.split)
    cem = CEM(plan.samples, plan.iterations, plan.elites, plan.smoothing)
    direct = outcome([act(e, "oracle", None, cem, minimal.action_space, plan.horizon, plan.blur, np.random.default_rng([plan.seed, i])) for i, e in enumerate(episodes())])
    first, entry = references(world, plan, episodes, cem, minimal.action_space)
    assert torch.equal(first["oracle"]["success"], direct["success"]) and torch.equal(first["oracle"]["distance"], direct["distance"])
    assert first["oracle"]["success"].all() and not first["random"]["success"].all()

    def played(*args):
        raise AssertionError("played again")

    monkeypatch.setattr("bench.control.loop.act", played)
    again, same = references(world, plan, played, cem, minimal.action_space)  # read back: no episode is even built
    assert same == entry and all(torch.equal(first[p][key], again[p][key]) for p in first for key in first[p])
    for other_world, other_plan in [(world, plan_config([f"plan.cache_dir={tmp_path}", "plan.episodes=6", "plan.samples=8", "plan.elites=4"])),
                                    (make_cfg(["data=minimal", "seed=1"]).data, plan)]:  # fmt: skip
        with pytest.raises(AssertionError, match="played again"):
            references(other_world, other_plan, episodes, cem, minimal.action_space)


def test_a_logged_model_plans_as_a_run_of_its_own(workdir, monkeypatch):
    trained = run_cli(["model=afa", "data=minimal", *QUICK, *LOGGED], workdir)
    assert trained.returncode == 0, trained.stderr[-3000:]
    client = MlflowClient(f"sqlite:///{workdir / 'mlflow.db'}")  # absolute: MLflow caches a store by its URI
    (run,) = client.search_runs([client.get_experiment_by_name("bench").experiment_id])
    with SharedCores(None):  # a run beside it: the planner takes its share of the cores, as a training run does
        result = run_cli([run.info.run_id, "plan.episodes=3", "plan.samples=16", "plan.elites=4"], workdir, module="bench.control")
    assert result.returncode == 0, result.stderr[-3000:]
    assert "oracle  success 1.00" in result.stdout
    (controlled,) = client.search_runs([run.info.experiment_id], f"tags.controls_run = '{run.info.run_id}'")
    assert controlled.info.status == "FINISHED" and controlled.data.tags["distance_unit"] == "cells"
    assert "bench runs on this machine" in controlled.data.tags["torch_threads_why"]
    fixed = run_cli([run.info.run_id, "plan.episodes=1", "plan.samples=16", "plan.elites=4", "threads=1"], workdir, module="bench.control")
    assert fixed.returncode == 0, fixed.stderr[-3000:]
    (pinned,) = client.search_runs([run.info.experiment_id], f"tags.controls_run = '{run.info.run_id}' and params.`plan.episodes` = '1'")
    assert pinned.data.tags["torch_threads_why"] == "threads=1"  # as bench.evaluate RUN_ID threads=N
    metrics = controlled.data.metrics
    for key in ("control/success", "control/final_distance", "control/plan_s", "control/random_success", "control/oracle_success", "control/oracle_final_distance"):
        assert key in metrics, key
    assert metrics["control/oracle_success"] == 1.0 and metrics["control/plan_s"] > 0
    assert controlled.data.params["plan.episodes"] == "3" and controlled.data.params["model.num_gu"] == "2"
    assert "control_strips.png" in {a.path for a in client.list_artifacts(controlled.info.run_id)}
    episodes = pd.read_csv(client.download_artifacts(controlled.info.run_id, EPISODES_ARTIFACT, str(workdir)))
    assert sorted(episodes.groupby("planner").size().items()) == [("model", 3), ("oracle", 3), ("random", 3)]
    model = episodes[episodes.planner == "model"]
    assert model.success.mean() == metrics["control/success"] and model.final_distance.mean() == pytest.approx(metrics["control/final_distance"])
    assert metrics["control/redrawn_episodes"] == 0 and 0 <= metrics["control/tied_share"] < 1  # afa reads the action

    # one episode open at a time, each closed after (a line tracer's holds a PyBullet client of ~75 MB):
    # the model's pass builds the 3 episodes, and the references' pass (not cached yet) 3 more
    built, closed, init, real_act = [], [], MinimalSimulator.__init__, act
    monkeypatch.setattr(MinimalSimulator, "__init__", lambda self, *args: (built.append(self), init(self, *args))[1])
    monkeypatch.setattr(MinimalSimulator, "close", lambda self: closed.append(self))

    def one_open(episode, *args):
        assert len(built) - len(closed) == 1, f"{len(built) - len(closed)} episodes open"
        return real_act(episode, *args)

    monkeypatch.setattr("bench.control.loop.act", one_open)
    control(run.info.run_id, ["plan.episodes=3", "plan.samples=16", "plan.elites=4", f"plan.cache_dir={workdir / 'cache'}"], f"sqlite:///{workdir / 'mlflow.db'}")
    assert len(built) == len(closed) == 6 and set(map(id, built)) == set(map(id, closed))

    bad = run_cli([run.info.run_id, "plan.horizn=4"], workdir, module="bench.control")
    assert bad.returncode == 2 and bad.stderr.strip().splitlines()[-1].startswith("error: 'plan.horizn=4': use plan.KEY=VALUE with a key of conf/plan/cem.yaml")


@pytest.mark.parametrize("name", ["push", "linetracer"])
def test_a_simulated_episode_starts_where_its_policy_left_it_and_is_put_back(make_cfg, name):
    """A PyBullet world's episode (push: at a push, its goal moving an object by GOAL_PUSH): the
    live simulator renders the context's last frame, and a planner's episode restores it exactly."""
    world = build("data", make_cfg([f"data={name}"]).data)
    (episode,) = world.control_episodes(1, 2, 5, 0)
    simulator = episode.simulator
    assert torch.equal(simulator.observe(), episode.frames[-1]) and simulator.distance() > episode.tolerance
    before = simulator.distance()
    result = act(episode, "random", None, CEM(4, 1, 2), world.action_space, 5, 0.0, np.random.default_rng(0))
    assert len(result["actions"]) == 5 and result["distance"] != before  # it moved, then was put back
    assert torch.equal(simulator.observe(), episode.frames[-1]) and simulator.distance() == before
    simulator.close()
    assert not pybullet.getConnectionInfo(simulator.sim.client)["isConnected"]


def test_a_sweep_plans_with_each_jobs_model_once(workdir):
    """hydra.callbacks.control (the control_comparison preset's) plans after each job; a rerun of
    the sweep skips the trained runs and adds no control run; the sweep's report shows control/success."""
    command = ["-m", "model=afa", "seed=0,1", *JOB_QUICK, *LOGGED, "+hydra.callbacks.control._target_=bench.control.loop.ControlEachJob",
               "+hydra.callbacks.control.overrides=['plan.episodes=2','plan.samples=8','plan.elites=2']"]  # fmt: skip
    first = run_cli(command, workdir)
    assert first.returncode == 0, first.stderr[-3000:]
    again = run_cli(command, workdir)
    assert again.returncode == 0 and again.stdout.count("already has a FINISHED control run with this plan") == 2, again.stdout[-3000:]
    client = MlflowClient(f"sqlite:///{workdir / 'mlflow.db'}")
    everything = client.search_runs([client.get_experiment_by_name("bench").experiment_id])
    controls = [run for run in everything if "controls_run" in run.data.tags]
    trained = {run.info.run_id for run in everything if run.data.tags.get("sweep_job") is not None and "controls_run" not in run.data.tags}
    assert len(controls) == 2 and {run.data.tags["controls_run"] for run in controls} == trained and len(trained) == 2
    assert all(run.data.params["plan.episodes"] == "2" for run in controls)
    reports = list(workdir.glob("reports/*/summary.csv"))  # one per sweep: the rerun's counts the reused runs
    assert len(reports) == 2 and all("control/success_centre" in pd.read_csv(report).columns for report in reports)


def test_a_plan_is_chosen_on_val_episodes_and_scored_on_test(minimal):
    """plan.split=val draws its episodes from the validation part of sequence space, test from the
    test part (two other draws: in a world this small a few episodes coincide in start, first move
    and goal); any other split is refused."""
    def draw(split):
        return [(tuple(e.frames.flatten().tolist()), tuple(e.goal.flatten().tolist())) for e in minimal.control_episodes(30, 2, 5, 0, split)]

    val, test = draw("val"), draw("test")
    assert sum(a == b for a, b in zip(val, test)) < 5 and len(set(val) & set(test)) < 10
    assert draw("test") == test  # the same episodes for every planner and every rerun
    assert plan_config(["plan.split=val"]).split == "val"
    with pytest.raises(ValueError, match=r"^plan.split='train' is invalid: use val \(to choose the plan's settings\) or test"):
        plan_config(["plan.split=train"])


def test_the_strip_shows_a_success_that_acted():
    """An episode that starts within tolerance of its goal succeeds with no action; the strip's
    success is the first that took one, else that one."""
    done = [{"success": True, "actions": []}, {"success": False, "actions": [0]}, {"success": True, "actions": [0]}, {"success": True, "actions": [1]}]
    assert [index for index, _ in first_of_each(done)] == [2, 1]
    assert [index for index, _ in first_of_each(done[:2])] == [0, 1]
