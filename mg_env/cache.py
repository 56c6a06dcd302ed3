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
def exclusive_lock(lock_path: Path, busy: str):
    """Hold `lock_path` (fcntl, released by the OS even on kill -9) for the body; when another process
    holds it, raise FolderBusy(busy.format(who=...)) at once, `who` naming the holder ("pid N since T").
    The lock file is left in place: removing it would let a late opener lock a different file."""
    lock_path = Path(lock_path)
    lock_path.parent.mkdir(parents=True, exist_ok=True)
    f = open(lock_path, "a+")
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        f.seek(0)
        who = f.read().strip() or "another process"
        f.close()
        raise FolderBusy(busy.format(who=who)) from None
    try:
        f.truncate(0)
        f.write(f"pid {os.getpid()} since {time.strftime('%Y-%m-%d %H:%M:%S')}\n")
        f.flush()
        yield
    finally:
        f.truncate(0)
        fcntl.flock(f, fcntl.LOCK_UN)
        f.close()


def folder_lock(folder: Path, what: str):
    """Hold FOLDER/.lock while a job writes the folder (`exclusive_lock`); a second writer gets FolderBusy
    naming the holder, instead of records or shards written twice."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    return exclusive_lock(folder / LOCK_FILE, f"{folder} is being written by another {what} ({{who}}); "
                                              "wait for it to finish or choose another --out")


def remove_stale_temp_files(folder: Path) -> list[Path]:
    """Delete the `*.tmp` files `atomic_write_bytes` leaves in `folder` when its writer is killed between
    creating and renaming one. Call it only while holding the folder's lock (no live writer then)."""
    removed = []
    for p in Path(folder).glob("*.tmp"):
        if p.is_file():
            p.unlink(missing_ok=True)
            removed.append(p)
    return removed
