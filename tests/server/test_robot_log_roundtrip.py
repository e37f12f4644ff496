"""A real robot's recording through the whole service: a bag the test writes -> ``vertiakd log import``
-> a prior from the fleet server -> ``vertiakd log export --mcap`` read back, the numbers equal where
they must be."""

from __future__ import annotations

import base64
import json

import numpy as np
import pytest
from typer.testing import CliRunner

pytest.importorskip("rosbags", reason="the round trip needs the interop extra (rosbags, mcap)")
pytest.importorskip("mcap", reason="the round trip needs the interop extra (rosbags, mcap)")

from mcap.reader import make_reader

from tests.fleet_server_fixtures import post_prior
from tests.robot_bags import Recording, write_ros2_bag
from vertiakd.bundle import Bundle
from vertiakd.cli import app
from vertiakd.config import VehicleConfig
from vertiakd.logs import log_bytes, read_log
from vertiakd.prior import PriorEngine

CONFIG = "1.2,0.75,1.1"


def test_bag_to_log_to_prior_to_mcap(fleet, tmp_path):
    bag = write_ros2_bag(tmp_path / "robot-run", Recording(seconds=12.0), storage="mcap")
    log_file, mcap_file = tmp_path / "robot.npz", tmp_path / "robot.mcap"
    runner = CliRunner()
    imported = runner.invoke(app, ["log", "import", str(bag), "--config", CONFIG, "--out", str(log_file)])
    assert imported.exit_code == 0, imported.output
    log = read_log(log_file)

    with fleet.client() as client:
        response = post_prior(client, log_bytes(log), config=CONFIG)
    assert response.status_code == 201, response.text
    prior = response.json()
    engine = PriorEngine.from_bundle(Bundle.open(fleet.bundles[0]))
    local = engine.prior(log, VehicleConfig.parse(CONFIG))
    np.testing.assert_array_equal(prior["alpha_prior"], local.alpha_prior)
    assert prior["transitions"] == len(log) and prior["windows"] == local.windows > 0
    assert prior["conditional"] and prior["ood_score"] == local.ood_score

    exported = runner.invoke(app, ["log", "export", str(log_file), "--mcap", str(mcap_file)])
    assert exported.exit_code == 0, exported.output
    with mcap_file.open("rb") as fh:
        read = {}
        for _schema, channel, message in make_reader(fh).iter_messages():
            read.setdefault(channel.topic, []).append(json.loads(message.data))
    poses = np.array([[m["pose"]["position"][k] for k in "xyz"] for m in read["/vehicle/pose"]])
    np.testing.assert_array_equal(poses, log.pose[:, :3])
    np.testing.assert_array_equal([[m["steer"], m["speed"]] for m in read["/vehicle/command"]], log.u)
    s = log.meta.patch_size
    elevation = np.stack(
        [np.frombuffer(base64.b64decode(m["data"]), "<f4").reshape(s, s) for m in read["/terrain/elevation"]]
    )
    np.testing.assert_array_equal(elevation, log.elev_patch.astype(np.float32))
    rgb = np.stack(
        [
            np.frombuffer(base64.b64decode(m["data"]), np.uint8).reshape(s, s, 3)
            for m in read["/terrain/semantic"]
        ]
    )
    np.testing.assert_array_equal(rgb, log.rgb_patch)
