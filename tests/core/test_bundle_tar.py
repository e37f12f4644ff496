"""The bundle archive: deterministic packing, verified unpacking, and refusal of unsafe archives."""

import io
import tarfile

import pytest
import torch

from vertiakd import bundle_tar
from vertiakd.bundle import Bundle, BundleError, BundleWriter


@pytest.fixture
def bundle_dir(tmp_path):
    writer = BundleWriter()
    writer.add_tensors("basis", {"w": torch.arange(6.0).reshape(2, 3)})
    writer.add_document("config", {"n": 1})
    writer.write(tmp_path / "b", preset="quick", config_digest="d")
    return tmp_path / "b"


def _tar(members: dict[str, bytes], kind=tarfile.REGTYPE, mode="w") -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode=mode) as tar:
        for name, data in members.items():
            info = tarfile.TarInfo(name)
            info.type = kind
            info.size = len(data) if kind == tarfile.REGTYPE else 0
            tar.addfile(info, io.BytesIO(data) if kind == tarfile.REGTYPE else None)
    return buf.getvalue()


def _members(data: bytes) -> dict[str, bytes]:
    with tarfile.open(fileobj=io.BytesIO(data)) as tar:
        return {m.name: tar.extractfile(m).read() for m in tar}


def test_round_trip_is_verified_and_deterministic(bundle_dir, tmp_path):
    data = bundle_tar.pack_dir(bundle_dir)
    assert data == bundle_tar.pack_dir(bundle_dir)
    back = bundle_tar.unpack(data, tmp_path / "out")
    original = Bundle.open(bundle_dir)
    assert back.version == original.version
    assert back.tensors("basis")["w"].tolist() == original.tensors("basis")["w"].tolist()
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == [
        "basis.safetensors",
        "config.json",
        "manifest.json",
    ]


def test_unpacks_dot_slash_names_and_gzip(bundle_dir, tmp_path):
    members = {f"./{k}": v for k, v in _members(bundle_tar.pack_dir(bundle_dir)).items()}
    assert (
        bundle_tar.unpack(_tar(members, mode="w:gz"), tmp_path / "gz").version
        == Bundle.open(bundle_dir).version
    )


@pytest.mark.parametrize(
    ("members", "kind", "message"),
    [
        ({"../evil.json": b"{}"}, tarfile.REGTYPE, "plain file names"),
        ({"sub/config.json": b"{}"}, tarfile.REGTYPE, "plain file names"),
        ({"config.json": b""}, tarfile.SYMTYPE, "only regular files"),
        ({"config.json": b"{}"}, tarfile.REGTYPE, "manifest.json is missing"),
    ],
)
def test_refuses_unsafe_or_incomplete_archives(tmp_path, members, kind, message):
    with pytest.raises(BundleError, match=message):
        bundle_tar.unpack(_tar(members, kind), tmp_path / "out")
    assert not (tmp_path / "out").exists()
    assert list(tmp_path.iterdir()) == []  # no temporary folder left either


def test_refuses_tampered_extra_truncated_and_oversized(bundle_dir, tmp_path):
    members = _members(bundle_tar.pack_dir(bundle_dir))
    with pytest.raises(BundleError, match="config.json: content hash mismatch"):
        bundle_tar.unpack(_tar({**members, "config.json": b'{"n": 2}'}), tmp_path / "x1")
    with pytest.raises(BundleError, match="extra.json: not listed"):
        bundle_tar.unpack(_tar({**members, "extra.json": b"{}"}), tmp_path / "x2")
    data = bundle_tar.pack_dir(bundle_dir)
    with pytest.raises(BundleError, match="not a readable tar archive"):
        bundle_tar.unpack(data[:700], tmp_path / "x3")  # inside the first member
    with pytest.raises(BundleError, match="expands past the limit of 100 bytes"):
        bundle_tar.unpack(data, tmp_path / "x4", max_unpacked_bytes=100)
    with pytest.raises(BundleError, match="already exists"):
        bundle_tar.unpack(data, bundle_dir)
