"""Experiments of the paper on our simulator (wiring: the only code outside ``vertiakd/cli`` that may
import ``sim``)."""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any


def write_report(
    out: Path, results: dict[str, Any], render: Callable[[dict[str, Any]], str], start: float, plots: float
) -> dict[str, Any]:
    """Record the wall times (``perf_counter`` at the run's start and when plotting began) in
    ``results["wall_s"]``, then write ``results.json`` and ``report.md`` (``render(results)``) to ``out``."""
    now = time.perf_counter()
    results["wall_s"] = {"plots": round(now - plots, 2), "total": round(now - start, 2)}
    (out / "results.json").write_text(json.dumps(results, indent=1))
    (out / "report.md").write_text(render(results))
    return results
