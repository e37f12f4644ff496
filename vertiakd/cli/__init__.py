"""The ``vertiakd`` command. Each subcommand imports its part of the project lazily, so that
``vertiakd log info`` works without the simulator or the server installed."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING

import typer

from vertiakd.devices import DEVICE_ENV, DEVICE_HELP

if TYPE_CHECKING:
    import torch

app = typer.Typer(help="VertiAKD fleet adaptation service.", no_args_is_help=True, add_completion=False)
log_app = typer.Typer(
    help="Inspect log files, import robot logs, export them for Foxglove.", no_args_is_help=True
)
app.add_typer(log_app, name="log")

# MPPI rollout workers, an option of every command that drives with the client (drive, eval navigation).
MPPI_WORKERS = typer.Option(
    1,
    "--workers",
    help="MPPI rollout threads over chunks of the samples; with --threads 1, one per free core "
    "(on idle cores this beats as many torch threads: python -m bench mppi)",
)


# The torch device, an option of every command that computes with the models (train, drive, eval).
DEVICE = typer.Option("cpu", "--device", envvar=DEVICE_ENV, help=DEVICE_HELP)


def device_arg(spec: str) -> torch.device:
    """The device ``--device`` names (vertiakd.devices), or a usage error that says why not."""
    from vertiakd.devices import resolve_device

    try:
        return resolve_device(spec)
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint="--device") from exc


def use_cores(threads: int) -> None:
    """Set up a command that computes with torch: ``threads`` intra-op threads, and freed tensors kept in
    the heap for the next step instead of faulting fresh pages in every time (:mod:`vertiakd.heap`)."""
    import torch

    from vertiakd.heap import retain_heap

    torch.set_num_threads(threads)
    retain_heap()


@log_app.command("info")
def log_info(
    files: list[Path] = typer.Argument(..., help="log files (.npz)"),
    as_json: bool = typer.Option(False, "--json", help="print JSON instead of a table"),
) -> None:
    """Validate log files and print a summary of each."""
    import json

    from rich.console import Console
    from rich.table import Table

    from vertiakd.logs import LogFormatError, read_log, summarize

    console = Console()
    failed = False
    for path in files:
        try:
            summary = summarize(read_log(path))
        except LogFormatError as exc:
            console.print(f"[red]{path}: invalid log: {exc}[/red]")
            failed = True
            continue
        if as_json:
            print(json.dumps({"file": str(path), **summary}))
            continue
        table = Table(title=str(path), show_header=False)
        for key, value in summary.items():
            table.add_row(key, json.dumps(value) if isinstance(value, dict) else str(value))
        console.print(table)
    if failed:
        raise typer.Exit(1)


@contextmanager
def interruptible() -> Iterator[None]:
    """Inside the block Ctrl-C and SIGTERM both raise KeyboardInterrupt, so that the cleanups that stop
    a command's child processes run: SIGTERM would end Python without them, and a shell without job
    control starts background jobs with SIGINT ignored. The handlers are restored when it exits."""
    import signal

    def interrupt(signum: int, _frame: object) -> None:
        raise KeyboardInterrupt(signal.Signals(signum).name)

    previous = {sig: signal.signal(sig, interrupt) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def main() -> None:
    app()


# Subcommand modules register themselves on `app` when imported.
from vertiakd.cli import (
    collect_cmd,
    demo_cmd,
    drive_cmd,
    eval_cmd,
    fleet_cmd,
    keys_cmd,
    log_cmd,
    router_cmd,
    server_cmd,
    sim_cmd,
    study_cmd,
    train_cmd,
)
