import json

import numpy as np
import pytest
import torch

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
    with pytest.raises(BundleError, match="must be lowercase"):
        BundleWriter().add_tensors("../evil", {"a": torch.zeros(1)})
    with pytest.raises(BundleError, match="not JSON-serialisable"):
        BundleWriter().add_document("d", {"a": float("nan")})
