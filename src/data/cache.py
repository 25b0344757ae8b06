"""An on-disk cache of generated tensors: one data file and one json manifest per entry.

An entry `NAME` in `cache_dir` is two files:

    NAME.pt     the tensors, written with `torch.save` (a dict of name -> tensor)
    NAME.json   the manifest: the settings that produced them, library versions, shapes and dtypes,
                size and the sha256 of NAME.pt

Both are written atomically (a temporary file in the same folder, then `os.replace`) and the
manifest last, so an interrupted write never leaves an entry that looks complete: without a
manifest, or with a data file whose checksum or settings disagree with it, the entry is reported
with a warning and treated as missing, and the caller regenerates it. Callers choose NAME so that
it changes with every setting that changes the data (see `settings_key`).
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import platform
import tempfile
import time
import warnings
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import torch


class CacheWarning(UserWarning):
    """A cache entry exists but cannot be used (corrupt, incomplete or stale): it is regenerated."""


def plain(settings: Mapping) -> dict:
    """`settings` as plain json types (tuples become lists), as they read back from a manifest."""
    return json.loads(json.dumps(settings, sort_keys=True))


def settings_key(settings: Mapping) -> str:
    """A short hash of `settings` (json-serialisable): equal settings give equal keys."""
    return hashlib.sha256(json.dumps(plain(settings), sort_keys=True).encode()).hexdigest()[:16]


def ensure_writable(cache_dir: str | os.PathLike) -> Path:
    """Create `cache_dir` if needed and check that files can be written there."""
    folder = Path(cache_dir)
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=folder):
            pass
    except OSError as error:
        raise ValueError(
            f"cache_dir={str(cache_dir)!r} is not a writable folder ({error.strerror or error}): "
            f"set cache_dir to a folder you can write to, e.g. cache_dir=/tmp/bench-cache"
        ) from None
    return folder


def _write_atomic(path: Path, payload: bytes) -> None:
    """Write `payload` to `path` so that readers see either the old file or the whole new one."""
    descriptor, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(descriptor, "wb") as handle:
            os.fchmod(handle.fileno(), 0o644)  # mkstemp makes it private; a cache may be shared
            handle.write(payload)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise


def save(cache_dir: str | os.PathLike, name: str, tensors: Mapping[str, torch.Tensor], settings: Mapping, info: Mapping | None = None) -> dict:
    """Store `tensors` as entry `name`, with `settings` and `info` in its manifest; return the manifest."""
    folder = ensure_writable(cache_dir)
    buffer = io.BytesIO()
    torch.save({key: value.contiguous() for key, value in tensors.items()}, buffer)
    payload = buffer.getvalue()
    manifest = {
        "name": name,
        "settings": plain(settings),
        "info": plain(info or {}),
        "versions": {"python": platform.python_version(), "numpy": np.__version__, "torch": torch.__version__},
        "shapes": {key: list(value.shape) for key, value in tensors.items()},
        "dtypes": {key: str(value.dtype).removeprefix("torch.") for key, value in tensors.items()},
        "bytes": len(payload),
        "sha256": hashlib.sha256(payload).hexdigest(),
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    (folder / f"{name}.json").unlink(missing_ok=True)  # until the new one is written, the entry reads as incomplete
    _write_atomic(folder / f"{name}.pt", payload)
    _write_atomic(folder / f"{name}.json", json.dumps(manifest, indent=2).encode())
    return manifest


def load(cache_dir: str | os.PathLike, name: str, settings: Mapping) -> dict[str, torch.Tensor] | None:
    """The tensors of entry `name`, or None if it is absent or unusable (then with a CacheWarning)."""
    folder = Path(cache_dir)
    data_path, manifest_path = folder / f"{name}.pt", folder / f"{name}.json"
    if not data_path.exists() and not manifest_path.exists():
        return None
    try:
        payload = _verified_payload(data_path, manifest_path, plain(settings))
    except _Unusable as problem:
        warnings.warn(f"cache entry {data_path} is unusable ({problem}); regenerating it", CacheWarning, stacklevel=2)
        return None
    return torch.load(io.BytesIO(payload), weights_only=True)


class _Unusable(Exception):
    """Why a cache entry cannot be trusted."""


def _verified_payload(data_path: Path, manifest_path: Path, settings: dict) -> bytes:
    """The entry's data bytes, if its manifest vouches for them."""
    if not manifest_path.exists():
        raise _Unusable("no manifest: an earlier write was interrupted")
    if not data_path.exists():
        raise _Unusable("data file missing")
    try:
        manifest = json.loads(manifest_path.read_text())
    except (OSError, ValueError) as error:
        raise _Unusable(f"manifest unreadable: {error}") from None
    if manifest.get("settings") != settings:
        raise _Unusable("its manifest was written for other settings")
    payload = data_path.read_bytes()
    if hashlib.sha256(payload).hexdigest() != manifest.get("sha256"):
        raise _Unusable("checksum mismatch")
    return payload
