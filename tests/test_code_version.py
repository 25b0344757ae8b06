"""Results are reused only when they are the same results: every training run is tagged with the
content hash of the code that decides them (bench.tracking.provenance.code_version: the modules the
run imports, its model's and world's included, and the pinned dependencies), and a rerun skips to
or resumes only a run of the same code (reuse=same_code, the default).

The runs here start from a copy of this checkout (src/, conf/, pyproject.toml, constraints.txt) in a
temporary folder, imported through PYTHONPATH, so that a test can change the code between two runs
as a developer would: one comment in a model's file."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from mlflow.tracking import MlflowClient
from omegaconf import OmegaConf

from bench.tracking import provenance
from conftest import QUICK, store_in

ROOT = Path(__file__).resolve().parents[1]
SWEEP_QUICK = [*QUICK, "trainer.limit_train_batches=1", "data.num_sequences.test=32"]
GIT = ["git", "-c", "user.name=bench-test", "-c", "user.email=bench-test@localhost", "-c", "commit.gpgsign=false"]


def copy_checkout(folder: Path, git: bool = False) -> Path:
    """The files of provenance.CODE_PATHS (and .gitignore) of this checkout, copied to `folder`;
    with `git`, committed there as a repository of its own."""
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info")
    for name in (*provenance.CODE_PATHS, ".gitignore"):
        source = ROOT / name
        if source.is_dir():
            shutil.copytree(source, folder / name, ignore=ignore)
        elif source.is_file():
            shutil.copy2(source, folder / name)
    if git:
        subprocess.run(["git", "init", "-q"], cwd=folder, check=True)
        subprocess.run(["git", "add", "-A"], cwd=folder, check=True)
        subprocess.run([*GIT, "commit", "-q", "-m", "copy"], cwd=folder, check=True)
    return folder


def change_code(checkout: Path, words: str) -> None:
    """A code change that changes no number: one comment line at the end of prednet.py."""
    with open(checkout / "src" / "models" / "prednet.py", "a") as handle:
        handle.write(f"# {words}\n")


def bench(checkout: Path, args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    """`python -m bench ARGS` in `cwd`, running the code of `checkout` (a new interpreter)."""
    env = {**os.environ, "PYTHONPATH": str(checkout / "src"), "OMP_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, "-m", "bench", *args, "threads=1"], cwd=cwd, env=env, capture_output=True, text=True, timeout=600)


def version_of(checkout: Path, model: str) -> str:
    """The code_version of a minimal-world run of models.`model` with `checkout`'s code."""
    return provenance.hash_code(provenance.code_files((provenance.ENTRY, "data.minimal", f"models.{model}"), checkout / "src"))


def job_runs(workdir: Path) -> list:
    """Every training run (no sweep parent), oldest first."""
    client = MlflowClient(tracking_uri=f"sqlite:///{workdir / 'mlflow.db'}")
    experiment = client.get_experiment_by_name("bench")
    runs = client.search_runs([experiment.experiment_id], order_by=["attributes.start_time ASC"])
    return [run for run in runs if run.data.tags.get("sweep_parent") != "true"]


def test_code_version_is_a_hash_of_the_files_a_run_imports(tmp_path):
    """The real hash of a copied tree, for an afa run on the minimal world: the modules it imports
    (its model's, the world's, the harness's, lazy imports too), the world's assets and the pinned
    dependencies; not another model, not the report, not conf/ (config_hash covers the config). A
    comment in a module it imports changes it; bytecode, editor files and an editable install's
    egg-info do not, and it needs no git."""
    checkout = copy_checkout(tmp_path / "checkout")
    modules = provenance.run_modules(OmegaConf.create({"model": {"_target_": "models.afa_prednet.AFAPredNet"}, "data": {"_target_": "data.minimal.MinimalDataModule"}}))
    assert modules == (provenance.ENTRY, "data.minimal", "models.afa_prednet")
    files = provenance.code_files(modules, checkout / "src")
    assert {"pyproject.toml", "constraints.txt", "src/bench/run/app.py", "src/bench/run/metrics.py", "src/models/afa_prednet.py", "src/models/prednet.py",
            "src/data/minimal.py", "src/data/assets/linetracer.urdf"} <= set(files)  # fmt: skip
    assert not {"src/models/convlstm.py", "src/bench/report/build.py", "src/bench/sweep.py", "src/data/push/world.py"} & set(files)
    assert not any(name.startswith("conf/") for name in files)
    before = provenance.hash_code(files)
    assert len(before) == 12 and before == provenance.hash_code(provenance.code_files(modules, checkout / "src"))
    for junk in ("src/models/__pycache__/prednet.cpython-311.pyc", "src/models/.prednet.py.swp", "src/bench.egg-info/PKG-INFO", "src/data/assets/.floor.obj.swp"):
        (checkout / junk).parent.mkdir(parents=True, exist_ok=True)
        (checkout / junk).write_text("not code")
    (checkout / "README.md").write_text("not code either")
    (checkout / "conf" / "model" / "afa.yaml").write_text((checkout / "conf" / "model" / "afa.yaml").read_text() + "# a comment\n")
    assert provenance.hash_code(provenance.code_files(modules, checkout / "src")) == before
    change_code(checkout, "a comment")
    assert provenance.hash_code(provenance.code_files(modules, checkout / "src")) != before
    # the running code's version is its checkout's: the same function over this repository's files
    assert provenance.code_files().keys() >= {"src/bench/tracking/store.py", "pyproject.toml"}


