"""Peak memory of ``vertiakd train`` on a dataset ``SCALE`` times the quick preset's (4x: 12 simulated
minutes per vehicle and world instead of 3), this tree against ``$VERTIAKD_BENCH_BASELINE`` (a checkout
of another commit, e.g. ``git worktree add /tmp/base COMMIT``) when it is set.

Each run is ``vertiakd train`` in its own process on the same dataset (collected once under
``$VERTIAKD_BENCH_DATA``, default ``runs/quick_x4/data``), every stage with few steps (``STEPS``): the
data path is what is measured, not the optimisation. The process's ``/proc`` status is sampled every
50 ms: peak ``RssAnon`` (memory the process itself holds, what memory-mapped logs save), peak
``RssFile`` (file pages mapped and resident, which the kernel may drop under pressure) and ``VmHWM``
(the peak of both, as ``time -v`` reports it).
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from bench.common import commit, machine

SCALE = 4
DATA_ENV, BASELINE_ENV = "VERTIAKD_BENCH_DATA", "VERTIAKD_BENCH_BASELINE"
ROOT = Path(__file__).resolve().parents[1]
STEPS = (
    "autoencoder.steps=100",
    "encoder.max_iters=40",
    "encoder.eval_every=20",
    "function_encoder.steps=10",
    "coefficients.refine_steps=2",
)
SAMPLE_S = 0.05


def _collect(data: Path) -> None:
    from rich.console import Console

    from vertiakd.cli.train_cmd import ensure_fleet_data
    from vertiakd.config import preset, with_overrides

    quick = preset("quick")
    cfg = with_overrides(quick, [f"collect.minutes={quick.collect.minutes * SCALE}"])
    ensure_fleet_data(cfg, data, 2, Console(stderr=True))


def _status_kib(pid: int) -> dict[str, int]:
    out = {}
    with open(f"/proc/{pid}/status") as fh:
        for line in fh:
            name, _, value = line.partition(":")
            if name in ("RssAnon", "RssFile", "VmHWM"):
                out[name] = int(value.split()[0])
    return out


def _train(tree: Path | None, data: Path, out: Path) -> dict[str, Any]:
    if tree is None:
        command, env = [sys.executable, "-m", "vertiakd.cli"], dict(os.environ)
    else:  # -P: the current folder must not shadow the other tree's packages
        command = [sys.executable, "-P", "-c", "from vertiakd.cli import main; main()"]
        env = {**os.environ, "PYTHONPATH": str(tree.resolve())}
    args = ["train", "--data", str(data), "--out", str(out)] + [a for s in STEPS for a in ("--set", s)]
    env |= {"OMP_NUM_THREADS": "1"}
    start = time.perf_counter()
    proc = subprocess.Popen([*command, *args], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    peak = {"RssAnon": 0, "RssFile": 0, "VmHWM": 0}
    while proc.poll() is None:
        try:
            now = _status_kib(proc.pid)
        except (FileNotFoundError, ProcessLookupError):
            break
        peak = {k: max(peak[k], now.get(k, 0)) for k in peak}
        time.sleep(SAMPLE_S)
    _, err = proc.communicate()
    if proc.returncode != 0:
        raise RuntimeError(f"train exited {proc.returncode}:\n{err.decode()[-3000:]}")
    return {f"peak_{k}_mib": round(v / 1024, 1) for k, v in peak.items()} | {
        "wall_s": round(time.perf_counter() - start, 1)
    }


def run() -> dict[str, Any]:
    data = Path(os.environ.get(DATA_ENV, ROOT / "runs" / "quick_x4" / "data"))
    _collect(data)
    rows = sum(1 for _ in data.glob("logs/*.npz"))
    size_mib = sum(f.stat().st_size for f in data.rglob("*") if f.is_file()) / 2**20
    baseline = os.environ.get(BASELINE_ENV)
    trees: dict[str, Path | None] = {"this": None} | ({"baseline": Path(baseline)} if baseline else {})
    runs = {}
    for name, tree in trees.items():
        with tempfile.TemporaryDirectory(prefix="vertiakd-trainmem-") as tmp:
            runs[name] = _train(tree, data, Path(tmp))
    return {
        "scale": SCALE,
        "dataset": {"path": str(data), "logs": rows, "mib": round(size_mib, 1)},
        "steps": list(STEPS),
        "commit": commit(ROOT),
        "baseline_commit": commit(Path(baseline)) if baseline else None,
        "runs": runs,
        **machine(),
    }
