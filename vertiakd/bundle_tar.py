"""A bundle (:mod:`vertiakd.bundle`) as one tar archive: the form ``POST /v1/libraries`` takes and
``GET /v1/libraries/{version}/bundle`` returns.

The archive is flat: ``manifest.json`` and every file the manifest lists, at the root, as regular
files (``./name`` is read as ``name``, so ``tar -C BUNDLE_DIR -cf - .`` works). Packing is
deterministic (sorted names, mtime 0): one version always gives the same bytes. Packing and unpacking
take bundle file names only (:func:`~vertiakd.bundle.check_file_name`). Unpacking is strict:
regular files with plain names only, no links or folders, a bounded total size (gzip-compressed
archives are read too), nothing the manifest does not list; then :meth:`Bundle.open` verifies every
hash. Failures raise :class:`~vertiakd.bundle.BundleError` naming the member at fault.
"""

from __future__ import annotations

import io
import os
import shutil
import tarfile
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import IO

from vertiakd.bundle import MANIFEST, Bundle, BundleError, BundleManifest, check_file_name

DEFAULT_MAX_UNPACKED = 4 << 30  # bytes; a guard against archives that expand hugely


def pack(manifest: BundleManifest, files: Mapping[str, bytes]) -> bytes:
    """The tar bytes of a bundle given its manifest and the bytes of every file it lists."""
    members = {MANIFEST: manifest.model_dump_json(indent=1).encode()}
    members.update((check_file_name(name), data) for name, data in files.items())
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w", format=tarfile.PAX_FORMAT) as tar:
        for name in sorted(members):
            info = tarfile.TarInfo(name)
            info.size = len(members[name])
            info.mode = 0o644
            tar.addfile(info, io.BytesIO(members[name]))
    return buf.getvalue()


def pack_dir(directory: str | os.PathLike[str]) -> bytes:
    """The tar bytes of the bundle at ``directory``, verified first."""
    bundle = Bundle.open(directory)
    return pack(bundle.manifest, {name: bundle.file_bytes(name) for name in bundle.manifest.files})


def _member_name(info: tarfile.TarInfo) -> str | None:
    """The plain file name of a member; None for the archive's own root folder entry."""
    name = info.name.removeprefix("./")
    if info.isdir() and name in ("", "."):
        return None
    if not info.isfile():
        raise BundleError(f"{info.name}: only regular files belong in a bundle archive")
    return name if name == MANIFEST else check_file_name(name)


def unpack(
    source: bytes | IO[bytes],
    dest: str | os.PathLike[str],
    *,
    max_unpacked_bytes: int = DEFAULT_MAX_UNPACKED,
) -> Bundle:
    """Extract a bundle archive into ``dest`` (a new folder, created atomically) and open it verified."""
    target = Path(dest)
    if target.exists():
        raise BundleError(f"{target} already exists")
    fh = io.BytesIO(source) if isinstance(source, bytes | bytearray) else source
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=target.parent, prefix=f".{target.name}."))
    try:
        total = 0
        try:
            with tarfile.open(fileobj=fh, mode="r:*") as tar:
                for info in tar:
                    name = _member_name(info)
                    if name is None:
                        continue
                    total += info.size
                    if total > max_unpacked_bytes:
                        raise BundleError(f"archive expands past the limit of {max_unpacked_bytes} bytes")
                    path = tmp / name
                    if path.exists():
                        raise BundleError(f"{name}: appears twice in the archive")
                    reader = tar.extractfile(info)
                    assert reader is not None  # a regular file
                    with reader, path.open("wb") as out:
                        shutil.copyfileobj(reader, out)
        except (tarfile.TarError, EOFError, OSError) as exc:
            raise BundleError(f"not a readable tar archive (truncated or another format): {exc}") from exc
        bundle = Bundle.open(tmp)
        extra = sorted({p.name for p in tmp.iterdir()} - {MANIFEST, *bundle.manifest.files})
        if extra:
            raise BundleError(f"{extra[0]}: not listed in {MANIFEST}")
        tmp.rename(target)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return Bundle.open(target)
