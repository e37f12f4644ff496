import json

import numpy as np
import pytest
import torch

from tests.fleet_server_fixtures import list_in_manifest
from vertiakd.bundle import Bundle, BundleError, BundleWriter


def _write(tmp_path, scale=1.0):
    w = BundleWriter()
    torch.manual_seed(0)
    net = torch.nn.Linear(4, 3)
    w.add_tensors("model", {k: v * scale for k, v in net.state_dict().items()})
    w.add_tensors("pca", {"components": np.eye(3), "mean": np.zeros(3)})
    w.add_document("config", {"hidden": 4, "name": "x"})
    return w.write(tmp_path / "b", preset="quick", config_digest="abc", provenance={"seed": 0}), net


def test_round_trip_is_exact_and_versioned_by_content(tmp_path):
    manifest, net = _write(tmp_path)
    b = Bundle.open(tmp_path / "b")
    assert b.version == manifest.version
    for k, v in net.state_dict().items():
        assert torch.equal(b.tensors("model")[k], v)
    assert b.tensors("pca")["components"].dtype == torch.float64
    assert b.document("config") == {"hidden": 4, "name": "x"}
    again, _ = _write(tmp_path)  # same content, rewritten in place
    assert again.version == manifest.version
    other, _ = _write(tmp_path, scale=2.0)
    assert other.version != manifest.version


def test_corruption_and_bad_names_are_refused(tmp_path):
    _write(tmp_path)
    (tmp_path / "b" / "config.json").write_text(json.dumps({"hidden": 5}))
    with pytest.raises(BundleError, match="config.json: content hash mismatch"):
        Bundle.open(tmp_path / "b")
    (tmp_path / "b" / "model.safetensors").unlink()
    with pytest.raises(BundleError):
        Bundle.open(tmp_path / "b")
    with pytest.raises(BundleError, match="manifest.json is missing"):
        Bundle.open(tmp_path)
    with pytest.raises(BundleError, match="'../evil.safetensors': not a bundle file name"):
        BundleWriter().add_tensors("../evil", {"a": torch.zeros(1)})
    with pytest.raises(BundleError, match="'manifest.json': not a bundle file name"):
        BundleWriter().add_document("manifest", {})
    with pytest.raises(BundleError, match="not JSON-serialisable"):
        BundleWriter().add_document("d", {"a": float("nan")})


@pytest.mark.parametrize(
    "name",
    [
        "{outside}",
        "../outside.json",
        "b/../../outside.json",
        "./config.json",
        ".hidden.json",
        "config.json\x00",
        "Config.json",
        "config.txt",
        "manifest.json",
        "x" * 101 + ".json",
    ],
)
def test_a_manifest_naming_anything_but_a_plain_file_name_is_refused_before_any_file_is_read(tmp_path, name):
    outside = tmp_path / "outside.json"
    content = b"a file outside the bundle"
    name = name.format(outside=outside)
    refusals = set()
    # The answer must not tell whether the path exists or what it holds.
    for data, exists in [(content, True), (b"other bytes", True), (b"other bytes", False)]:
        if exists:
            outside.write_bytes(content)
        else:
            outside.unlink()
        _write(tmp_path)
        list_in_manifest(tmp_path / "b", name, data)
        with pytest.raises(BundleError, match="not a bundle file name") as info:
            Bundle.open(tmp_path / "b")
        refusals.add(str(info.value))
    assert len(refusals) == 1
