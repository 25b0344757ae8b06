"""Runs that share a machine share its cores.

torch's OpenMP threads spin while they wait for work, which makes a run alone fast; but two runs
that each spin a thread on every core keep preempting each other's spinners, and on a 2-core
machine a pair took 6.6 times as long as the same two runs one after the other (docs/clusters.md,
"Runs that share a machine"). Passive waiting (OMP_WAIT_POLICY=PASSIVE) cures the pair and slows a
run alone by half. So each run holds a slot, a locked file in one folder of the machine (every
user's and every TMPDIR's runs alike: /dev/shm/bench-runs, sticky and world-writable like /tmp),
for its life, and uses torch's default thread count divided by the slots held (at least one),
recounted once a second while it trains, validates and tests: alone it keeps every thread, and runs
that start or end beside it change its share within a second. `threads=N` fixes the count (the run
still holds a slot, so the others count it)."""

from __future__ import annotations

import contextlib
import fcntl
import logging
import os
import stat
import time
import uuid
from pathlib import Path

import lightning as L
import torch

from bench.errors import ConfigError

log = logging.getLogger("bench")

# The machine's own, whatever TMPDIR says (SLURM gives each job its own): memory-backed where there is one.
FOLDER = (Path("/dev/shm") if Path("/dev/shm").is_dir() else Path("/tmp")) / "bench-runs"
NETWORK_FILESYSTEMS = ("nfs", "nfs4", "cifs", "smb3", "smbfs", "fuse.sshfs", "lustre", "gpfs", "ceph", "9p")
DEFAULT_THREADS = torch.get_num_threads()  # torch's own choice here (OMP_NUM_THREADS, else the cores), before any run changes it
RECOUNT_S = 1.0


def held(slot: Path) -> bool | None:
    """Whether a live process holds `slot`'s flock (None if the file is gone: released meanwhile)."""
    try:
        fd = os.open(slot, os.O_RDONLY)
    except FileNotFoundError:
        return None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        return False
    except BlockingIOError:
        return True
    finally:
        os.close(fd)


def live_runs(folder: Path = FOLDER) -> int:
    """Slots whose holder is alive (it holds the file's flock); a dead holder's file is removed."""
    count = 0
    for path in folder.glob("*.run"):
        alive = held(path)
        count += bool(alive)
        if alive is False:  # nobody holds it: its run died without releasing it (kill -9)
            with contextlib.suppress(FileNotFoundError, PermissionError):  # another user's: the sticky folder keeps it theirs
                path.unlink()
    return count


def filesystem(folder: Path) -> str:
    """The type of the filesystem that holds `folder` (/proc/mounts' longest mount point above it)."""
    folder, best, kind = folder.resolve(), -1, ""
    with contextlib.suppress(OSError), open("/proc/mounts") as mounts:
        for line in mounts:
            fields = line.split()
            point = Path(fields[1].replace("\\040", " "))
            if (folder == point or point in folder.parents) and len(point.parts) > best:
                best, kind = len(point.parts), fields[2]
    return kind


def slot_folder(folder: Path) -> Path:
    """`folder`, made if need be as every user's (mode 1777: anyone may add a slot, only its owner
    remove it), refused in one line where it cannot count the machine's runs: on a network
    filesystem (flock there is emulated per process, so a run could remove its own slot), or owned by
    another user without the sticky bit (who could remove everyone's)."""
    kind = filesystem(folder.parent)
    if kind in NETWORK_FILESYSTEMS:
        raise ConfigError(f"the shared-cores folder {folder} is on {kind}, where flock does not lock across processes: run with threads=N, or from a machine-local /tmp")
    try:
        folder.mkdir()
        folder.chmod(0o1777)  # past the umask
    except FileExistsError:
        pass
    info = folder.stat()
    if info.st_uid not in (0, os.getuid()) and not info.st_mode & stat.S_ISVTX:
        raise ConfigError(f"the shared-cores folder {folder} belongs to uid {info.st_uid} and is not sticky: remove it (it is made again, mode 1777), or run with threads=N")
    return folder


class SharedCores(L.Callback):
    """This run's slot (a context manager around the run) and its thread count (a callback)."""

    def __init__(self, threads: int | None, folder: Path = FOLDER):
        self.fixed, self.folder = threads, folder
        self.fd: int | None = None
        self.threads, self.runs, self.checked = DEFAULT_THREADS, 1, 0.0
        self.used: set[int] = set()  # every count the run took

    def __enter__(self) -> SharedCores:
        slot_folder(self.folder)
        partial = self.folder / f".{uuid.uuid4().hex}"  # not a *.run yet: nobody counts it before it is locked
        self.fd = os.open(partial, os.O_RDWR | os.O_CREAT, 0o644)  # readable: other users' runs count it
        fcntl.flock(self.fd, fcntl.LOCK_EX)
        self.path = partial.with_name(f"{os.getpid()}-{partial.name[1:9]}.run")
        os.rename(partial, self.path)  # the lock goes with the file
        self.recount(force=True)
        return self

    def __exit__(self, *exc) -> None:
        with contextlib.suppress(FileNotFoundError):
            self.path.unlink()
        os.close(self.fd)

    @property
    def used_tag(self) -> str:
        """The `torch_threads` tag: every count the run took, more than one if runs beside it came or went."""
        return ",".join(map(str, sorted(self.used)))

    @property
    def why(self) -> str:
        if self.fixed:
            return f"threads={self.fixed}"
        if self.runs == 1:
            return "torch's default here, no other bench run on this machine (threads=N sets it)"
        return f"torch's default here ({DEFAULT_THREADS}) divided among {self.runs} bench runs on this machine (threads=N sets it)"

    def recount(self, force: bool = False) -> None:
        """Take this run's share, at most once a RECOUNT_S."""
        now = time.monotonic()
        if not force and now - self.checked < RECOUNT_S:
            return
        self.checked, self.runs = now, max(1, live_runs(self.folder))
        threads = self.fixed or max(1, DEFAULT_THREADS // self.runs)
        if threads != torch.get_num_threads():
            if not force:
                log.info("torch threads %d -> %d: %s", torch.get_num_threads(), threads, self.why)
            torch.set_num_threads(threads)
        self.threads = threads
        self.used.add(threads)

    def on_train_batch_start(self, *args) -> None:
        self.recount()

    def on_validation_batch_start(self, *args) -> None:
        self.recount()

    def on_test_batch_start(self, *args) -> None:
        self.recount()
