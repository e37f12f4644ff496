"""From streamed states to transitions and logs, and RLS from those transitions: which states pair up,
the state contract of each transition, episodes after gaps, and the coefficients learning (or not)."""

from __future__ import annotations

import numpy as np
import torch

from client.adapt import OnlineAdaptation, TransitionRecorder, state_input
from tests.client.test_dynamics import (
    PATCH,
    models,
    one_thread,  # noqa: F401  (autouse fixture)
    terrain_map,
)
from vertiakd.frames import relative_motion
from vertiakd.function_encoder import increment_targets, with_history
from vertiakd.logs import LogMeta, log_bytes, read_log
from vertiakd.patches import crop_patches
from vertiakd.recording import Transition
from vertiakd.rls import RLS
from vertiakd.wire import LocalMapMsg, StateMsg

VEHICLE = "adapt-1"


def state(seq: int, *, episode: int = 0, rolled_over: bool = False, u: float = 0.5) -> StateMsg:
    """The vehicle driving +x at about 2 m/s, speeding up and turning slowly, at step ``seq``."""
    t = 0.1 * seq
    pose = np.array([2.0 * t, 0.1 * t * t, 0.0, 0.02, -0.01, 0.05 * t])
    x = np.array([0, 0, 0, 0.02, -0.01, 0, 0.05 + 0.01 * seq, 2.0 + 0.05 * seq], np.float32)
    return StateMsg(
        VEHICLE, seq, t, 0.0, episode, rolled_over, False, None, pose, x, np.array([0.1, u], np.float32)
    )


def local_map(seq: int = 0) -> LocalMapMsg:
    grid = terrain_map()
    elevation = grid.data[0].numpy()
    rgb = np.moveaxis(grid.data[1:4].numpy(), 0, -1).astype(np.uint8)
    return LocalMapMsg(VEHICLE, seq, 0.0, grid.origin, grid.resolution, elevation, rgb)


def test_consecutive_states_make_transitions_of_the_state_contract() -> None:
    recorder, lm = TransitionRecorder(PATCH), local_map()
    assert recorder.push(state(1), lm) is None, "the first state ends no transition"
    transition = recorder.push(state(2, u=0.7), lm)
    assert isinstance(transition, Transition)
    before, after = state(1), state(2, u=0.7)
    np.testing.assert_allclose(transition.x_next, relative_motion(before.pose, after.pose), atol=1e-6)
    np.testing.assert_allclose(
        transition.u, [0.1, 0.7], rtol=1e-6
    )  # applied during the step: the later state's
    np.testing.assert_array_equal(transition.pose, before.pose)
    assert transition.t == before.t
    elev, rgb = crop_patches(lm.grid_map(), torch.tensor(before.pose[None]), PATCH.size, PATCH.resolution)
    np.testing.assert_allclose(transition.elev_patch, elev[0].numpy())
    assert transition.rgb_patch.dtype == np.uint8
    np.testing.assert_allclose(transition.rgb_patch, rgb[0].numpy(), atol=0.5)


def test_gaps_resets_rollovers_and_missing_maps_break_the_pairs() -> None:
    recorder, lm = TransitionRecorder(PATCH), local_map()
    pushed = [
        (state(1), lm),
        (state(2), lm),  # 1 -> 2
        (state(3), lm),  # 2 -> 3
        (state(5), lm),  # gap: 4 went missing
        (state(6), lm),  # 5 -> 6, a new log episode
        (state(7, episode=1), lm),  # the vehicle was reset
        (state(8, episode=1), None),  # 7 -> 8
        (state(9, episode=1), lm),  # no map at 8: no patch, no transition
        (state(10, episode=1, rolled_over=True), lm),  # ends rolled over
        (state(11, episode=1), lm),
    ]
    made = [recorder.push(s, m) is not None for s, m in pushed]
    assert made == [False, True, True, False, True, False, True, False, False, False]
    assert [tr.episode for tr in recorder.transitions] == [0, 0, 1, 2]
    assert recorder.episodes == 3
    log = recorder.log(LogMeta(world_id="w-test", patch_size=1, patch_resolution=1.0, vehicle_id=VEHICLE))
    assert (
        len(log) == 4 and log.meta.patch_size == PATCH.size and log.meta.patch_resolution == PATCH.resolution
    )
    again = read_log(log_bytes(log))  # a valid file of the log format
    np.testing.assert_array_equal(again.episode, [0, 0, 1, 2])
    np.testing.assert_allclose(again.elev_patch, log.elev_patch)


def test_rls_learns_from_the_stream_only_when_enabled() -> None:
    basis, terrain = models()
    recorder, lm = TransitionRecorder(PATCH), local_map()
    transitions = [tr for s in range(1, 32) if (tr := recorder.push(state(s, u=0.3 + 0.02 * s), lm))]
    prior = np.linspace(-0.5, 0.5, basis.n_basis)
    learning = OnlineAdaptation(basis, terrain, RLS(prior, lam=1e-3, buffer=10, outlier_chi2=float("inf")))
    fixed = OnlineAdaptation(basis, terrain, RLS(prior, lam=1e-3, buffer=10), enabled=False)
    updates = [learning.observe(tr) for tr in transitions]
    assert not any(fixed.observe(tr) for tr in transitions)
    assert updates.count(True) == len(transitions) // 10 and updates[9] and not updates[8]
    np.testing.assert_array_equal(fixed.alpha, prior)
    assert not np.allclose(learning.alpha, prior)
    assert learning.covariance.trace() < fixed.covariance.trace()
    # Scored before learning from it: the error falls once alpha fits the (repetitive) stream.
    assert np.mean(learning.errors[-10:]) < np.mean(fixed.errors[-10:])
    # The same rows RLS saw: basis outputs on the recorded patch and the state input with the rates of
    # the transitions before it (the first repeats its own), targets of the state contract.
    for i in (0, 5):
        tr = transitions[i]
        x = with_history(
            torch.from_numpy(np.stack([r.x for r in transitions[: i + 1]])),
            torch.zeros(i + 1, dtype=torch.long),
            basis.history,
        )[-1:]
        with torch.no_grad():
            feats = terrain.embed_raw(tr.elev_patch[None], tr.rgb_patch[None])
            G = basis(x, torch.from_numpy(tr.u)[None], feats.elev, feats.sem)
        y = increment_targets(x, torch.from_numpy(tr.x_next)[None])
        error = float((G[0] @ torch.from_numpy(prior).float() - y[0])[:3].norm())
        assert abs(fixed.errors[i] - error) < 1e-5
    summary = learning.summary()
    assert summary["updates"] == 3 and summary["enabled"] and len(summary["alpha"]) == basis.n_basis


def test_state_input_takes_its_history_from_the_states_just_before() -> None:
    states = [state(1), state(2), state(3)]
    x_in = state_input(states, 2)
    changes = [states[2].x[6:] - states[1].x[6:], states[1].x[6:] - states[0].x[6:]]
    np.testing.assert_allclose(x_in, np.concatenate([states[2].x, *changes]), atol=1e-7)
    assert np.abs(changes[0]).min() > 0
    np.testing.assert_array_equal(state_input(states, 0), states[2].x)
    # A gap in seq or a reset ends the history: the rates are taken as constant before it.
    for broken in ([state(1), state(3)], [state(1), state(2, episode=1)]):
        np.testing.assert_array_equal(state_input(broken, 1), np.concatenate([broken[-1].x, np.zeros(2)]))
