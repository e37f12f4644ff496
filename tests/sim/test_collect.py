import numpy as np
import pytest
from typer.testing import CliRunner

from sim.collect import CollectJob, collect, job_seed, record, sample_fleet
from sim.env import VehicleSim
from sim.terrain import WorldSpec, generate
from sim.vehicle import SIMULATOR
from vertiakd.cli import app
from vertiakd.config import CONFIG_RANGES, MAX_SPEED_MPS, VehicleConfig, preset
from vertiakd.dataset import Dataset, content_sha256, read_manifest, write_manifest
from vertiakd.exploration import SinusoidalExploration, steer_home
from vertiakd.logs import read_log

PATCH = preset("quick").patch
VEHICLE = VehicleConfig.parse("1.0,0.75,1.2")


def test_exploration_follows_the_paper_ranges():
    rng = np.random.default_rng(0)
    for _ in range(200):
        s = SinusoidalExploration.sample(rng)
        assert 0.1 <= s.steer_hz <= 0.5 and 0.1 <= s.speed_hz <= 2.5
        assert 1 <= s.v_min <= 2 and 3 <= s.v_max <= 4
        speeds = [s.speed(t) for t in np.linspace(0, 20, 400)]
        assert min(speeds) >= s.v_min - 1e-9 and max(speeds) <= s.v_max + 1e-9
        u = s.command(3.3)
        assert -1 <= u[0] <= 1 and u[1] == pytest.approx(s.speed(3.3) / MAX_SPEED_MPS)


def test_edge_guard_turns_towards_the_centre():
    u = np.array([0.5, 0.6])
    assert steer_home(np.array([0, 0, 0, 0, 0, 0.0]), 12.8, 3.0, u) is u
    # Near the +x edge heading +y (yaw pi/2): the centre lies to the left, so steer positive.
    guarded = steer_home(np.array([11.0, 0, 0, 0, 0, np.pi / 2]), 12.8, 3.0, u)
    assert guarded[0] > 0 and guarded[1] == u[1]


def test_fleet_sampling_covers_the_ranges():
    fleet = sample_fleet(5, seed=3)
    arr = np.array([c.as_array() for c in fleet])
    for j, name in enumerate(("mass_scale", "tire_friction", "spring_scale")):
        lo, hi = CONFIG_RANGES[name]
        assert arr[:, j].min() >= lo and arr[:, j].max() <= hi
        # Latin hypercube: one vehicle in each fifth of every range.
        strata = np.floor((arr[:, j] - lo) / (hi - lo) * 5 - 1e-9).astype(int)
        assert sorted(strata) == [0, 1, 2, 3, 4]
    assert sample_fleet(5, seed=3) == fleet != sample_fleet(5, seed=4)


@pytest.mark.slow
def test_recording_is_valid_and_deterministic():
    world = generate(WorldSpec.parse("5:mid"))
    job = CollectJob(VEHICLE, "v", world.spec, minutes=0.25, seed=11, episode_seconds=8.0)
    logs = [record(VehicleSim(VEHICLE, world, PATCH), job, PATCH) for _ in range(2)]
    a, b = logs
    assert len(a) == 150
    for name, arr in a.arrays().items():
        np.testing.assert_array_equal(arr, getattr(b, name), err_msg=name)
    assert a.meta == b.meta
    assert len(a.meta.episode_end) >= 2  # 15 s of data in 8 s episodes
    assert set(a.meta.episode_end.values()) <= {
        "time_limit",
        "rollover",
        "stuck",
        "off_map",
        "collection_complete",
    }
    assert a.elev_patch.shape[1:] == (PATCH.size, PATCH.size)
    # Recorded speeds follow the commanded exploration speeds (1-4 m/s) once moving.
    assert 0.8 < float(np.median(a.x[:, 7])) < 4.2


