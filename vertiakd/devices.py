"""Which torch device computes: one rule for every command that takes ``--device`` (or ``VERTIAKD_DEVICE``).

``auto`` picks the first CUDA device when this torch build sees one and the CPU otherwise; ``cpu``,
``cuda`` and ``cuda:N`` name one. Asking for a device that is not there is an error that says so, not
a silent fall back to the CPU.
"""

from __future__ import annotations

import re
from contextlib import AbstractContextManager
from typing import TYPE_CHECKING, TypeVar

if TYPE_CHECKING:
    import torch
    from torch import nn

M = TypeVar("M", bound="nn.Module")

DEVICE_ENV = "VERTIAKD_DEVICE"
DEVICE_HELP = "torch device: auto (cuda when present, else cpu), cpu, cuda or cuda:N"
_SPEC = re.compile(r"auto|cpu|cuda(:\d+)?")


def resolve_device(spec: str) -> torch.device:
    """The device ``spec`` names (module docstring); ValueError for anything else or a missing GPU."""
    import torch  # here: the CLI reads DEVICE_ENV and DEVICE_HELP without loading torch

    spec = spec.strip().lower()
    if not _SPEC.fullmatch(spec):
        raise ValueError(f"device {spec!r}: expected auto, cpu, cuda or cuda:N")
    if spec == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    device = torch.device(spec)
    if device.type == "cuda":
        if not torch.cuda.is_available():
            build = (
                "a CPU-only build" if torch.version.cuda is None else f"built for CUDA {torch.version.cuda}"
            )
            raise ValueError(f"device {spec!r}: torch {torch.__version__} ({build}) sees no CUDA device")
        count = torch.cuda.device_count()
        if device.index is not None and device.index >= count:
            raise ValueError(f"device {spec!r}: only {count} CUDA device(s), cuda:0 to cuda:{count - 1}")
    return device


def on_device(module: M, device: torch.device) -> M:
    """``module`` when its parameters are on ``device`` already, else a copy there: a model shared with
    CPU work (RLS, the descriptors) is never moved under it."""
    import copy

    at = next(module.parameters()).device
    if at.type == device.type and (device.index is None or at.index == device.index):
        return module
    return copy.deepcopy(module).to(device)


PRECISIONS = ("fp32", "bf16")
PRECISION_ENV = "VERTIAKD_PRECISION"
PRECISION_HELP = (
    "training precision: fp32, or bf16 (mixed: the trainers' forward passes under torch.autocast in "
    "bfloat16, weights, optimiser and Eqn. 2 in float32/64)"
)


def check_precision(precision: str) -> str:
    """``precision`` when it is one of :data:`PRECISIONS`; ValueError naming them otherwise."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision {precision!r}: expected one of {', '.join(PRECISIONS)}")
    return precision


def autocast(device: torch.device | str, precision: str) -> AbstractContextManager[object]:
    """The context a training step's forward pass and loss run in: bfloat16 autocast for ``bf16`` (no
    loss scaling needed: bfloat16 has float32's exponent range), nothing for ``fp32``. The backward pass
    runs outside it, as torch recommends."""
    import torch

    check_precision(precision)
    return torch.autocast(torch.device(device).type, dtype=torch.bfloat16, enabled=precision == "bf16")
