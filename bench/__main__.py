"""Run benchmarks: ``python -m bench [NAME ...]`` (default: all)."""

from __future__ import annotations

import importlib
import json
import sys

from bench.common import write

BENCHMARKS = (
    "sim",
    "mppi",
    "server",
    "server_load",
    "zenoh",
    "terrain",
    "fe_step",
    "scratch",
    "drive_load",
    "train_device",
    "server_scale",
    "train_memory",
    "infer_device",
)


def main(names: list[str]) -> None:
    for name in names or BENCHMARKS:
        if name not in BENCHMARKS:
            raise SystemExit(f"unknown benchmark {name!r}; choose from {', '.join(BENCHMARKS)}")
        module = importlib.import_module(f"bench.{name}")
        figures = module.run()
        path = write(name, figures)
        print(json.dumps(figures, indent=2))
        if hasattr(module, "table"):  # a summary of the figures above
            module.table(figures)
        print(f"wrote {path}")


if __name__ == "__main__":
    main(sys.argv[1:])
