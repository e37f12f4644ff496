"""``--device``: one rule for every command, and a clear error for a device that is not there."""

import pytest
import torch
from typer.testing import CliRunner

from vertiakd.cli import app
from vertiakd.devices import on_device, resolve_device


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


def test_on_device_keeps_a_module_where_it_is_and_copies_it_elsewhere():
    module = torch.nn.Linear(3, 2)
    assert on_device(module, torch.device("cpu")) is module
    elsewhere = on_device(module, torch.device("meta"))  # a device every torch build has
    assert elsewhere is not module and elsewhere.weight.device.type == "meta"
    assert module.weight.device.type == "cpu"  # the original is not moved under the CPU work using it


def test_the_clients_dynamics_and_the_servers_engine_share_the_librarys_modules_on_the_cpu(tiny_library):
    from client.dynamics import FunctionEncoderDynamics
    from vertiakd.bundle import Bundle
    from vertiakd.library import TrainedModels
    from vertiakd.prior import PriorEngine

    models = TrainedModels.from_bundle(Bundle.open(tiny_library[1]))
    dynamics = FunctionEncoderDynamics(models.basis, models.terrain, models.preset.patch, models.fleet_alpha)
    assert dynamics.basis is models.basis and dynamics.terrain is models.terrain
    assert dynamics.alpha.device.type == "cpu" and dynamics.covariance.device.type == "cpu"
    engine = PriorEngine(models)
    assert engine.device == torch.device("cpu") and engine._mobility is models.encoder


def test_every_command_and_the_server_refuse_a_missing_gpu_before_working(tmp_path, monkeypatch):
    from pydantic import ValidationError

    from server.settings import Settings
    from vertiakd.experiments.navigation import NavigationSettings

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(ValidationError, match="sees no CUDA device"):
        Settings(device="cuda")
    assert Settings(device="auto").torch_device == torch.device("cpu")
    with pytest.raises(ValueError, match="sees no CUDA device"):
        NavigationSettings(device="cuda:0")
    runner = CliRunner()
    # serve hands its options to its workers through the environment: monkeypatch restores it after.
    monkeypatch.setenv("VERTIAKD_DEVICE", "cpu")
    result = runner.invoke(app, ["serve", "--device", "cuda"], env={"VERTIAKD_REGISTRY_URL": "sqlite://"})
    assert result.exit_code == 2 and "sees no CUDA device" in result.output
    # Before it looks for an API key or a vehicle: the user learns of the device first.
    result = runner.invoke(
        app,
        ["drive", "--vehicle-id", "v1", "--path", "straight", "--device", "cuda"],
        env={"VERTIAKD_API_KEY": ""},
    )
    assert result.exit_code == 2 and "sees no CUDA device" in result.output
    result = runner.invoke(
        app,
        ["eval", "navigation", "--bundle", str(tmp_path), "--vehicle", "1,1,1", "--out", str(tmp_path)],
        env={"VERTIAKD_DEVICE": "cuda"},
    )
    assert result.exit_code == 2 and "sees no CUDA device" in result.output
