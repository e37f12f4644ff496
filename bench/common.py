"""Shared benchmark plumbing: machine facts and the JSON writer."""

from __future__ import annotations

import json
import os
import platform
import statistics
import subprocess
import time
from pathlib import Path
from typing import Any

import torch

RESULTS = Path(__file__).parent / "results"


def matmul_gflops(n: int = 2048) -> float:
    """Measured float32 matmul rate (GFLOP/s) of an n x n torch.mm: the median of 10 after warm-up."""
    a, b = torch.randn(n, n), torch.randn(n, n)
    for _ in range(2):
        torch.mm(a, b)
    seconds = []
    for _ in range(10):
        start = time.perf_counter()
        torch.mm(a, b)
        seconds.append(time.perf_counter() - start)
    return 2 * n**3 / statistics.median(seconds) / 1e9


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as fh:
            return next((line.split(":", 1)[1].strip() for line in fh if line.startswith("model name")), "")
    except OSError:
        return platform.processor()


def machine() -> dict[str, Any]:
    """Facts that make figures from different days comparable: this VM's speed varied by 2x between
    days (matmul 129 to 279 GFLOP/s at 2 threads), so every result carries the rate measured with it,
    on all cores whatever thread count the benchmark ran at."""
    threads = torch.get_num_threads()
    torch.set_num_threads(os.cpu_count() or 1)
    try:
        gflops = matmul_gflops()
    finally:
        torch.set_num_threads(threads)
    return {
        "cpu": _cpu_model(),
        "cpu_count": os.cpu_count(),
        "matmul_gflops_all_cores": round(gflops, 1),
        "torch_threads": threads,
        "python": platform.python_version(),
        "torch": torch.__version__,
        "platform": platform.platform(),
    }


# A checkout of another commit (`git worktree add /tmp/base COMMIT`) that a benchmark measures side by side.
BASELINE_ENV = "VERTIAKD_BENCH_BASELINE"


def commit(tree: Path) -> str:
    """The commit checked out at ``tree``."""
    return subprocess.run(
        ["git", "rev-parse", "HEAD"], cwd=tree, capture_output=True, text=True, check=True
    ).stdout.strip()


def write(name: str, figures: dict[str, Any]) -> Path:
    RESULTS.mkdir(parents=True, exist_ok=True)
    path = RESULTS / f"{name}.json"
    payload = {"benchmark": name, "when": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), **figures}
    payload["machine"] = machine()
    path.write_text(json.dumps(payload, indent=2) + "\n")
    return path
