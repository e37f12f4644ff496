"""The whole demo on a quiet machine and on a busy one (issue 30, acceptance: "run five times each on a
quiet machine and with two busy processes pinned to both cores: success, Hausdorff distance,
plan-time percentiles, achieved K and watchdog stops for each; under load at least 4 of 5 s-curve runs
reach the goal with zero watchdog stops").

Each run is ``vertiakd demo`` as a user types it (its defaults: the committed quick library, the
s-curve, a minute of exploration over Zenoh, then MPPI at K <= 128 and RLS), in its own folder. The
load is two processes spinning in pure Python, each pinned to one core (``os.sched_setaffinity``),
started before the busy runs and stopped after them; the quiet runs go first, without them (other
work on the machine is recorded as the load average). Watchdog stops count from the vehicle
process's log (``sim.process.watchdog_events``): those in the navigation's episode up to the run's
last state, not the one after the exploration (the client stops commanding while it asks for the
prior, by design) nor the one after its final brake.

Run: ``python -m bench drive_load`` (about 15 minutes; ``--runs N`` for fewer or more).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from bench.common import write
from sim.process import watchdog_events
from vertiakd.logs import read_log

RUNS = 5
RUN_TIMEOUT_S = 600
VERTIAKD = str(Path(sys.executable).with_name("vertiakd"))


def _spin(core: int, stop: Any) -> None:
    os.sched_setaffinity(0, {core})
    x = 0
    while not stop.is_set():
        for _ in range(100_000):
            x += 1


class CpuLoad:
    """One busy process per core while the block runs."""

    def __enter__(self) -> CpuLoad:
        context = multiprocessing.get_context("spawn")
        self._stop = context.Event()
        cores = sorted(os.sched_getaffinity(0))
        self._procs = [context.Process(target=_spin, args=(c, self._stop), daemon=True) for c in cores]
        for proc in self._procs:
            proc.start()
        return self

    def __exit__(self, *_: object) -> None:
        self._stop.set()
        for proc in self._procs:
            proc.join(5)
            if proc.is_alive():
                proc.kill()


def one_run(out: Path) -> dict[str, Any]:
    """``vertiakd demo --out OUT`` to its end: its exit code and the figures of its summary."""
    started = time.monotonic()
    done = subprocess.run(
        [VERTIAKD, "demo", "--out", str(out)], capture_output=True, text=True, timeout=RUN_TIMEOUT_S
    )
    wall = time.monotonic() - started
    summary_path = out / "summary.json"
    if not summary_path.exists():
        return {"exit_code": done.returncode, "error": done.stdout[-2000:] + done.stderr[-2000:]}
    client = json.loads(summary_path.read_text())["client"]
    events = watchdog_events((out / "vehicle.log").read_text())
    stops = None
    if "run" in client["files"]:
        end_t = float(read_log(client["files"]["run"]).t[-1])
        episode = max((e for _, _, e in events), default=0)
        stops = sum(kind == "stop" and e == episode and t <= end_t for kind, t, e in events)
    control = client["control"]
    return {
        "exit_code": done.returncode,
        "end": client["end"],
        "success": client["success"],
        "time_s": client["time_s"],
        "hausdorff_m": client["path"]["hausdorff_m"],
        "plan_ms": control["step_ms"],
        "plans_over_dt": control["steps_over_dt"],
        "plans": control["plans"],
        "samples_achieved": control["samples_achieved"],
        "braked_steps": control["braked_steps"],
        "command_rate_per_s": control["command_rate_per_s"],
        "watchdog_stops_navigating": stops,
        "watchdog_stops_all": sum(kind == "stop" for kind, _, _ in events),
        "wall_s": round(wall, 1),
    }


def phase(root: Path, name: str, runs: int) -> dict[str, Any]:
    load_before = os.getloadavg()[0]
    results = []
    for i in range(runs):
        result = one_run(root / f"{name}-{i}")
        print(f"{name} {i}: {json.dumps(result)}", flush=True)
        results.append(result)
    clean = [r for r in results if r.get("success") and r.get("watchdog_stops_navigating") == 0]
    hausdorff = [r["hausdorff_m"] for r in results if "hausdorff_m" in r]
    return {
        "runs": results,
        "goal_without_watchdog_stop": len(clean),
        "hausdorff_median_m": round(statistics.median(hausdorff), 3) if hausdorff else None,
        "plan_p50_median_ms": _median([r["plan_ms"]["p50"] for r in results if r.get("plan_ms")]),
        "load_average_1m": {"before": round(load_before, 2), "after": round(os.getloadavg()[0], 2)},
    }


def _median(values: list[float]) -> float | None:
    return round(statistics.median(values), 1) if values else None


def run(runs: int = RUNS) -> dict[str, Any]:
    with tempfile.TemporaryDirectory(prefix="vertiakd-drive-load-") as tmp:
        root = Path(tmp)
        quiet = phase(root, "quiet", runs)
        with CpuLoad():
            busy = phase(root, "busy", runs)
    return {
        "runs_per_phase": runs,
        "load": "one pure-Python spinning process pinned to each core during the busy phase",
        "quiet": quiet,
        "busy": busy,
        "target_busy_goal_without_watchdog_stop": f">= {max(1, round(0.8 * runs))} of {runs}",
        "target_met": busy["goal_without_watchdog_stop"] >= round(0.8 * runs),
    }


def table(figures: dict[str, Any]) -> None:
    """One line per run."""
    for name in ("quiet", "busy"):
        for i, r in enumerate(figures[name]["runs"]):
            if "end" not in r:
                print(f"{name} {i}: exit {r['exit_code']} without a summary")
                continue
            k = r["samples_achieved"] or {}
            print(
                f"{name} {i}: {r['end']:<10} HD {r['hausdorff_m']:.2f} m, plan p50/p99 "
                f"{r['plan_ms']['p50']:.0f}/{r['plan_ms']['p99']:.0f} ms, K min/p50 {k.get('min')}/"
                f"{k.get('p50')}, watchdog stops {r['watchdog_stops_navigating']}, exit {r['exit_code']}"
            )
    print(
        f"busy: {figures['busy']['goal_without_watchdog_stop']} of {figures['runs_per_phase']} reached the "
        f"goal with no watchdog stop (target {figures['target_busy_goal_without_watchdog_stop']})"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", type=int, default=RUNS, help="demo runs per phase")
    args = parser.parse_args()
    figures = run(args.runs)
    path = write("drive_load", figures)
    table(figures)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
