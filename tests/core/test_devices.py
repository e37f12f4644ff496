"""``--device``: one rule for every command, and a clear error for a device that is not there."""

import pytest
import torch
from typer.testing import CliRunner

from vertiakd.cli import app
from vertiakd.devices import resolve_device


def test_cpu_and_auto_without_a_gpu(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device(" AUTO ") == torch.device("cpu")


def test_auto_picks_cuda_when_torch_sees_one(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    assert resolve_device("auto") == torch.device("cuda")
    assert resolve_device("cuda:1") == torch.device("cuda", 1)
    with pytest.raises(ValueError, match=r"only 2 CUDA device\(s\), cuda:0 to cuda:1"):
        resolve_device("cuda:2")


def test_a_missing_or_unknown_device_is_refused(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(ValueError, match="sees no CUDA device"):
        resolve_device("cuda")
    for bad in ("gpu", "cuda:x", "", "mps"):
        with pytest.raises(ValueError, match="expected auto, cpu, cuda or cuda:N"):
            resolve_device(bad)


def test_train_refuses_a_missing_gpu_before_collecting(tmp_path, monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    data = tmp_path / "data"
    result = CliRunner().invoke(
        app, ["train", "--data", str(data), "--out", str(tmp_path), "--device", "cuda"]
    )
    assert result.exit_code == 2 and "sees no CUDA device" in result.output
    assert not data.exists()
    result = CliRunner().invoke(app, ["train", "--out", str(tmp_path)], env={"VERTIAKD_DEVICE": "tpu"})
    assert result.exit_code == 2 and "expected auto, cpu, cuda" in result.output
