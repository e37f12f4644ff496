"""``vertiakd log export --mcap``: what the MCAP reader reads back is the log, in Foxglove's schemas."""

from __future__ import annotations

import base64
import json

import numpy as np
import pytest

pytest.importorskip("mcap", reason="MCAP export needs the interop extra (mcap)")

from mcap.reader import make_reader

from tests.robot_bags import Recording, write_ros1_bag
from vertiakd.config import VehicleConfig, preset
from vertiakd.foxglove import (
    NEXT_NAMES,
    STATE_NAMES,
    DrivePlan,
    PlanFormatError,
    export_mcap,
    timeline_s,
)
from vertiakd.frames import quat_to_rpy
from vertiakd.logs import write_log
from vertiakd.robot_logs import import_bag


@pytest.fixture(scope="module")
def log(tmp_path_factory):
    """A two-episode log (an odometry gap in the recording)."""
    root = tmp_path_factory.mktemp("bag")
    bag = write_ros1_bag(root / "run.bag", Recording(gap=(3.0, 4.2)))
    return import_bag(bag, VehicleConfig.parse("1,0.8,1"), preset("quick").patch).log


def read_back(path):
    """topic -> [(log time ns, schema name, message)] in file order."""
    out: dict[str, list] = {}
    with path.open("rb") as fh:
        for schema, channel, message in make_reader(fh).iter_messages(log_time_order=False):
            assert channel.message_encoding == "json" and schema.encoding == "jsonschema"
            assert json.loads(schema.data)["title"] == schema.name
            out.setdefault(channel.topic, []).append(
                (message.log_time, schema.name, json.loads(message.data))
            )
    return out


def test_every_row_reads_back_as_it_is_in_the_log(log, tmp_path):
    exported = export_mcap(log, tmp_path / "run.mcap")
    topics = read_back(tmp_path / "run.mcap")
    n = len(log)
    assert (
        {t: len(m) for t, m in topics.items()}
        == exported.messages
        == {
            "/path/executed": 1,
            "/vehicle/pose": n,
            "/tf": n,
            "/vehicle/command": n,
            "/vehicle/state": n,
            "/terrain/elevation": n,
            "/terrain/semantic": n,
        }
    )
    schemas = {t: m[0][1] for t, m in topics.items()}
    assert schemas["/vehicle/pose"] == "foxglove.PoseInFrame" and schemas["/tf"] == "foxglove.FrameTransform"
    assert schemas["/terrain/elevation"] == "foxglove.RawImage" == schemas["/terrain/semantic"]
    assert schemas["/path/executed"] == "foxglove.PosesInFrame"

    poses = topics["/vehicle/pose"]
    position = np.array([[p["pose"]["position"][k] for k in "xyz"] for _, _, p in poses])
    np.testing.assert_array_equal(position, log.pose[:, :3])  # JSON keeps a float64 exactly
    q = np.array([[p["pose"]["orientation"][k] for k in "wxyz"] for _, _, p in poses])
    np.testing.assert_allclose(quat_to_rpy(q), log.pose[:, 3:], atol=1e-12)
    commands = np.array([[c["steer"], c["speed"]] for _, _, c in topics["/vehicle/command"]])
    np.testing.assert_array_equal(commands, log.u)
    states = topics["/vehicle/state"]
    np.testing.assert_array_equal([[s[k] for k in STATE_NAMES] for _, _, s in states], log.x)
    np.testing.assert_array_equal([[s[k] for k in NEXT_NAMES] for _, _, s in states], log.x_next)
    assert [s["episode"] for _, _, s in states] == log.episode.tolist()

    s = log.meta.patch_size
    for (_, _, image), patch in zip(topics["/terrain/elevation"], log.elev_patch, strict=True):
        assert (image["width"], image["height"], image["encoding"], image["step"]) == (s, s, "32FC1", 4 * s)
        pixels = np.frombuffer(base64.b64decode(image["data"]), "<f4").reshape(s, s)
        np.testing.assert_array_equal(pixels, patch.astype(np.float32))
    for (_, _, image), patch in zip(topics["/terrain/semantic"], log.rgb_patch, strict=True):
        assert (image["encoding"], image["step"]) == ("rgb8", 3 * s)
        np.testing.assert_array_equal(
            np.frombuffer(base64.b64decode(image["data"]), np.uint8).reshape(s, s, 3), patch
        )
    executed = topics["/path/executed"][0][2]["poses"]
    np.testing.assert_array_equal(
        [[p["position"]["x"], p["position"]["y"]] for p in executed], log.pose[:, :2]
    )


def test_episodes_follow_one_another_on_one_timeline(log, tmp_path):
    export_mcap(log, tmp_path / "run.mcap")
    times = np.array([t for t, _, _ in read_back(tmp_path / "run.mcap")["/vehicle/pose"]])
    np.testing.assert_array_equal(times, np.round(timeline_s(log) * 1e9).astype(np.int64))
    steps = np.diff(times) / 1e9
    np.testing.assert_allclose(steps, log.meta.dt, atol=1e-6)  # the second episode one step after the first
    assert len(set(log.episode.tolist())) == 2


