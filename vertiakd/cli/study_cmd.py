"""The ``vertiakd study`` sub-app and what its commands share: the exit status 2 on bad input, the
training-data check and the writing of each study's JSON (and plot)."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

import typer

from vertiakd.cli import app

if TYPE_CHECKING:
    from rich.console import Console

    from vertiakd.bundle import Bundle

study_app = typer.Typer(help="Simulator studies.", no_args_is_help=True)
app.add_typer(study_app, name="study")


@contextmanager
def _exit_2_on_bad_input(console: Console) -> Iterator[None]:
    """An unreadable bundle or dataset, or data a study cannot use: the message in red, exit status 2."""
    try:
        yield
    except (OSError, ValueError) as exc:
        console.print(f"[red]{exc}[/red]")
        raise typer.Exit(2) from exc


def _is_training_data(console: Console, bundle: Bundle, data: Path) -> bool:
    """Whether ``data`` is the dataset ``bundle`` was trained on (by sha256); a warning when it is not."""
    from vertiakd.dataset import content_sha256

    same = content_sha256(data) == bundle.manifest.provenance.get("dataset_sha256")
    if not same:
        console.print(
            "[yellow]this dataset is not the one the bundle was trained on (sha256 differs)[/yellow]"
        )
    return same


def _write_study(
    console: Console,
    out: Path,
    name: str,
    doc: Any,
    draw: Callable[[Path], None] | None = None,
    note: str = "",
) -> None:
    """``OUT/NAME.json`` (and ``OUT/NAME.png`` drawn by ``draw``), then a line saying what was written."""
    import json

    out.mkdir(parents=True, exist_ok=True)
    written = [out / f"{name}.json"]
    written[0].write_text(json.dumps(doc, indent=2) + "\n")
    if draw is not None:
        written.append(out / f"{name}.png")
        draw(written[1])
    console.print(f"wrote {' and '.join(map(str, written))}{note}")


# The commands live in three modules (they import the helpers above, so they come after them) and are
# registered here, in one list, because `vertiakd study --help` lists them in registration order.
from vertiakd.cli import study_library_cmd, study_model_cmd, study_simulator_cmd  # noqa: E402

study_app.command("divergence")(study_simulator_cmd.divergence)
study_app.command("identification")(study_library_cmd.identification)
study_app.command("transfer")(study_library_cmd.transfer)
study_app.command("probe")(study_library_cmd.probe)
study_app.command("history")(study_model_cmd.history)
study_app.command("heterogeneity")(study_simulator_cmd.heterogeneity)
study_app.command("platforms")(study_simulator_cmd.platforms)
study_app.command("one-step")(study_model_cmd.one_step)
