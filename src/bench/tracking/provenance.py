"""Which code made a run: the checkout's git state, `code_version` (a content hash of the files that
can change the run's result: the modules it imports), and the standard MLflow source tags every
run and sweep carries."""

from __future__ import annotations

import functools
import hashlib
import logging
import subprocess
from pathlib import Path

from mlflow.tracking.context.default_context import DefaultRunContext

from bench.config.identity import redact
from bench.tracking.imports import closure, import_graph, modules_under

log = logging.getLogger("bench")


# What git_state() calls uncommitted code or config (a run's git_sha then ends in "-dirty"),
# relative to the repository root; written outputs (reports/, a new mlflow.db) are not.
CODE_PATHS = ("src", "conf", "pyproject.toml", "constraints.txt")
# What can change a run's result, besides its config (config_hash): the project's modules it
# imports, from ENTRY, the model's and the world's modules (their `_target_`), the files beside
# them that are not modules (data/assets/), and the pinned dependencies of a checkout.
PACKAGES = ("bench", "data", "models")
ENTRY = "bench.run.app"  # `python -m bench`: the harness a training run imports
DEPENDENCIES = ("pyproject.toml", "constraints.txt")
# What code_version leaves out: bytecode, the egg-info of an editable install, and hidden files
# (editor swap files, caches).
CODE_SKIPPED_DIRS = ("__pycache__",)
CODE_SKIPPED_SUFFIXES = (".pyc", ".pyo", ".egg-info", "~")
UNKNOWN_CODE = "unknown"  # code_version when the files cannot be found: never the same code as any run


def _code_file(name: str) -> bool:
    return not name.startswith(".") and not name.endswith(CODE_SKIPPED_SUFFIXES) and name not in CODE_SKIPPED_DIRS


def run_modules(cfg=None) -> tuple[str, ...]:
    """The modules a training run of `cfg` starts from: ENTRY, and the modules of its model's and
    world's `_target_` (a model of the user's own package is the user's: only ours are hashed)."""
    targets = [] if cfg is None else [str(cfg.get(group, {}).get("_target_", "")) for group in ("model", "data")]
    return (ENTRY, *sorted({target.rpartition(".")[0] for target in targets if target.split(".")[0] in PACKAGES}))


def code_files(modules: tuple[str, ...] = (ENTRY,), packages_root: Path | None = None) -> dict[str, Path]:
    """What decides the results of a run that imports `modules`, by name: every module of PACKAGES
    it imports (tracking/imports.py: the graph read from the sources, lazy imports included), the
    non-module files in and below their folders (data/assets/), and where the packages sit in a
    checkout's src/ (source or editable install), DEPENDENCIES at its root. Names are relative to
    the checkout (src/models/prednet.py), or to the installed packages' folder (models/prednet.py).
    Not a module the run never imports (another model, the report), not conf/ (config_hash covers
    the composed config)."""
    root = packages_root or Path(__file__).resolve().parents[2]  # src/ (or site-packages): bench/tracking/provenance.py up two
    checkout = root.parent if root.name == "src" and (root.parent / "conf" / "config.yaml").is_file() else None
    modules_files = modules_under(root, PACKAGES)
    needed = closure(import_graph(root, files=modules_files), modules)  # about 0.1 s: every module's source parsed
    prefix = "src/" if checkout else ""
    files = {prefix + modules_files[name].relative_to(root).as_posix(): modules_files[name] for name in needed}
    for folder in {modules_files[name].parent for name in needed}:
        for path in folder.rglob("*"):
            inside = path.relative_to(folder).parts
            if path.is_file() and path.suffix != ".py" and all(map(_code_file, inside)) and not any((folder / Path(*inside[:i]) / "__init__.py").is_file() for i in range(1, len(inside))):
                files[prefix + path.relative_to(root).as_posix()] = path  # data/assets/*, not another package's files
    for name in DEPENDENCIES if checkout else ():
        if (checkout / name).is_file():
            files[name] = checkout / name
    return files


def hash_code(files: dict[str, Path]) -> str:
    """12 hex digits of the files' names and bytes, in name order."""
    digest = hashlib.sha256()
    for name in sorted(files):
        content = files[name].read_bytes()
        digest.update(f"{name}\0{len(content)}\0".encode())
        digest.update(content)
    return digest.hexdigest()[:12]


