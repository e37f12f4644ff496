"""Library versions: publishing a bundle (its blobs in the artifact store, its rows in one transaction),
collecting the blobs no library refers to, reading libraries and writing one back as a bundle."""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from collections.abc import Collection
from contextlib import suppress
from pathlib import Path
from typing import Any

from sqlalchemy import select

from fleet_registry import models as m
from fleet_registry.active import ActiveLibraryMixin
from fleet_registry.converters import library_record
from fleet_registry.errors import Conflict, CorruptArtifactError, InvalidInput
from fleet_registry.inputs import check_page, storable
from fleet_registry.records import BundleFiles, LibraryRecord, Published
from fleet_registry.versions import library_row
from vertiakd.bundle import (
    DESCRIPTOR_DOCUMENT,
    MANIFEST,
    Bundle,
    BundleError,
    BundleManifest,
    check_file_name,
)


def _file_name(artifact: m.LibraryArtifact) -> str:
    """The artifact's bundle file name. Versions before names were checked stored any name a manifest
    gave, such as ``/etc/x`` or ``../x``, which exporting would write outside the bundle: refused."""
    try:
        return check_file_name(artifact.name)
    except BundleError as exc:
        raise CorruptArtifactError(
            artifact.sha256,
            f"library {artifact.library_version}: {exc}; stored before file names were checked, never "
            "exported or served: publish a bundle without it",
        ) from None


def _descriptor_table(bundle: Bundle) -> Any | None:
    if f"{DESCRIPTOR_DOCUMENT}.json" not in bundle.manifest.files:
        return None
    try:
        return bundle.document(DESCRIPTOR_DOCUMENT)
    except RecursionError:  # json.loads recurses once per nesting level
        raise InvalidInput(f"{DESCRIPTOR_DOCUMENT}.json", "nests its JSON too deeply") from None


def _strict_json(field: str, document: Any) -> None:
    """Refuse NaN and Infinity, which Python's json reads and writes and PostgreSQL's json refuses."""
    try:
        json.dumps(document, allow_nan=False)
    except ValueError as exc:
        raise InvalidInput(field, f"is not strict JSON: {exc}") from None


