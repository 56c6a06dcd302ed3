"""Where derived files (coacd hulls, point clouds) are cached, and how they are written.

Everything written here is derived from the repo's own code and the installed packages, so the
cache can be deleted at any time. Writes are atomic (temp file + rename), so an interrupted job
never leaves a half-written file behind.
"""
from __future__ import annotations

import fcntl
import json
import os
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path

LOCK_FILE = ".lock"  # in a folder a long job writes: held (fcntl) for the whole job


def cache_dir(*parts: str) -> Path:
    """`$MG_ENV_CACHE` (default `~/.cache/mg_env`) joined with `parts`, created on demand."""
    root = Path(os.environ.get("MG_ENV_CACHE", Path.home() / ".cache" / "mg_env"))
    path = root.joinpath(*parts)
    path.mkdir(parents=True, exist_ok=True)
    return path


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write `data` to `path` so that readers see either the old file or the whole new one."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600 files; a dataset is meant to be shared
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_json(path: Path, obj) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=1, sort_keys=True) + "\n").encode())


class FolderBusy(ValueError):
    """Another process holds the folder's lock: a user error (two jobs writing one folder), said in one line."""


@contextmanager
def folder_lock(folder: Path, what: str):
    """Hold FOLDER/.lock (fcntl, released by the OS even on kill -9) while a job writes the folder; a
    second writer gets FolderBusy naming the holder, instead of records or shards written twice."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    f = open(folder / LOCK_FILE, "a+")
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        f.seek(0)
        who = f.read().strip() or "another process"
        f.close()
        raise FolderBusy(f"{folder} is being written by another {what} ({who}); wait for it to finish "
                         "or choose another --out") from None
    try:
        f.truncate(0)
        f.write(f"pid {os.getpid()} since {time.strftime('%Y-%m-%d %H:%M:%S')}\n")
        f.flush()
        yield
    finally:
        f.truncate(0)
        fcntl.flock(f, fcntl.LOCK_UN)
        f.close()
