"""What the heterogeneity study's nearest-vehicle target measures (:func:`pairs`): pure arithmetic on
the study's matrices, so no simulation."""

import numpy as np

from vertiakd.config import VehicleConfig
from vertiakd.experiments.heterogeneity import StudyVehicle, pairs
from vertiakd.experiments.heterogeneity_report import _pairs_report

ROSTER = [
    StudyVehicle("veh-0", VehicleConfig.parse("0.5,0.75,1.2"), "training"),
    StudyVehicle("veh-1", VehicleConfig.parse("2.0,0.75,1.2"), "training"),
    StudyVehicle("veh-2", VehicleConfig.parse("0.5,0.9,1.2"), "novel"),
    StudyVehicle("veh-2-twin", VehicleConfig.parse("0.5005,0.9,1.2"), "twin", "veh-2"),
]
# [model][data]; the light pair (0, 2) parts little and is not resolved, the heavy one is.
RATIO = np.array(
    [
        [1.0, 2.0, 1.1, 9.0],
        [2.5, 1.0, 1.8, 9.0],
        [1.2, 1.9, 1.0, 9.0],
        [9.0, 9.0, 9.0, 1.0],
    ]
)
YAW = np.array(
    [
        [0.0, 0.30, 0.04, 0.5],
        [0.30, 0.0, 0.25, 0.5],
        [0.04, 0.25, 0.0, 0.5],
        [0.5, 0.5, 0.5, 0.0],
    ]
)


def summary():
    return pairs(ROSTER, {"1": RATIO, "16": RATIO}, {"yaw_rate": YAW})


def test_every_ordered_pair_without_twins_with_its_distance_and_the_entry_that_differs_most():
    rows = summary()["rows"]
    assert [(r["model"], r["data"]) for r in rows] == [
        ("veh-0", "veh-1"),
        ("veh-0", "veh-2"),
        ("veh-1", "veh-0"),
        ("veh-1", "veh-2"),
        ("veh-2", "veh-0"),
        ("veh-2", "veh-1"),
    ]
    by_pair = {(r["model"], r["data"]): r for r in rows}
    assert by_pair["veh-0", "veh-1"]["entry"] == "mass_scale"
    assert by_pair["veh-0", "veh-1"]["distance"] == 1.0  # the whole mass range, normalised
    assert by_pair["veh-2", "veh-0"]["entry"] == "tire_friction"
    assert by_pair["veh-2", "veh-0"]["distance"] == 0.5
    assert by_pair["veh-1", "veh-2"]["ratio"] == 1.8


def test_the_resolution_is_the_smallest_separation_from_which_every_pair_reaches_the_target():
    s = summary()
    assert s["resolved_from"] == 0.25  # the light pair (0.04 rad/s) stays below 1.3 both ways
    assert s["spearman"]["yaw_rate"] > 0.8
    assert [(b["pairs"], b["reaching_target"]) for b in s["bins"]] == [(2, 0.0), (4, 1.0)]
    assert s["bins"][0]["median_ratio"] == 1.15


def test_no_resolution_when_even_the_most_separated_pair_fails_and_the_report_says_so():
    flat = np.ones_like(RATIO)
    s = pairs(ROSTER, {"1": flat, "16": flat}, {"yaw_rate": YAW})
    assert s["resolved_from"] is None
    assert s["spearman"] == {"distance": None, "yaw_rate": None}
    text = "\n".join(_pairs_report(s, "16"))
    assert "Even the most separated pair stays below 1.3" in text
    assert "undefined (constant)" in text
    assert "| tire_friction | 2 |" in text


def test_pairs_whose_commands_never_agreed_are_listed_but_left_out_of_the_statistics():
    yaw = YAW.copy()
    yaw[0, 2] = yaw[2, 0] = np.nan
    s = pairs(ROSTER, {"1": RATIO, "16": RATIO}, {"yaw_rate": yaw})
    assert len(s["rows"]) == 6
    assert sum(b["pairs"] for b in s["bins"]) == 4
    assert s["resolved_from"] == 0.25