@pytest.mark.slow
def test_fleet_collection_writes_a_loadable_dataset(tmp_path):
    vehicles = [("a", VEHICLE), ("b", VehicleConfig.parse("1.8,0.6,0.7"))]
    manifest = collect(
        vehicles, [WorldSpec.parse("2:low")], tmp_path, minutes=0.1, seed=1, workers=2, show_progress=False
    )
    assert [(e.vehicle_id, e.world_id) for e in manifest.logs] == [("a", "w2-low"), ("b", "w2-low")]
    ds = Dataset.load(tmp_path)
    assert [len(log) for log in ds.logs] == [60, 60]
    assert set(ds.maps) == {"w2-low"}
    assert ds.vehicle("b") == vehicles[1][1]
    assert manifest.simulator == SIMULATOR and all(log.meta.simulator == SIMULATOR for log in ds.logs)
    # The worker count does not change the data.
    again = collect(
        vehicles[:1],
        [WorldSpec.parse("2:low")],
        tmp_path / "one",
        minutes=0.1,
        seed=1,
        workers=1,
        show_progress=False,
    )
    assert again.logs[0].seed == job_seed(1, "a", "w2-low")
    np.testing.assert_array_equal(read_log(tmp_path / "one" / again.logs[0].file).x, ds.logs[0].x)


@pytest.mark.slow
def test_the_content_key_follows_the_data_not_the_collection_run(tmp_path):
    runs = [
        collect([("a", VEHICLE)], [WorldSpec.parse("2:low")], tmp_path / r, minutes=0.05, show_progress=False)
        for r in ("first", "second")
    ]
    # A collection run's wall time is in its manifest; make sure the two differ.
    slower = runs[1].logs[0].model_copy(update={"wall_s": runs[0].logs[0].wall_s + 1.0})
    write_manifest(tmp_path / "second", runs[1].model_copy(update={"logs": [slower]}))
    assert content_sha256(tmp_path / "first") == content_sha256(tmp_path / "second")
    log = tmp_path / "second" / read_manifest(tmp_path / "second").logs[0].file
    data = bytearray(log.read_bytes())
    data[-100] ^= 1  # same manifest, one bit of the log changed
    log.write_bytes(bytes(data))
    assert content_sha256(tmp_path / "first") != content_sha256(tmp_path / "second")


@pytest.mark.slow
def test_a_vehicle_outside_the_training_ranges_is_collected_with_a_warning(tmp_path):
    out = tmp_path / "novel"
    args = ["collect", "--vehicle", "3,0.7,1", "--id", "heavy", "--world", "1:low", "--minutes", "0.05"]
    result = CliRunner().invoke(app, [*args, "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert "outside the training ranges (mass_scale=3 outside [0.5, 2])" in " ".join(result.output.split())
    (log,) = Dataset.load(out).logs
    assert log.meta.vehicle_id == "heavy" and len(log) > 0


def test_a_vehicle_the_simulator_cannot_build_is_refused_before_anything_is_written(tmp_path):
    expected = r"vehicle x \[5, 0.7, 1\]: .*simulator supports: mass_scale=5 outside"
    with pytest.raises(ValueError, match=expected):
        collect([("x", VehicleConfig.parse("5,0.7,1"))], [WorldSpec.parse("1:low")], tmp_path / "d")
    assert not (tmp_path / "d").exists()


def test_a_last_episode_shorter_than_the_minimum_ends_the_recording():
    """Episodes of 10 steps leave one row of 21 for the last: kept, not dropped (dropping it left the same
    row to collect forever)."""
    import signal

    def too_long(*_):
        raise TimeoutError("record did not finish: the one-row last episode was dropped again and again")

    world = generate(WorldSpec.parse("1:flat"))
    job = CollectJob(VEHICLE, "v", world.spec, minutes=2.1 / 60, seed=3, episode_seconds=1.0)
    previous = signal.signal(signal.SIGALRM, too_long)
    signal.alarm(60)
    try:
        log = record(VehicleSim(VEHICLE, world, PATCH), job, PATCH)
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)
    assert len(log) == 21
    assert log.meta.episode_end == {"0": "time_limit", "1": "time_limit", "2": "collection_complete"}
    assert np.bincount(log.episode).tolist() == [10, 10, 1]