def test_an_installed_wheel_hashes_its_installed_files(tmp_path):
    """A non-editable install (pip install of the wheel into a folder) has no checkout around it: its
    code_version is the hash of the files its RECORD lists for bench, data and models, and it
    changes with them. (The wheel should carry conf/ as bench/conf, which would be hashed too, but
    pyproject's packages.find under src/ does not list bench.conf, so today's wheel has none.)"""
    wheels = tmp_path / "wheels"
    built = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(wheels), str(copy_checkout(tmp_path / "checkout"))],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    if built.returncode != 0:
        pytest.skip(f"no wheel could be built here: {built.stderr.strip()[-300:]}")
    target = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", str(target), *map(str, wheels.glob("*.whl"))], check=True, timeout=300)
    probe = (
        "import bench.tracking.provenance as t, bench.config.paths as a; files = t.code_files(); "
        "print(t.code_version(), a.config_dir().startswith(%r), 'models/prednet.py' in files, 'bench/run/app.py' in files, "
        "'pyproject.toml' in files, any('dist-info' in name or name.endswith('.pyc') for name in files))"
    ) % str(target)
    env = {**os.environ, "PYTHONPATH": str(target), "OMP_NUM_THREADS": "1"}

    def run() -> list[str]:
        result = subprocess.run([sys.executable, "-c", probe], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
        assert result.returncode == 0, result.stderr[-2000:]
        return result.stdout.split()

    version, *checks = run()
    assert checks == ["True", "True", "True", "False", "False"] and version != provenance.UNKNOWN_CODE
    with open(target / "models" / "prednet.py", "a") as handle:
        handle.write("# a comment\n")
    assert run()[0] != version


def test_only_code_a_run_imports_retrains_it(tmp_path):
    """A 2-job sweep (copy-last, afa). A new model's file and an edit to the report, which no run
    imports: the same sweep skips both. An edit to the metrics, which every run imports: its first
    line counts both configurations as retrained and names the commit of their old runs, each job
    says `retraining:`, the old runs stay as they were and two new runs of the new code_version are
    trained (the version a later sweep of the same code computes, so it skips them as the second
    sweep skips the first's). After another change, reuse=any_code skips them too."""
    checkout, workdir = copy_checkout(tmp_path / "checkout", git=True), tmp_path / "work"
    workdir.mkdir()
    store_in(workdir)
    sha = subprocess.run(["git", "rev-parse", "HEAD"], cwd=checkout, capture_output=True, text=True, check=True).stdout.strip()
    sweep = ["-m", "model=copylast,afa", "seed=0", *SWEEP_QUICK]

    first = bench(checkout, sweep, workdir)
    assert first.returncode == 0, first.stderr[-3000:]
    assert first.stdout.splitlines()[0].endswith(f"from {sha}")  # an empty database: nothing counted
    old = job_runs(workdir)
    old_versions = {version_of(checkout, model) for model in ("copylast", "afa_prednet")}
    assert len(old) == 2 and {run.data.tags["code_version"] for run in old} == old_versions and len(old_versions) == 2

    (checkout / "src" / "models" / "nextframe.py").write_text('"""A new model."""\n')
    with open(checkout / "src" / "bench" / "report" / "build.py", "a") as handle:
        handle.write("# a better sentence in the report\n")
    unrelated = bench(checkout, sweep, workdir)
    assert unrelated.returncode == 0 and unrelated.stdout.count("skipped: config_hash") == 2 and "retraining:" not in unrelated.stdout, unrelated.stdout[-3000:]
    old = job_runs(workdir)  # as that sweep left them: reused, so tagged with its id (reused_in_sweeps)
    assert len(old) == 2 and {version_of(checkout, model) for model in ("copylast", "afa_prednet")} == old_versions

    with open(checkout / "src" / "bench" / "run" / "metrics.py", "a") as handle:
        handle.write("# an edit to the metrics\n")
    second = bench(checkout, sweep, workdir)
    assert second.returncode == 0, second.stderr[-3000:]
    line = second.stdout.splitlines()[0]
    assert line.startswith("sweep ") and f"from {sha}-dirty: UNCOMMITTED" in line, line
    assert line.endswith(f"; 2 of 2 configurations retrained, their code changed (old runs from {sha[:7]})"), line
    retraining = [text for text in second.stdout.splitlines() if text.startswith("retraining: ")]
    assert len(retraining) == 2 and "skipped" not in second.stdout
    assert all(any(f"from code {sha[:7]} (code_version {old})" in text for old in old_versions) for text in retraining), retraining
    runs = job_runs(workdir)
    new_versions = {version_of(checkout, model) for model in ("copylast", "afa_prednet")}  # metrics.py: every run imports it
    assert len(runs) == 4 and not new_versions & old_versions
    by_id = {run.info.run_id: run for run in runs}
    for before in old:  # untouched: status, end, tags, metrics
        after = by_id[before.info.run_id]
        assert (after.info.status, after.info.end_time, after.data.tags, after.data.metrics) == (
            before.info.status, before.info.end_time, before.data.tags, before.data.metrics
        )  # fmt: skip
    new = [run for run in runs if run.info.run_id not in {before.info.run_id for before in old}]
    assert {run.data.tags["code_version"] for run in new} == new_versions and all(run.info.status == "FINISHED" for run in new)
    assert sorted(run.data.tags["config_hash"] for run in new) == sorted(run.data.tags["config_hash"] for run in old)

    change_code(checkout, "another one")
    fourth = bench(checkout, [*sweep, "reuse=any_code"], workdir)  # older code accepted on purpose
    assert fourth.returncode == 0, fourth.stderr[-3000:]
    assert "configurations retrained" not in fourth.stdout.splitlines()[0] and "retraining:" not in fourth.stdout
    skipped = [text for text in fourth.stdout.splitlines() if text.startswith("skipped: config_hash")]
    assert len(skipped) == 2 and all(any(f"of other code, accepted by reuse=any_code: it ran {sha[:7]}-dirty (code_version {new}), this is " in text for new in new_versions) for text in skipped), skipped
    assert len(job_runs(workdir)) == 4


def test_an_unfinished_run_of_other_code_is_not_resumed(tmp_path):
    """A FAILED run with its last.ckpt on disk would be resumed by the same code; after a code change
    it is left FAILED, its checkpoint folder is replaced, and a new run of the new code trains from
    scratch (its metric history starts at the first step again)."""
    checkout, workdir = copy_checkout(tmp_path / "checkout"), tmp_path / "work"
    workdir.mkdir()
    store_in(workdir)
    args = ["model=prednet", *QUICK]
    first = bench(checkout, args, workdir)
    assert first.returncode == 0, first.stderr[-3000:]
    (old,) = job_runs(workdir)
    client = MlflowClient(tracking_uri=f"sqlite:///{workdir / 'mlflow.db'}")
    client.set_terminated(old.info.run_id, "FAILED")  # as a run that died after its last checkpoint
    last = workdir / "checkpoints" / old.data.tags["config_hash"] / "last.ckpt"
    assert last.is_file()
    stale = last.stat().st_mtime_ns

    change_code(checkout, "a code change that changes no number")
    second = bench(checkout, args, workdir)
    assert second.returncode == 0, second.stderr[-3000:]
    assert f"has FAILED run {old.info.run_id} from code unknown commit (code_version {old.data.tags['code_version']}), not resumed" in second.stdout
    assert "resuming MLflow run" not in second.stdout + second.stderr
    runs = job_runs(workdir)
    assert len(runs) == 2 and runs[0].info.run_id == old.info.run_id and runs[0].info.status == "FAILED"
    new = runs[1]
    assert new.info.status == "FINISHED" and new.data.tags["code_version"] == version_of(checkout, "prednet")
    assert last.stat().st_mtime_ns != stale  # the folder now holds the new run's checkpoints
    steps = [point.step for point in client.get_metric_history(new.info.run_id, "train/loss")]
    assert steps and min(steps) == 0 and len(steps) == len(set(steps))  # trained from scratch, not on from a checkpoint