class LibrariesMixin(ActiveLibraryMixin):
    """The registry's libraries, built on the active-library pointer's methods: a publish may activate
    the library, and every record says whether it is the active one."""

    def publish_library(
        self, bundle_dir: str | os.PathLike[str], *, activate: bool = False, actor: str | None = None
    ) -> Published:
        """Verify the bundle at ``bundle_dir``, store every file it lists and add the library version,
        its artifacts and (with ``activate``) the activation in one transaction.

        Idempotent: a version already present is left as it is (its first provenance and metrics kept;
        the version hashes the files, so the content is the same) and ``created`` is False; its blobs
        are re-put, which repairs any that were corrupted. A publish that fails leaves no row, and removes
        the blobs it stored unless another publish is under way (which may share them): then
        :meth:`collect_garbage` does, as it does for a publish that was killed.
        """
        bundle = Bundle.open(bundle_dir)
        manifest = bundle.manifest
        storable("manifest.preset", manifest.preset, m.NAME_LEN)
        storable("manifest.config_digest", manifest.config_digest, m.NAME_LEN)
        descriptors = _descriptor_table(bundle)
        _strict_json("manifest.metrics", manifest.metrics)
        _strict_json("manifest.provenance", manifest.provenance)
        _strict_json(f"{DESCRIPTOR_DOCUMENT}.json", descriptors)
        race = f"library {manifest.version} was published concurrently"

        def publish() -> Published:
            with self._writing(race) as session:
                row = session.get(m.Library, manifest.version)
                created = row is None
                if row is None:
                    row = m.Library(
                        version=manifest.version,
                        preset=manifest.preset,
                        config_digest=manifest.config_digest,
                        manifest=manifest.model_dump(mode="json"),
                        metrics=manifest.metrics,
                        descriptors=descriptors,
                    )
                    session.add(row)
                    session.flush()
                    for name, entry in sorted(manifest.files.items()):
                        session.add(
                            m.LibraryArtifact(
                                library_version=manifest.version,
                                name=name,
                                sha256=entry.sha256,
                                bytes=entry.bytes,
                            )
                        )
                    session.flush()
                if activate:
                    self._activate(session, manifest.version, actor)
                return Published(library=library_record(row, self._active_version(session)), created=created)

        try:
            with self.store.locked(exclusive=False):  # the blobs are unreferenced until the commit
                for name in manifest.files:
                    self.store.put(bundle.file_bytes(name))
                try:
                    return publish()
                except Conflict:  # a concurrent publish or switch won a unique-key race
                    return publish()  # a retry sees its rows
        except BaseException:
            # Best effort: the publish's own error is the one to raise; collect_garbage removes the rest.
            with suppress(Exception):
                self._remove_unreferenced({entry.sha256 for entry in manifest.files.values()}, wait=False)
            raise

    def collect_garbage(self, *, dry_run: bool = False) -> list[tuple[str, int]]:
        """Remove (unless ``dry_run``) every blob no library refers to, left by publishes that failed
        while another was under way or were killed; returns each one's sha256 and size in bytes.
        Publishes wait meanwhile, so none of the blobs a publish has stored but not committed goes."""
        return self._remove_unreferenced(None, dry_run=dry_run)

    def _remove_unreferenced(
        self, candidates: Collection[str] | None, *, wait: bool = True, dry_run: bool = False
    ) -> list[tuple[str, int]]:
        """Remove those of ``candidates`` (None: all blobs) that no library refers to, holding the store's
        lock exclusively; without ``wait``, nothing when a publish holds it."""
        with self.store.locked(exclusive=True, wait=wait) as held:
            if not held:
                return []
            with self._read() as session:
                referenced = set(session.scalars(select(m.LibraryArtifact.sha256).distinct()))
            orphans = [
                (sha256, size)
                for sha256, size in self.store.blobs()
                if sha256 not in referenced and (candidates is None or sha256 in candidates)
            ]
            if not dry_run:
                for sha256, _size in orphans:
                    self.store.remove(sha256)
        return orphans

    def get_library(self, version: str) -> LibraryRecord:
        """A library by its version or a unique prefix of it (8 hex characters at least)."""
        with self._read() as session:
            return library_record(library_row(session, version), self._active_version(session))

    def list_libraries(self, *, limit: int = 100, offset: int = 0) -> list[LibraryRecord]:
        """Libraries, newest first."""
        check_page(limit, offset)
        query = (
            select(m.Library)
            .order_by(m.Library.created_at.desc(), m.Library.version)
            .limit(limit)
            .offset(offset)
        )
        with self._read() as session:
            active = self._active_version(session)
            return [library_record(row, active) for row in session.scalars(query)]

    def bundle_files(self, version: str) -> BundleFiles:
        """The manifest and the verified bytes of every file of a library (``CorruptArtifactError``
        if a blob is missing or altered: nothing is returned then)."""
        with self._read() as session:
            row = library_row(session, version)
            artifacts = session.scalars(
                select(m.LibraryArtifact).where(m.LibraryArtifact.library_version == row.version)
            ).all()
            manifest = BundleManifest.model_validate(row.manifest)
        return BundleFiles(
            manifest=manifest, files={_file_name(a): self.store.get(a.sha256) for a in artifacts}
        )

    def export_bundle(self, version: str, dest: str | os.PathLike[str]) -> Path:
        """Write a library back as a bundle directory ``dest`` (which must not exist), atomically;
        ``vertiakd.bundle.Bundle.open(dest)`` reads it."""
        target = Path(dest)
        if target.exists():
            raise InvalidInput("dest", f"{target} already exists")
        files = self.bundle_files(version)
        target.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(dir=target.parent, prefix=f".{target.name}."))
        try:
            for name, data in files.files.items():
                (tmp / name).write_bytes(data)
            (tmp / MANIFEST).write_text(files.manifest.model_dump_json(indent=1))
            tmp.rename(target)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        return target