def test_a_drives_plan_adds_its_reference_and_planned_rollouts(log, tmp_path):
    last = log.episode == log.episode[-1]
    t = log.t[last]
    planned_t = np.array([t[0], t[3], t[3] + 0.01, t[-1] + 5.0])  # the last lies past the log: left out
    planned_xy = np.random.default_rng(0).normal(size=(4, 6, 2)).astype(np.float32)
    plan = DrivePlan(np.array([[0.0, 0.0], [4.0, 2.0]]), planned_t, planned_xy)
    exported = export_mcap(log, tmp_path / "run.mcap", plan)
    topics = read_back(tmp_path / "run.mcap")
    assert exported.messages["/path/reference"] == 1 and exported.messages["/mppi/planned"] == 3
    reference = [[p["position"]["x"], p["position"]["y"]] for p in topics["/path/reference"][0][2]["poses"]]
    assert reference == [[0.0, 0.0], [4.0, 2.0]]
    first_row = int(np.flatnonzero(last)[0])
    row_ns = np.round(timeline_s(log) * 1e9).astype(np.int64)
    planned = topics["/mppi/planned"]
    assert [ns for ns, _, _ in planned] == [row_ns[first_row], row_ns[first_row + 3], row_ns[first_row + 3]]
    for (_, _, message), xy in zip(planned, planned_xy[:3], strict=True):
        np.testing.assert_array_equal(
            [[p["position"]["x"], p["position"]["y"]] for p in message["poses"]], xy
        )


def test_drive_plan_files_are_checked(tmp_path):
    good = DrivePlan(np.array([[0.0, 0.0], [1.0, 0.0]]), np.zeros(1), np.zeros((1, 5, 2), np.float32))
    loaded = DrivePlan.load(good.save(tmp_path / "plan.npz"))
    np.testing.assert_array_equal(loaded.planned_xy, good.planned_xy)
    with pytest.raises(PlanFormatError, match="planned_t .* and planned_xy .* disagree"):
        DrivePlan(good.reference, np.zeros(2), good.planned_xy)
    with pytest.raises(PlanFormatError, match="reference: must be"):
        DrivePlan(np.zeros((1, 2)), good.planned_t, good.planned_xy)
    with pytest.raises(PlanFormatError, match="planned_xy: must be finite"):
        DrivePlan(good.reference, good.planned_t, np.full((1, 5, 2), np.nan))
    np.savez(tmp_path / "partial.npz", reference=good.reference)
    with pytest.raises(PlanFormatError, match=r"missing \['planned_t', 'planned_xy'\]"):
        DrivePlan.load(tmp_path / "partial.npz")
    np.savez(
        tmp_path / "pickled.npz",
        reference=np.array([object()]),
        planned_t=good.planned_t,
        planned_xy=good.planned_xy,
    )
    with pytest.raises(PlanFormatError, match="not a drive plan file"):
        DrivePlan.load(tmp_path / "pickled.npz")


def test_a_failed_export_leaves_no_file(log, tmp_path, monkeypatch):
    from vertiakd import foxglove

    def broken(*_args):
        yield "/vehicle/pose", 0, {"timestamp": {"sec": 0, "nsec": 0}}
        raise RuntimeError("disk full")

    monkeypatch.setattr(foxglove, "messages", broken)
    with pytest.raises(RuntimeError, match="disk full"):
        export_mcap(log, tmp_path / "run.mcap")
    assert list(tmp_path.iterdir()) == []


def test_the_cli_exports_and_finds_a_drives_plan_beside_its_log(log, tmp_path):
    from typer.testing import CliRunner

    from vertiakd.cli import app

    write_log(tmp_path / "run.npz", log)
    t = log.t[log.episode == log.episode[-1]]
    DrivePlan(
        np.array([[0.0, 0.0], [1.0, 0.0]]), t[:2].astype(np.float64), np.zeros((2, 4, 2), np.float32)
    ).save(tmp_path / "plan.npz")
    result = CliRunner().invoke(
        app, ["log", "export", str(tmp_path / "run.npz"), "--mcap", str(tmp_path / "run.mcap")]
    )
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout.strip().splitlines()[-1])
    assert summary["messages"]["/mppi/planned"] == 2 and summary["messages"]["/vehicle/pose"] == len(log)
    (tmp_path / "bad.npz").write_bytes(b"not a log")
    refused = CliRunner().invoke(
        app, ["log", "export", str(tmp_path / "bad.npz"), "--mcap", str(tmp_path / "x.mcap")]
    )
    assert refused.exit_code == 2 and not (tmp_path / "x.mcap").exists()
