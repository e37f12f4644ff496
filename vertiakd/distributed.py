"""Data-parallel training with ``torch.distributed``: one process per device, launched by ``torchrun``.

The mobility encoder and the function encoder split each step's global batch between the processes and
wrap their step in :class:`~torch.nn.parallel.DistributedDataParallel`, which averages the gradients; every
process draws the same global batch from the same seeded generators, so a run on W processes follows
the loss curve of one process with the same batch (up to floating-point rounding): see
:func:`shard_rows` and :func:`gather_rows`. The other stages run on process 0 alone.

``torchrun`` sets ``WORLD_SIZE``, ``RANK`` and the rendezvous; :func:`process_group` joins it (gloo on the
CPU, nccl on CUDA) when ``WORLD_SIZE`` > 1 and does nothing otherwise.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from datetime import timedelta

import torch
import torch.distributed as dist
from torch import Tensor, nn

WAIT = timedelta(hours=24)  # the longest a process waits for the others at a collective


def world() -> tuple[int, int]:
    """(rank, size) of this process in the process group; (0, 1) outside one."""
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def is_main() -> bool:
    """Whether this process writes files and prints progress (rank 0, or the only process)."""
    return world()[0] == 0


@contextmanager
def process_group(device: torch.device) -> Iterator[tuple[int, int]]:
    """Join the group ``torchrun`` describes in the environment when ``WORLD_SIZE`` > 1 (nccl for CUDA,
    gloo otherwise; each process takes CUDA device ``LOCAL_RANK``), leave it when the block exits; yields
    (rank, size)."""
    size = int(os.environ.get("WORLD_SIZE", "1"))
    if size <= 1 or dist.is_initialized():
        yield world()
        return
    if device.type == "cuda":
        torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")))
    # While process 0 trains a stage alone the others wait at a barrier: hours at the paper's sizes.
    dist.init_process_group("nccl" if device.type == "cuda" else "gloo", timeout=WAIT)
    try:
        yield world()
    finally:
        dist.destroy_process_group()


def barrier() -> None:
    """Wait until every process got here (nothing to wait for alone)."""
    if world()[1] > 1:
        dist.barrier()


def wrap(module: nn.Module) -> nn.Module:
    """``module`` in DistributedDataParallel when there are several processes (its gradients averaged
    over them at each backward), else ``module`` itself."""
    if world()[1] == 1:
        return module
    return nn.parallel.DistributedDataParallel(module)


def _share(n: int, rank: int, size: int) -> slice:
    base, extra = divmod(n, size)
    start = rank * base + min(rank, extra)
    return slice(start, start + base + (rank < extra))


def shard_rows(n: int) -> slice:
    """This process's contiguous share of ``n`` rows (``torch.tensor_split``'s: sizes differ by at most 1)."""
    return _share(n, *world())


def gather_rows(local: Tensor, n: int) -> Tensor:
    """The (n, ...) rows that all processes computed, each its :func:`shard_rows` share, concatenated in
    rank order; this process's share keeps its autograd graph, the others' arrive without one.

    A loss over the whole batch then has, on each process, the gradient of its own rows only; scaled by
    the number of processes before backward, DDP's average over them is the one-process gradient."""
    rank, size = world()
    if size == 1:
        return local
    sizes = [len(range(n)[_share(n, r, size)]) for r in range(size)]
    if local.shape[0] != sizes[rank]:
        raise ValueError(f"process {rank} holds {local.shape[0]} rows, its share of {n} is {sizes[rank]}")
    # Equal sizes on the wire (gloo gathers no uneven tensors): padded to the largest share, then cut.
    padded = local.new_zeros((sizes[0], *local.shape[1:]))
    padded[: sizes[rank]] = local.detach()
    parts = [torch.empty_like(padded) for _ in range(size)]
    dist.all_gather(parts, padded)
    rows = [part[:s] for part, s in zip(parts, sizes, strict=True)]
    rows[rank] = local
    return torch.cat(rows)


def mean_over_processes(value: Tensor) -> Tensor:
    """The mean of a scalar over the processes (the same value on every one); ``value`` outside a group."""
    if world()[1] == 1:
        return value
    total = value.detach().clone()
    dist.all_reduce(total)
    return total / world()[1]
