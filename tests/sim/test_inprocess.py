"""The in-process link: a simulated vehicle that ticks when its client waits for a state."""

import numpy as np
import pytest

from sim.inprocess import HELD_STEPS, InProcessLink
from sim.terrain import WorldSpec, generate
from vertiakd.config import DT, VehicleConfig, preset

pytest.importorskip("mujoco")

CONFIG = VehicleConfig.parse("1.0,0.75,1.0")
FORWARD = np.array([0.0, 0.6], dtype=np.float32)


@pytest.fixture(scope="module")
def world():
    return generate(WorldSpec.parse("0:flat"))


def drive(link: InProcessLink, steps: int) -> list:
    states = []
    for _ in range(steps):
        link.command(FORWARD, link.wait_for_vehicle().seq)
        states += link.states(timeout=0.5)
    return states


def test_one_step_per_wait_with_the_newest_command(world):
    link = InProcessLink.simulate(CONFIG, world, "inproc-1", preset("quick").patch)
    first = link.wait_for_vehicle()
    assert first.seq == 0 and first.t == 0 and first.braking
    assert link.states(timeout=0) == [first]  # the first state, returned once
    assert link.states(timeout=0) == []  # no wait, no tick
    states = drive(link, 10)
    assert [s.seq for s in states] == list(range(1, 11))
    assert [s.t for s in states] == pytest.approx([k * DT for k in range(1, 11)])
    assert all(np.array_equal(s.u, FORWARD) and not s.braking for s in states)
    assert states[-1].pose[0] > first.pose[0] + 0.3  # it drove forward
    assert link.local_map is not None and link.local_map.seq == 10
    assert states[-1].command_latency is not None and states[-1].command_latency >= 0
    # Without a newer command the last one is held for WATCHDOG_S, then the vehicle brakes.
    braking = [link.states(timeout=0.5)[0].braking for _ in range(HELD_STEPS + 2)]
    assert braking == [False] * (HELD_STEPS - 1) + [True] * 3
    assert not drive(link, 1)[0].braking


def test_resets_start_an_episode_and_runs_repeat_exactly(world):
    link = InProcessLink.simulate(CONFIG, world, "inproc-2", preset("quick").patch)
    link.states(timeout=0)  # the first state
    runs = []
    for _ in range(2):
        reply = link.reset((1.0, 2.0, 0.5))
        (start,) = link.states(timeout=0.5)
        assert reply.ok and start.episode == reply.episode and start.t == 0
        np.testing.assert_allclose(start.pose[[0, 1, 5]], [1.0, 2.0, 0.5], atol=0.05)
        runs.append(np.stack([s.pose for s in drive(link, 8)]))
    # The physics forgets what happened before a reset: the same commands drive the same path.
    np.testing.assert_array_equal(runs[0], runs[1])
    refused = link.reset((100.0, 0.0, 0.0))
    assert not refused.ok and "inside" in refused.reason
    assert link.states(timeout=0) == []  # a refused reset publishes nothing
