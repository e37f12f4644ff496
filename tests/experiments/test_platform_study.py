"""``vertiakd study platforms`` (issue 35): the heterogeneity matrices over physically different platforms."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from sim.terrain import WorldSpec
from vertiakd.cli import app
from vertiakd.experiments.heterogeneity import HORIZON, platform_study


def test_the_matrices_compare_every_platform_with_every_other(tmp_path):
    doc = platform_study(
        ["four-wheeler", "trailer"], [WorldSpec.parse("2:low")], 1.0, 0, episode_seconds=10.0
    )
    ratio = np.array(doc["ratio"][str(HORIZON)])
    assert doc["platforms"] == ["four-wheeler", "trailer"] and ratio.shape == (2, 2)
    np.testing.assert_allclose(np.diag(ratio), 1.0)
    # own_best is the other platform's model's ratio on each platform's data.
    assert doc["own_best"] == {"four-wheeler": round(ratio[1, 0], 4), "trailer": round(ratio[0, 1], 4)}
    assert doc["all_own_best"] == (min(doc["own_best"].values()) > 1.0)
    assert np.array(doc["separation"]["yaw_rate"])[0, 1] > 0  # the same commands, different motion


def test_the_command_writes_strict_json_a_report_and_the_heat_maps(tmp_path):
    args = ["--platform", "four-wheeler", "--platform", "tracked", "--world", "2:low", "--minutes", "1"]
    args += ["--episode-seconds", "10", "--workers", "1", "--out", str(tmp_path)]
    result = CliRunner().invoke(app, ["study", "platforms", *args], env={"COLUMNS": "250"})
    assert result.exit_code == 0, result.output

    def no_nan(constant: str) -> None:
        raise AssertionError(f"platforms.json holds {constant}, which JSON does not have")

    doc = json.loads((tmp_path / "platforms.json").read_text(), parse_constant=no_nan)
    # A skid-steered platform explores with other commands: no episode pair measures its separation.
    assert doc["separation"]["yaw_rate"][0][1] is None and doc["separation"]["episodes"][0][1] == 0
    report = (tmp_path / "report.md").read_text()
    assert "| model \\ data | four-wheeler | tracked |" in report and "| four-wheeler | 0.000 | — |" in report
    own_best = ", ".join(f"{k} {v:.2f}" for k, v in doc["own_best"].items())
    assert own_best in report
    assert (tmp_path / "platforms.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize(
    ("args", "problem"),
    [
        (["--platform", "trailer"], "name at least two different platforms"),
        (["--platform", "trailer", "--platform", "hovercraft"], "unknown platform 'hovercraft'"),
    ],
)
def test_bad_platforms_are_refused(tmp_path, args, problem):
    result = CliRunner().invoke(
        app, ["study", "platforms", *args, "--out", str(tmp_path)], env={"COLUMNS": "250"}
    )
    assert result.exit_code == 2 and problem in result.output
    assert not (tmp_path / "platforms.json").exists()