@functools.cache
def code_version(modules: tuple[str, ...] = (ENTRY,)) -> str:
    """The content hash of the code that decides the results of a run that imports `modules`
    (run_modules(cfg); code_files: from the files' bytes, so it holds outside git and for
    uncommitted changes), computed once per process and modules; UNKNOWN_CODE (with a warning) when
    the files cannot be found or read. Every training run is tagged with it, and a rerun reuses or
    resumes only a run of the same code_version (reuse=same_code): a new model's file, or an edit
    to the report, retrains nothing; an edit to the metrics retrains every run."""
    try:
        files = code_files(modules)
        if files:
            return hash_code(files)
        reason = f"none of the modules {', '.join(modules)} was found beside {Path(__file__).resolve().parents[2]}"
    except (OSError, SyntaxError) as error:
        reason = str(error)
    logging.getLogger("bench").warning(
        "code_version is %s (%s): no earlier run counts as this code; reruns retrain unless reuse=any_code", UNKNOWN_CODE, reason
    )
    return UNKNOWN_CODE


def same_code(run, version: str) -> bool:
    """Whether MLflow `run` ran this code: its code_version tag equals `version`. A run without the
    tag (made before runs were tagged) and an unknown version are never the same code."""
    return version != UNKNOWN_CODE and run.data.tags.get("code_version") == version


def code_changed(run, cfg, checkpoint: Path, version: str) -> bool:
    """Whether a rerun of `cfg` would reuse (FINISHED, force=false) or resume (unfinished, with
    `checkpoint` on disk) MLflow `run`, its configuration's newest run, but trains anew because
    the run is of other code (reuse=same_code)."""
    if run is None or cfg.reuse != "same_code" or same_code(run, version):
        return False
    return (run.info.status == "FINISHED" and cfg.force is False) or (run.info.status != "FINISHED" and checkpoint.is_file())


def code_of(run) -> str:
    """Which code an MLflow run ran, in words: '1a2b3c4 (code_version 0123456789ab)'."""
    tags = run.data.tags
    sha = tags.get("git_sha", "unknown")
    sha = sha[:7] + ("-dirty" if sha.endswith("-dirty") else "") if sha != "unknown" else "unknown commit"
    version = tags.get("code_version")
    return f"{sha} (code_version {version})" if version else f"{sha} (no code_version: made before runs recorded one)"


def git_state() -> dict[str, str]:
    """The checkout this code runs from: {sha, dirty ("true"/"false"), branch, url}; {} outside git."""
    here = Path(__file__).resolve().parent

    def git(*args: str, cwd: Path = here) -> str:
        return subprocess.run(["git", *args], cwd=cwd, capture_output=True, text=True, timeout=5).stdout.strip()

    try:
        sha, root = git("rev-parse", "HEAD"), git("rev-parse", "--show-toplevel")
        if not sha:
            return {}
        dirty = git("status", "--porcelain", "--", *CODE_PATHS, cwd=Path(root or here))
        return {"sha": sha, "dirty": str(bool(dirty)).lower(), "branch": git("rev-parse", "--abbrev-ref", "HEAD"), "url": redact(git("remote", "get-url", "origin"))}
    except (OSError, subprocess.SubprocessError):
        return {}


def git_sha(state: dict[str, str] | None = None) -> str:
    """HEAD's sha, with "-dirty" if code or config differ from it; "unknown" outside git."""
    state = git_state() if state is None else state
    return state["sha"] + ("-dirty" if state["dirty"] == "true" else "") if state else "unknown"


def source_tags(modules: tuple[str, ...] = (ENTRY,)) -> dict[str, str]:
    """MLflow's standard source and git tags, as mlflow.start_run sets them (its git tags need
    GitPython; these come from git itself), and the harness's `git_sha`, `git_dirty` and
    `code_version` (the content hash of the code a run importing `modules` runs: run_modules)."""
    tags = DefaultRunContext().tags()  # mlflow.user, mlflow.source.name, mlflow.source.type
    state = git_state()  # once: five git calls
    tags["git_sha"] = git_sha(state)
    tags["code_version"] = code_version(modules)
    if state:
        tags |= {"mlflow.source.git.commit": state["sha"], "mlflow.source.git.branch": state["branch"], "git_dirty": state["dirty"]}
        tags |= {"mlflow.source.git.repoURL": state["url"]} if state["url"] else {}
    return tags
