"""Mixed precision (``train --precision bf16``): the trainers' forward passes under bfloat16 autocast
follow the float32 loss curves closely, and bf16 is part of the stages' checkpoint keys."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from tests.core.synthetic_training import curve
from vertiakd.autoencoder import train_autoencoder
from vertiakd.cli import app
from vertiakd.config import preset
from vertiakd.devices import autocast
from vertiakd.pipeline import stage_keys

# Largest relative difference from the float32 curve at any step, measured on these synthetic runs:
# 1.7e-2 for the mobility encoder (12 steps; its triplet loss is a small difference of distances),
# 1.1e-3 for the function encoder (12) and the elevation autoencoder (30). bfloat16 keeps 8 bits of
# mantissa (relative rounding 4e-3); the limits leave room for other CPUs' kernels.
RTOL = {"encoder": 6e-2, "function_encoder": 1e-2, "autoencoder": 1e-2}


def _autoencoder_curve(precision: str) -> list[float]:
    cfg = preset("quick")
    patches = np.random.default_rng(0).normal(0.0, 0.2, (256, cfg.patch.size, cfg.patch.size))
    ae = cfg.autoencoder.model_copy(update={"steps": 30, "batch": 32})
    return train_autoencoder(
        patches.astype(np.float32), "elevation", ae, cfg.patch, seed=0, precision=precision
    )[1]


@pytest.mark.slow
@pytest.mark.parametrize("which", ["encoder", "function_encoder", "autoencoder"])
def test_bf16_follows_the_fp32_loss_curve(which):
    run = _autoencoder_curve if which == "autoencoder" else lambda p: curve(which, p)
    full, mixed = np.array(run("fp32")), np.array(run("bf16"))
    assert full[-1] < full[0]  # the curve falls, so following it means something
    assert not np.array_equal(mixed, full)  # autocast did compute in bfloat16
    np.testing.assert_allclose(mixed, full, rtol=RTOL[which])


def test_autocast_computes_matmuls_in_bfloat16_only_for_bf16():
    a = torch.randn(4, 4)
    with autocast("cpu", "bf16"):
        assert (a @ a).dtype == torch.bfloat16
    with autocast("cpu", "fp32"):
        assert (a @ a).dtype == torch.float32
    with pytest.raises(ValueError, match="expected one of fp32, bf16"):
        autocast("cpu", "fp16")


def test_bf16_stages_have_their_own_checkpoint_keys():
    cfg = preset("quick")
    fp32, bf16 = stage_keys(cfg, "data"), stage_keys(cfg, "data", "bf16")
    assert stage_keys(cfg, "data", "fp32") == fp32  # float32 keys are those of before the option
    assert set(fp32) == set(bf16) and not set(fp32.values()) & set(bf16.values())


def test_train_refuses_an_unknown_precision_before_collecting(tmp_path):
    data = tmp_path / "data"
    result = CliRunner().invoke(
        app, ["train", "--data", str(data), "--out", str(tmp_path), "--precision", "fp16"]
    )
    assert result.exit_code == 2 and "expected one of fp32, bf16" in result.output
    assert not data.exists()
