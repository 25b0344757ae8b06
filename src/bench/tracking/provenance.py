"""Which code made a run: the checkout's git state, `code_version` (a content hash of the files that
decide results), and the standard MLflow source tags every run and sweep carries."""

from __future__ import annotations

import functools
import hashlib
import logging
import os
import subprocess
from pathlib import Path

from mlflow.tracking.context.default_context import DefaultRunContext

from bench.config.identity import redact

log = logging.getLogger("bench")


# What a run's results depend on, relative to the repository root: a change here makes its git_sha
# "-dirty" and changes its code_version; written outputs (reports/, a new mlflow.db) do not.
CODE_PATHS = ("src", "conf", "pyproject.toml", "constraints.txt")
# What code_version leaves out of CODE_PATHS: bytecode, the egg-info of an editable install, and
# hidden files (editor swap files, caches).
CODE_SKIPPED_DIRS = ("__pycache__",)
CODE_SKIPPED_SUFFIXES = (".pyc", ".pyo", ".egg-info", "~")
UNKNOWN_CODE = "unknown"  # code_version when the files cannot be found: never the same code as any run


def _code_file(name: str) -> bool:
    return not name.startswith(".") and not name.endswith(CODE_SKIPPED_SUFFIXES) and name not in CODE_SKIPPED_DIRS


def checkout_code_files(root: Path) -> dict[str, Path]:
    """The files of CODE_PATHS under the checkout `root`, by their path relative to it."""
    files = {}
    for top in CODE_PATHS:
        start = root / top
        if start.is_file():
            files[top] = start
        for folder, dirs, names in os.walk(start):
            dirs[:] = sorted(name for name in dirs if _code_file(name))
            for name in filter(_code_file, names):
                path = Path(folder, name)
                files[path.relative_to(root).as_posix()] = path
    return files


def installed_code_files() -> dict[str, Path] | None:
    """An installed wheel's files of this project's packages (bench, data, models, and bench/conf
    where the wheel carries conf/), from its RECORD; None if this code was not installed from one."""
    import importlib.metadata

    try:
        distribution = importlib.metadata.distribution("bench")
        files = distribution.files or []
        packages = (distribution.read_text("top_level.txt") or "").split() or {
            file.parts[0] for file in files if len(file.parts) > 1 and file.parts[0] != ".." and not file.parts[0].endswith(".dist-info")
        }  # fmt: skip
        files = [file for file in files if file.parts[0] in packages]
    except (importlib.metadata.PackageNotFoundError, OSError):
        return None
    if Path(distribution.locate_file("bench/tracking/provenance.py")).resolve() != Path(__file__).resolve():
        return None  # another "bench" distribution than the one running
    return {file.as_posix(): Path(distribution.locate_file(file)) for file in files if all(map(_code_file, file.parts))}


def code_files() -> dict[str, Path] | None:
    """What decides results, by name: CODE_PATHS of the checkout this code runs from (source or
    editable install: the folder config_dir() and git_state() use), else the installed wheel's
    packages (no pyproject.toml or constraints.txt there, so its code_version differs from a checkout's
    of the same commit); None when neither can be found."""
    here = Path(__file__).resolve()
    root = here.parents[3]  # src/bench/tracking/provenance.py -> the repository root
    if (root / "conf" / "config.yaml").is_file() and (root / "src" / "bench" / "tracking" / here.name).resolve() == here:
        return checkout_code_files(root)
    return installed_code_files()


def hash_code(files: dict[str, Path]) -> str:
    """12 hex digits of the files' names and bytes, in name order."""
    digest = hashlib.sha256()
    for name in sorted(files):
        content = files[name].read_bytes()
        digest.update(f"{name}\0{len(content)}\0".encode())
        digest.update(content)
    return digest.hexdigest()[:12]


@functools.cache
def code_version() -> str:
    """The content hash of the code that decides results (code_files(): src/, conf/, pyproject.toml,
    constraints.txt, from the files' bytes, so it holds outside git and for uncommitted changes; 70
    files, about 10 ms), computed once per process, at its first use (a run's start, a sweep's
    first line); UNKNOWN_CODE (with a warning) when the files cannot be found or read. Every training run is tagged with it, and a rerun reuses or resumes
    only a run of the same code_version (reuse=same_code)."""
    try:
        files = code_files()
        if files:
            return hash_code(files)
        reason = "neither a checkout with conf/config.yaml nor an installed wheel's RECORD was found"
    except OSError as error:
        reason = str(error)
    logging.getLogger("bench").warning(
        "code_version is %s (%s): no earlier run counts as this code; reruns retrain unless reuse=any_code", UNKNOWN_CODE, reason
    )
    return UNKNOWN_CODE


def same_code(run, version: str | None = None) -> bool:
    """Whether MLflow `run` ran this code: its code_version tag equals `version` (default
    code_version()). A run without the tag (made before runs were tagged) and an unknown version
    are never the same code."""
    version = code_version() if version is None else version
    return version != UNKNOWN_CODE and run.data.tags.get("code_version") == version


def code_changed(run, cfg, checkpoint: Path, version: str | None = None) -> bool:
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


def source_tags() -> dict[str, str]:
    """MLflow's standard source and git tags, as mlflow.start_run sets them (its git tags need
    GitPython; these come from git itself), and the harness's `git_sha`, `git_dirty` and
    `code_version` (the content hash of the code, code_version())."""
    tags = DefaultRunContext().tags()  # mlflow.user, mlflow.source.name, mlflow.source.type
    state = git_state()  # once: five git calls
    tags["git_sha"] = git_sha(state)
    tags["code_version"] = code_version()
    if state:
        tags |= {"mlflow.source.git.commit": state["sha"], "mlflow.source.git.branch": state["branch"], "git_dirty": state["dirty"]}
        tags |= {"mlflow.source.git.repoURL": state["url"]} if state["url"] else {}
    return tags
