"""``torch.jit.trace`` for the CPU inference passes that are bound by per-op overhead (the client's
dynamics step, the server's mobility-encoder pass)."""

from __future__ import annotations

import warnings
from typing import Any

import torch


def trace(module: torch.nn.Module, inputs: tuple[torch.Tensor, ...]) -> Any:
    """``module`` traced on ``inputs``, without the warnings that tracing by design brings: the shape
    checks' Python branches are frozen (callers pass valid inputs), and torch 2.13 deprecates tracing
    for ``torch.compile``, which is slower than eager for these passes (issue 5's measurements)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", torch.jit.TracerWarning)
        warnings.filterwarnings("ignore", "`torch.jit.trace", DeprecationWarning)
        return torch.jit.trace(module, inputs, check_trace=False)
