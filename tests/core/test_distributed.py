"""Data-parallel training (vertiakd.distributed): two gloo processes, each with half of every batch,
follow the loss curve of one process with the same global batch, for the mobility encoder and the
function encoder."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from tests.core.synthetic_training import STEPS, curve
from vertiakd.distributed import gather_rows, shard_rows, world

# Relative difference allowed between the curves: the processes embed and roll out smaller batches,
# whose floating-point sums round differently, and Adam carries that on from step to step (measured:
# at most 7e-7 for the encoder, 1.2e-7 for the function encoder, over 12 steps).
RTOL = 1e-5


def _rank(rank: int, size: int, store: str, which: str, out: str) -> None:
    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"file://{store}", rank=rank, world_size=size)
    try:
        losses = curve(which)
        if rank == 0:
            Path(out).write_text(json.dumps(losses))
    finally:
        dist.destroy_process_group()


def _two_processes(tmp_path: Path, which: str) -> list[float]:
    out = tmp_path / f"{which}.json"
    mp.spawn(_rank, args=(2, str(tmp_path / "store"), which, str(out)), nprocs=2)
    return json.loads(out.read_text())


@pytest.mark.slow
@pytest.mark.parametrize("which", ["encoder", "function_encoder"])
def test_two_processes_follow_the_one_process_loss_curve(tmp_path, which):
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        alone = curve(which)
    finally:
        torch.set_num_threads(threads)
    together = _two_processes(tmp_path, which)
    assert len(together) == len(alone) == STEPS
    assert alone[-1] != alone[0]  # the curve moves, so agreeing on it means something
    np.testing.assert_allclose(together, alone, rtol=RTOL)


def test_outside_a_group_the_helpers_are_the_identity():
    assert world() == (0, 1)
    assert shard_rows(7) == slice(0, 7)
    rows = torch.arange(6.0)
    assert gather_rows(rows, 6) is rows


def test_shares_cover_the_rows_once(monkeypatch):
    for size in (2, 3, 4):
        shares = []
        for rank in range(size):
            monkeypatch.setattr("vertiakd.distributed.world", lambda r=rank, s=size: (r, s))
            shares.append(shard_rows(10))
        assert [i for s in shares for i in range(10)[s]] == list(range(10))
        assert max(s.stop - s.start for s in shares) - min(s.stop - s.start for s in shares) <= 1
    assert "WORLD_SIZE" not in os.environ or int(os.environ["WORLD_SIZE"]) == 1
