import hashlib
import os
import stat
import tempfile

import pytest

from fleet_registry import ArtifactStore, CorruptArtifactError, InvalidInput
from fleet_registry.scratch import locked_temp_dir, remove_abandoned
from tests.fleet_server_fixtures import STALLED_WRITER_BYTES, stalled_writer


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


@pytest.mark.slow
def test_what_a_writer_killed_mid_put_left_is_removed_once_it_is_dead_never_before(tmp_path):
    store = ArtifactStore(tmp_path / "a")
    temp_dir = tmp_path / "tmp"
    temp_dir.mkdir()
    with stalled_writer(store.root, temp_dir, "vertiakd-publish-"):
        [temp] = store.root.glob("??/.tmp-*")
        [folder] = temp_dir.iterdir()
        assert temp.stat().st_size == STALLED_WRITER_BYTES
        assert store.remove_abandoned() == [] and remove_abandoned([folder]) == [], "in use: kept"
    # SIGKILLed: nothing else ran in it, and its locks went with it.
    assert store.remove_abandoned(dry_run=True) == [(temp, STALLED_WRITER_BYTES)] and temp.exists()
    assert store.remove_abandoned() == [(temp, STALLED_WRITER_BYTES)] and not temp.exists()
    assert remove_abandoned([folder]) == [(folder, len(b"part of an upload"))] and not folder.exists()
    assert list(store.blobs()) == [] and store.remove_abandoned() == []


def test_a_live_folder_is_kept_and_an_unlocked_one_removed_in_one_process_too(tmp_path, monkeypatch):
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    link = tmp_path / "vertiakd-publish-link"
    link.symlink_to(tmp_path / "elsewhere", target_is_directory=True)
    (tmp_path / "elsewhere").mkdir()
    with locked_temp_dir("vertiakd-publish-") as live:
        abandoned = tmp_path / "vertiakd-publish-old"
        (abandoned / "bundle").mkdir(parents=True)
        removed = remove_abandoned(sorted(tmp_path.glob("vertiakd-publish-*")))
        assert removed == [(abandoned, 0)] and live.is_dir() and link.is_symlink()
    assert not live.exists()
