"""``torchrun --nproc-per-node 2 -m vertiakd.cli train``: two gloo processes train the tiny library's data
together (the mobility encoder and the function encoder data-parallel, the other stages on process 0),
one bundle is written, and its training losses are those of a one-process run."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.tiny import TINY_OVERRIDES
from vertiakd.bundle import Bundle

TORCHRUN = Path(sys.executable).with_name("torchrun")
RTOL = 1e-4  # the stages' final losses, 2 processes against 1 (tests/core/test_distributed.py: 7e-7/step)


def _train(data: Path, out: Path, launcher: list[str]) -> Bundle:
    args = ["train", "--data", str(data), "--out", str(out)]
    args += [a for o in TINY_OVERRIDES for a in ("--set", o)]
    env = os.environ | {"OMP_NUM_THREADS": "1", "COLUMNS": "200"}
    done = subprocess.run([*launcher, *args], capture_output=True, text=True, env=env, timeout=600)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    return Bundle.open(out / "bundle")


@pytest.mark.system
@pytest.mark.slow
def test_two_processes_train_the_library_one_process_trains(tiny_library: tuple[Path, Path], tmp_path: Path):
    data = tiny_library[0]
    alone = _train(data, tmp_path / "one", [sys.executable, "-m", "vertiakd.cli"])
    launcher = [str(TORCHRUN), "--standalone", "--nproc-per-node", "2", "-m", "vertiakd.cli"]
    together = _train(data, tmp_path / "two", launcher)
    a, b = alone.manifest.metrics, together.manifest.metrics
    for stage in ("encoder", "function_encoder"):
        assert b[stage]["final_loss"] == pytest.approx(a[stage]["final_loss"], rel=RTOL), stage
    # The autoencoders, which process 0 trains alone, are the one-process ones bit for bit.
    assert json.dumps(b["autoencoders"], sort_keys=True) == json.dumps(a["autoencoders"], sort_keys=True)
