"""Exit codes of `vertiakd drive` and `vertiakd demo`: one per way a run ends, distinct, listed in help."""

from __future__ import annotations

from typer.testing import CliRunner

from client.outcome import ExitCode
from vertiakd.cli import app


def test_every_end_has_its_own_code_and_only_the_goal_is_zero() -> None:
    ends = ["goal", "time_limit", "stuck", "rollover", "vehicle_lost", "vehicle_reset"]
    codes = [ExitCode.for_end(e) for e in ends]
    assert codes[0] == 0 and all(c != 0 for c in codes[1:]) and len(set(codes)) == len(codes)
    assert 2 not in set(ExitCode)  # click's usage errors


def test_the_help_lists_the_codes() -> None:
    for command in ("drive", "demo"):
        text = " ".join(CliRunner().invoke(app, [command, "--help"], env={"COLUMNS": "200"}).output.split())
        assert "0 goal" in text and "7 server unreachable" in text and "6 link lost" in text, text


def test_a_failure_before_the_run_ends_maps_to_its_code() -> None:
    import httpx

    from client.link import VehicleNotFound
    from client.prior import ServerUnreachable
    from vertiakd.bundle import BundleError

    assert ExitCode.for_error(ServerUnreachable("no server")) == ExitCode.SERVER_UNREACHABLE
    assert ExitCode.for_error(httpx.ConnectError("refused")) == ExitCode.SERVER_UNREACHABLE
    assert ExitCode.for_error(VehicleNotFound("no vehicle")) == ExitCode.LINK_LOST
    assert ExitCode.for_error(BundleError("bad bundle")) == ExitCode.ERROR
    assert ExitCode.for_error(KeyError("a bug")) is None
