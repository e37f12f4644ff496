"""A platform as the novel vehicle (issue 35, Tables IV and V): `eval prediction` and `eval navigation`
with `--novel-platform trailer` on the tiny library. The trailer is driven at the nominal configuration,
which no prior may see: only the unconditional path is scored, and the reports say so."""

import json
from dataclasses import replace

import matplotlib.pyplot as plt
import pytest
import torch
from typer.testing import CliRunner

from sim.collect import collect
from sim.study import NOMINAL
from sim.terrain import WorldSpec
from tests.experiments.test_one_step import SETTINGS as ONE_STEP_SETTINGS
from vertiakd.cli import app
from vertiakd.dataset import Dataset, DatasetError, log_filename
from vertiakd.experiments.common import NovelVehicle, novel_vehicle
from vertiakd.experiments.prediction import run_prediction
from vertiakd.logs import read_log, write_log

# The module's fixtures train or collect: out of the fast tier (make test-fast).
pytestmark = pytest.mark.slow

# Table I's tiny settings: 16-step windows, short episodes.
PREDICTION = replace(ONE_STEP_SETTINGS, workers=1)
NAVIGATION = ["--trials", "1", "--path", "straight", "--path-length", "4", "--nominal-speed", "0.5"]
NAVIGATION += ["--explore-s", "12", "--no-study", "--samples", "32", "--horizon", "10", "--threads", "1"]


def invoke(args: list[str]):
    threads = torch.get_num_threads()  # the command sets one thread; give the session its own back
    try:
        return CliRunner().invoke(app, ["eval", *args])
    finally:
        torch.set_num_threads(threads)


def test_a_dataset_names_the_platform_of_each_vehicle_whose_logs_name_one(tmp_path):
    worlds = [WorldSpec.parse("1:low"), WorldSpec.parse("2:low")]
    pairs = [("towing", NOMINAL), ("plain", NOMINAL)]
    collect(pairs, worlds, tmp_path, minutes=0.05, platforms={"towing": "trailer"}, show_progress=False)
    # The bundle's provenance records this (vertiakd.pipeline.train); the fleet's four-wheeler is not named.
    assert Dataset.load(tmp_path).platforms() == {"towing": "trailer"}
    # One vehicle's logs naming two platforms is refused, naming both.
    log_path = tmp_path / log_filename("towing", "w2-low")
    log = read_log(log_path)
    write_log(log_path, replace(log, meta=log.meta.model_copy(update={"extra": {"platform": "tracked"}})))
    with pytest.raises(DatasetError, match="'towing': its logs name platforms 'trailer' and 'tracked'"):
        Dataset.load(tmp_path).platforms()


def test_a_platform_is_a_vehicle_without_a_configuration():
    trailer = NovelVehicle.of_platform("trailer")
    assert (trailer.config, trailer.platform, trailer.modes, trailer.given_config) == (
        NOMINAL,
        "trailer",
        ("u",),
        None,
    )
    assert trailer.describe() == {
        "platform": "trailer",
        "configuration": None,
        "simulated_configuration": NOMINAL.label(),
    }
    plain = novel_vehicle(NOMINAL)
    assert plain.modes == ("c", "u") and plain.given_config == NOMINAL and plain.platform == "four-wheeler"
    with pytest.raises(ValueError, match="unknown platform 'hovercraft'"):
        NovelVehicle.of_platform("hovercraft")


@pytest.fixture(scope="module")
def prediction(tiny_library, tmp_path_factory):
    out = tmp_path_factory.mktemp("platform_prediction")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        trailer = NovelVehicle.of_platform("trailer")
        run_prediction(tiny_library[1], [trailer], out, PREDICTION, [WorldSpec.parse("1:low")])
    finally:
        torch.set_num_threads(threads)
    return out, json.loads((out / "results.json").read_text())


def test_prediction_scores_the_platform_on_the_unconditional_path_only(prediction):
    out, results = prediction
    (vehicle,) = results["vehicles"]
    assert (vehicle["platform"], vehicle["configuration"], vehicle["config"]) == ("trailer", None, None)
    assert vehicle["label"] == "trailer" and vehicle["nearest_training_vehicle"] == {}
    assert list(vehicle["acceptance"]) == ["u"]
    assert sorted(vehicle["priors"]) == ["minute/u", "trajectories/u"]
    for prior in vehicle["priors"].values():
        assert prior["conditional"] is False
    assert not any(key.startswith("vertiakd/c") for key in vehicle["models"])
    # The collected logs are the trailer's, and name it.
    logs = sorted((out / "novel" / "novel-0" / "logs").glob("*.npz"))
    assert logs and all(read_log(p).meta.extra["platform"] == "trailer" for p in logs)
    report = (out / "report.md").read_text()
    assert "Platform `trailer`" in report and "configuration is absent" in report
    assert "config given" not in report.split("## trailer")[1].split("Every model")[0]
    # One row of panels (4 in at 120 dpi): no empty row for the conditional space it lacks.
    assert plt.imread(out / "latent.png").shape[0] == 4 * 120


def test_navigation_drives_the_platform_with_the_unconditional_prior(tiny_library, tmp_path):
    args = ["navigation", "--bundle", str(tiny_library[1]), "--novel-platform", "trailer", *NAVIGATION]
    result = invoke([*args, "--out", str(tmp_path)])
    assert result.exit_code == 0, result.output
    (vehicle,) = json.loads((tmp_path / "results.json").read_text())["vehicles"]
    assert (vehicle["platform"], vehicle["configuration"]) == ("trailer", None)
    for world in vehicle["worlds"].values():
        assert world["prior"]["conditional"] is False
        assert {t["mode"] for t in world["trials"]} == {"adapted", "fixed"}
        # The client's exploration log, the prior's input, names the platform and no configuration.
        explored = read_log(tmp_path / world["exploration"]["log"]).meta
        assert (explored.platform, explored.vehicle_config) == ("trailer", None)
    report = " ".join((tmp_path / "report.md").read_text().split())
    assert "Platform `trailer`" in report and "configuration given" not in report
    assert "exploration there, without a configuration (the unconditional prior)" in report


def test_a_novel_vehicle_must_be_named(tiny_library, tmp_path):
    result = invoke(["prediction", "--bundle", str(tiny_library[1]), "--out", str(tmp_path)])
    assert result.exit_code != 0
    assert "name a novel vehicle" in " ".join(result.output.replace("│", " ").split())
