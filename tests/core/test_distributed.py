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

from vertiakd.config import preset
from vertiakd.distributed import gather_rows, shard_rows, world
from vertiakd.fe_training import TrajectorySegments, train_function_encoder
from vertiakd.function_encoder import input_dim
from vertiakd.triplets import train_mobility_encoder
from vertiakd.windows import TOKEN_DIM, WindowDataset

STEPS = 12
# Relative difference allowed between the curves: the processes embed and roll out smaller batches,
# whose floating-point sums round differently, and Adam carries that on from step to step (measured:
# at most 7e-7 for the encoder, 1.2e-7 for the function encoder, over 12 steps).
RTOL = 1e-5


def _windows() -> WindowDataset:
    cfg, gen, rng = preset("quick"), torch.Generator().manual_seed(3), np.random.default_rng(3)
    vehicles, worlds, per_episode, length = 4, 2, 120, cfg.encoder.window
    episodes = vehicles * worlds * 2  # two per vehicle and world: one can be held out
    starts = np.concatenate(
        [e * per_episode + np.arange(0, per_episode - length, 4) for e in range(episodes)]
    )
    episode = starts // per_episode
    vehicle = episode // (2 * worlds)
    configs = torch.from_numpy(rng.uniform(0, 1, (vehicles, 3)).astype(np.float32))
    # Each vehicle's transitions differ in scale, so that the triplets have something to separate.
    scale = torch.repeat_interleave(torch.linspace(0.5, 2.0, vehicles), 2 * worlds * per_episode)[:, None]
    return WindowDataset(
        tokens=torch.randn(episodes * per_episode, TOKEN_DIM, generator=gen) * scale,
        terrain=torch.randn(episodes * per_episode, 8, generator=gen),
        episode=np.repeat(np.arange(episodes), per_episode),
        starts=starts.astype(np.int64),
        config=configs[vehicle],
        vehicle=vehicle.astype(np.int64),
        world=((episode // 2) % worlds).astype(np.int64),
        window=length,
    )


SHAPE = (2, 4, 4)
_TERRAIN = torch.randn(2, 2 * int(np.prod(SHAPE)), generator=torch.Generator().manual_seed(5))


def _terrain(world_ids, poses: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Feature maps that depend on the pose alone, the same in every process."""
    f = torch.tanh(poses[:, :2] @ _TERRAIN).reshape(-1, 2, *SHAPE)
    return f[:, 0], f[:, 1]


def _segments(m: int, seed: int) -> TrajectorySegments:
    gen, t = torch.Generator().manual_seed(seed), preset("quick").function_encoder.rollout_steps
    poses = torch.randn(m, t, 6, generator=gen)
    elev, sem = _terrain(None, poses.reshape(-1, 6))
    return TrajectorySegments(
        x=torch.randn(m, t, input_dim(1), generator=gen) * 0.1,
        u=torch.rand(m, t, 2, generator=gen) * 2 - 1,
        x_next=torch.randn(m, t, 6, generator=gen) * 0.05,
        poses=poses,
        world_ids=("w",) * m,
        elev=elev.reshape(m, t, *SHAPE),
        sem=sem.reshape(m, t, *SHAPE),
    )


def _curve(which: str) -> list[float]:
    cfg = preset("quick")
    if which == "encoder":
        enc = cfg.encoder.model_copy(
            update={"max_iters": STEPS, "eval_every": 4, "pool_refresh": 6, "batch": 32}
        )
        data = _windows()
        train, val = data.split(0.25, 0)
        return [h["loss"] for h in train_mobility_encoder(train, enc, seed=0, val=val).history]
    fe = cfg.function_encoder.model_copy(update={"hidden": 16, "steps": STEPS, "descriptors_per_step": 2})
    groups = {str(k): _segments(2 * fe.traj_per_descriptor, k) for k in range(3)}
    return train_function_encoder(groups, _terrain, fe, seed=0).losses


def _rank(rank: int, size: int, store: str, which: str, out: str) -> None:
    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"file://{store}", rank=rank, world_size=size)
    try:
        curve = _curve(which)
        if rank == 0:
            Path(out).write_text(json.dumps(curve))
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
        alone = _curve(which)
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
