"""`vertiakd eval all` on the tiny library: Tables I and II in one run, the combined report, and a rerun
that keeps the finished parts."""

import json

import pytest
import torch

from tests.experiments.lsq_baseline import LeastSquares
from tests.experiments.test_few_shot import NOVEL, PREDICTION
from vertiakd.experiments.navigation import NavigationSettings
from vertiakd.experiments.suite import SuiteSettings, render_suite, run_suite, software

pytestmark = pytest.mark.slow

SETTINGS = SuiteSettings(
    (NOVEL,),
    PREDICTION,
    NavigationSettings(trials=1),
    few_shot_seeds=1,
    few_shot_trajectories=(3,),
    few_shot_vehicles=1,
    navigation_vehicles=1,
)
PARTS = ("table1", "table2")


@pytest.fixture(scope="module")
def suite(tiny_library, tmp_path_factory):
    data, bundle = tiny_library
    out = tmp_path_factory.mktemp("eval_all")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        doc = run_suite(bundle, data, out, SETTINGS, PARTS, baselines={"lsq": LeastSquares})
    finally:
        torch.set_num_threads(threads)
    return out, doc


def test_every_part_lands_in_its_folder_and_in_one_report(suite):
    out, doc = suite
    assert list(doc["parts"]) == list(PARTS)
    report = (out / "report.md").read_text()
    assert "## Kinodynamic prediction accuracy" in report and "## Few-shot generalisation" in report
    assert doc["software"]["torch"] == torch.__version__
    assert json.loads((out / "results.json").read_text())["bundle"]["version"] == doc["bundle"]["version"]
    # Table II ran on Table I's collected data: no second collection of the novel vehicle.
    assert not (out / "table2" / "novel").exists()
    assert render_suite(doc, {p: (out / p / "report.md").read_text() for p in PARTS}) == report


def test_a_rerun_keeps_finished_parts(suite, tiny_library):
    out, doc = suite
    data, bundle = tiny_library
    before = LeastSquares.fits
    again = run_suite(bundle, data, out, SETTINGS, PARTS, baselines={"lsq": LeastSquares})
    assert LeastSquares.fits == before
    assert again["parts"] == doc["parts"]


def test_unknown_parts_and_settings_are_refused(tiny_library, tmp_path):
    data, bundle = tiny_library
    with pytest.raises(ValueError, match="unknown or no parts"):
        run_suite(bundle, data, tmp_path, SETTINGS, ("table9",))
    with pytest.raises(ValueError, match="few_shot_vehicles"):
        SuiteSettings((NOVEL,), PREDICTION, NavigationSettings(), few_shot_vehicles=2)


def test_table4_runs_on_the_platform_library_with_the_trailer_and_titles_its_section(tiny_library, tmp_path):
    data, bundle = tiny_library
    with pytest.raises(ValueError, match="table4, table5 need a library trained on a fleet of platforms"):
        run_suite(bundle, data, tmp_path, SETTINGS, ("table4", "table5"))
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        # The tiny library stands in for a platform library: what is checked is the wiring.
        doc = run_suite(bundle, data, tmp_path, SETTINGS, ("table4",), platform_bundle=bundle)
    finally:
        torch.set_num_threads(threads)
    assert list(doc["parts"]) == ["table4"]
    assert doc["platform_bundle"]["dir"] == str(bundle)
    (vehicle,) = json.loads((tmp_path / "table4" / "results.json").read_text())["vehicles"]
    assert (vehicle["platform"], vehicle["configuration"], list(vehicle["acceptance"])) == (
        "trailer",
        None,
        ["u"],
    )
    report = (tmp_path / "report.md").read_text()
    assert "## Prediction on a novel platform without a configuration (paper Table IV" in report
    assert "Platform `trailer`" in report and "Tables IV and V: platform library" in report
    # A part an earlier run finished in the folder stays in the report beside this run's, marked so.
    (tmp_path / "table1").mkdir()
    (tmp_path / "table1" / "report.md").write_text("# Table I of an earlier run\n\nits text\n")
    (tmp_path / "table1" / "suite.json").write_text('{"key": "old", "wall_s": 12.0, "finished": 0}')
    again = run_suite(bundle, data, tmp_path, SETTINGS, ("table4",), platform_bundle=bundle)
    assert list(again["parts"]) == ["table1", "table4"]
    assert [p["requested"] for p in again["parts"].values()] == [False, True]
    report = (tmp_path / "report.md").read_text()
    assert "| table1 | `table1/` | 12 | 1970-01-01 00:00 | an earlier one |" in report
    assert report.index("## Table I of an earlier run") < report.index("## Prediction on a novel platform")


def test_software_names_the_packages_behind_the_numbers():
    found = software()
    assert {"python", "torch", "numpy", "scipy", "mujoco"} <= found.keys()
