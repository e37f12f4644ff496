import hashlib
import os
import stat

import pytest

from fleet_registry import ArtifactStore, CorruptArtifactError, InvalidInput


def test_put_is_content_addressed_idempotent_and_leaves_no_temp_files(tmp_path):
    store = ArtifactStore(tmp_path / "a")
    data = b"weights" * 100
    sha = store.put(data)
    assert sha == hashlib.sha256(data).hexdigest()
    path = store.path(sha)
    assert path == tmp_path / "a" / sha[:2] / sha[2:]
    assert path.read_bytes() == data
    assert not stat.S_IMODE(path.stat().st_mode) & 0o222, "blobs are written read-only"
    mtime = path.stat().st_mtime_ns
    assert store.put(data) == sha
    assert path.stat().st_mtime_ns == mtime, "a second put of the same bytes rewrites nothing"
    assert store.get(sha) == data
    assert sorted(p.name for p in path.parent.iterdir()) == [sha[2:]]


def test_corrupted_or_missing_blob_is_refused_and_a_put_repairs_it(tmp_path):
    store = ArtifactStore(tmp_path)
    sha = store.put(b"alpha")
    path = store.path(sha)
    os.chmod(path, 0o644)
    path.write_bytes(b"alphA")
    with pytest.raises(CorruptArtifactError, match="corrupted on disk, refused") as info:
        store.get(sha)
    assert info.value.sha256 == sha
    store.put(b"alpha")
    assert store.get(sha) == b"alpha"
    path.unlink()
    assert not store.has(sha)
    with pytest.raises(CorruptArtifactError, match="missing from the artifact store"):
        store.get(sha)


def test_bad_addresses_are_refused(tmp_path):
    store = ArtifactStore(tmp_path)
    for bad in ["", "../" + "0" * 61, "A" * 64, "0" * 63]:
        with pytest.raises(InvalidInput, match="not 64 lowercase hex"):
            store.get(bad)
