"""Content-addressed artifact store: each blob lives at ``<root>/<sha[:2]>/<sha[2:]>``.

Writes go to a temp file in the target folder, are fsynced and renamed into place, so a reader sees
a whole blob or none. Every read recomputes the sha256; a blob that no longer matches raises
:class:`CorruptArtifactError` and is never returned. Putting the same bytes twice is a no-op, and
putting the right bytes over a corrupted blob repairs it.

A writer killed mid-put leaves its temp file (``.tmp-*``, locked while in use, see
:mod:`fleet_registry.scratch`) for :meth:`ArtifactStore.remove_abandoned`. Blobs are stored before the
rows that refer to them are committed, so publishes hold :meth:`ArtifactStore.locked` shared from their
first put to their commit, and whoever removes unreferenced blobs holds it exclusively.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import os
import re
from collections.abc import Iterator
from pathlib import Path

from fleet_registry.errors import CorruptArtifactError, InvalidInput
from fleet_registry.scratch import locked_temp_file, remove_abandoned

_SHA256 = re.compile(r"^[0-9a-f]{64}$")
_READ_ONLY = 0o444  # blobs are immutable once written
TEMP_PREFIX = ".tmp-"
_LOCK = ".lock"


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


class ArtifactStore:
    def __init__(self, root: str | os.PathLike[str]):
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)

    def path(self, sha256: str) -> Path:
        if not _SHA256.match(sha256):
            raise InvalidInput("sha256", f"{sha256!r} is not 64 lowercase hex characters")
        return self.root / sha256[:2] / sha256[2:]

    def has(self, sha256: str) -> bool:
        """Whether a blob is present (not verified; :meth:`get` verifies)."""
        return self.path(sha256).is_file()

    def put(self, data: bytes) -> str:
        """Store ``data``; returns its sha256."""
        sha256 = hashlib.sha256(data).hexdigest()
        target = self.path(sha256)
        if target.is_file() and hashlib.sha256(target.read_bytes()).hexdigest() == sha256:
            return sha256
        target.parent.mkdir(exist_ok=True)
        fd, tmp = locked_temp_file(target.parent, TEMP_PREFIX)
        try:
            with os.fdopen(fd, "wb") as f:  # closing it unlocks: after the rename, never before
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
                os.chmod(tmp, _READ_ONLY)
                os.replace(tmp, target)
        except BaseException:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
            raise
        _fsync_dir(target.parent)  # make the rename itself durable
        return sha256

    def get(self, sha256: str) -> bytes:
        """The verified bytes of a blob; raises :class:`CorruptArtifactError` if missing or altered."""
        try:
            data = self.path(sha256).read_bytes()
        except FileNotFoundError:
            raise CorruptArtifactError(sha256, f"missing from the artifact store {self.root}") from None
        actual = hashlib.sha256(data).hexdigest()
        if actual != sha256:
            raise CorruptArtifactError(sha256, f"content hash is {actual}: corrupted on disk, refused")
        return data

    def remove(self, sha256: str) -> None:
        self.path(sha256).unlink(missing_ok=True)

    def blobs(self) -> Iterator[tuple[str, int]]:
        """The sha256 and size in bytes of every blob stored."""
        for path in self.root.glob("??/*"):
            sha256 = path.parent.name + path.name
            if _SHA256.match(sha256):
                yield sha256, path.stat().st_size

    def remove_abandoned(self, *, dry_run: bool = False) -> list[tuple[Path, int]]:
        """Remove (unless ``dry_run``) the temp files of writers that died mid-put; returns each with its
        size. Those of live writers stay (they hold them locked)."""
        return remove_abandoned(self.root.glob(f"??/{TEMP_PREFIX}*"), dry_run=dry_run)

    @contextlib.contextmanager
    def locked(self, *, exclusive: bool, wait: bool = True) -> Iterator[bool]:
        """Hold the store's lock (``<root>/.lock``), shared or exclusive; yields whether it is held, which
        without ``wait`` may be False (someone else holds it)."""
        fd = os.open(self.root / _LOCK, os.O_RDONLY | os.O_CREAT, 0o644)
        try:
            mode = fcntl.LOCK_EX if exclusive else fcntl.LOCK_SH
            try:
                fcntl.flock(fd, mode if wait else mode | fcntl.LOCK_NB)
                held = True
            except BlockingIOError:
                held = False
            yield held
        finally:
            os.close(fd)
