"""Temporary files and folders that a killed process leaves behind, and their cleaning.

Whoever makes one holds an exclusive ``flock`` on it for as long as it is in use; the kernel drops the
lock when the process exits, however it exits (SIGKILL included). A cleaner that can take the lock
knows that no live process uses the entry and removes it, at once after a crash. Neither pids (reused,
and the same small numbers in every container start) nor ages (a fresh crash would wait, a slow
writer could lose its file) can tell that.
"""

from __future__ import annotations

import fcntl
import os
import shutil
import stat
import tempfile
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path


def _locked(fd: int) -> bool:
    fcntl.flock(fd, fcntl.LOCK_EX)
    if os.fstat(fd).st_nlink:
        return True
    # A cleaner took it for abandoned in the instant between its creation and the lock: make another.
    os.close(fd)
    return False


def locked_temp_file(folder: Path, prefix: str) -> tuple[int, Path]:
    """A new file in ``folder``, open for writing; locked until the descriptor is closed, so close it
    only after the file is renamed or removed."""
    while True:
        fd, name = tempfile.mkstemp(dir=folder, prefix=prefix)
        if _locked(fd):
            return fd, Path(name)


@contextmanager
def locked_temp_dir(prefix: str) -> Iterator[Path]:
    """A new folder in the temp dir, locked while the context lasts and removed at its end."""
    while True:
        path = Path(tempfile.mkdtemp(prefix=prefix))
        try:
            fd = os.open(path, os.O_RDONLY)
        except FileNotFoundError:  # a cleaner removed it even before it was opened
            continue
        if _locked(fd):
            break
    try:
        yield path
    finally:
        shutil.rmtree(path, ignore_errors=True)
        os.close(fd)


def _bytes(path: Path, info: os.stat_result) -> int:
    if not stat.S_ISDIR(info.st_mode):
        return info.st_size
    return sum(f.lstat().st_size for f in path.rglob("*") if f.is_file() and not f.is_symlink())


def remove_abandoned(paths: Iterable[Path], *, dry_run: bool = False) -> list[tuple[Path, int]]:
    """Remove (unless ``dry_run``) those of ``paths`` that no live process holds locked; returns each
    one with its size in bytes. Symbolic links and entries this user cannot open are left alone."""
    removed = []
    for path in paths:
        try:
            fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW)
        except OSError:  # gone meanwhile, a link, or not this user's
            continue
        try:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                continue  # a live process uses it
            info = os.fstat(fd)
            try:
                now = os.lstat(path)
            except FileNotFoundError:
                continue
            if (now.st_dev, now.st_ino) != (info.st_dev, info.st_ino):
                continue  # renamed into place (a finished blob) or removed since it was opened
            removed.append((path, _bytes(path, info)))
            if dry_run:
                continue
            # Removed while locked, so a creator that locks it after this sees it gone (_locked).
            if stat.S_ISDIR(info.st_mode):
                shutil.rmtree(path, ignore_errors=True)
            else:
                path.unlink(missing_ok=True)
        finally:
            os.close(fd)
    return removed
