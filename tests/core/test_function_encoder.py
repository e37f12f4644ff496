import dataclasses
import math
from collections.abc import Sequence

import numpy as np
import pytest
import torch

from vertiakd.config import DT, MAX_SPEED_MPS, MAX_STEER_RAD, preset
from vertiakd.fe_training import (
    TrajectorySegments,
    fit_coefficients,
    prediction_errors,
    refine_coefficients,
    train_function_encoder,
)
from vertiakd.frames import compose
from vertiakd.function_encoder import (
    TerrainConditionedBasis,
    advance,
    alpha_prior,
    combine,
    increment_targets,
    initial_state,
    next_state,
    predict,
    ridge_coefficients,
    rollout,
    with_history,
)
from vertiakd.integrators import rk4_step

SHAPE = (3, 2, 2)  # (C, H, W) of the synthetic terrain features


@pytest.fixture
def one_thread():
    """Tiny ops gain nothing from threads, and on a busy 2-core machine OpenMP barriers made the
    training test 20x slower with 2 threads than with 1."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _inputs(n: int, dtype: torch.dtype = torch.float64, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    x = torch.zeros(n, 8, dtype=dtype)
    x[:, 3:5] = 0.2 * torch.randn(n, 2, generator=g, dtype=dtype)
    x[:, 6] = 0.5 * torch.randn(n, generator=g, dtype=dtype)
    x[:, 7] = 2 + torch.rand(n, generator=g, dtype=dtype)
    u = 2 * torch.rand(n, 2, generator=g, dtype=dtype) - 1
    elev = torch.randn(n, *SHAPE, generator=g, dtype=dtype)
    sem = torch.randn(n, *SHAPE, generator=g, dtype=dtype)
    return x, u, elev, sem


def _with_rates(x: torch.Tensor, history: int, seed: int) -> torch.Tensor:
    """x (n, 8) with random earlier [yaw rate, speed] appended: state inputs (n, 8 + 2 * history)."""
    g = torch.Generator().manual_seed(seed)
    past = x[:, 6:8].repeat(1, history) + 0.3 * torch.randn(len(x), 2 * history, generator=g, dtype=x.dtype)
    return torch.cat([x, past], 1)


def _basis(seed: int = 0, history: int = 0) -> TerrainConditionedBasis:
    """A float64 basis with non-trivial normalisation so the reference checks every buffer."""
    torch.manual_seed(seed)
    basis = TerrainConditionedBasis(SHAPE, n_basis=4, hidden=10, feature_dim=6, history=history).double()
    x, _, elev, sem = _inputs(64, seed=seed + 1)
    x = _with_rates(x, history, seed + 2)
    x_next = initial_state(x) + torch.tensor([0.3, 0.02, 0.01, 0.01, -0.02, 0.05], dtype=torch.float64)
    x_next = x_next + 0.05 * torch.randn_like(x_next)
    basis.fit_normalization(x, x_next, 2 * elev + 1, sem - 0.5)
    return basis


def _reference_features(basis: TerrainConditionedBasis, x, u, elev, sem) -> torch.Tensor:
    """Shared features written out with the module's weights, without its folding of the normalisation."""
    hx = torch.tanh(basis.state_enc((x - basis.x_mean) / basis.x_std))
    hu = torch.tanh(basis.control_enc(u))
    q_in = torch.cat([hx, hu], -1)
    d = basis.feature_dim
    outs = []
    for feats, mean, std, kv, pos, query in (
        (elev, basis.elev_mean, basis.elev_std, basis.elev_kv, basis.elev_pos, basis.elev_query),
        (sem, basis.sem_mean, basis.sem_std, basis.sem_kv, basis.sem_pos, basis.sem_query),
    ):
        tokens = (feats.flatten(2).transpose(1, 2) - mean) / std
        k, v = kv(tokens)[..., :d] + pos, kv(tokens)[..., d:]
        logits = torch.einsum("nd,ntd->nt", query(q_in), k) / math.sqrt(d)
        outs.append(torch.einsum("nt,ntd->nd", torch.softmax(logits, -1), v))
    return torch.cat([hx, hu, torch.tanh(basis.fuse(torch.cat(outs, -1)))], -1)


def _reference_basis(basis: TerrainConditionedBasis, x: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
    """Each basis function on its own (a loop over the basis index) with the same weights."""
    half = basis.hidden // 2
    s0 = initial_state(x)
    columns = []
    for i in range(basis.n_basis):

        def rates(s: torch.Tensor, i: int = i) -> torch.Tensor:
            s_in = (s[:, 3:6] - basis.ode_mean) / basis.ode_std
            z = torch.tanh(h @ basis.w_in_h[i] + s_in @ basis.w_in_s[i] + basis.b_in[i])
            z = torch.tanh(z @ basis.w_head[i] + basis.b_head[i])
            m = z[:, :half] @ basis.w_motion[i] + basis.b_motion[i]
            a = z[:, half:] @ basis.w_attitude[i] + basis.b_attitude[i]
            return torch.cat([m[:, :3], a, m[:, 3:]], -1) * basis.rate_scale

        columns.append(rk4_step(rates, s0, DT) - s0)
    return torch.stack(columns, -1)


def test_batched_basis_equals_a_per_basis_reference():
    basis = _basis()
    x, u, elev, sem = _inputs(32, seed=7)
    with torch.no_grad():
        G = basis(x, u, elev, sem)
        h = _reference_features(basis, x, u, elev, sem)
        # The raw-channel attention equals attention over the projected keys and values.
        torch.testing.assert_close(basis.features(x, u, elev, sem), h, atol=1e-10, rtol=0)
        G_ref = _reference_basis(basis, x, h)
    assert G.shape == (32, 6, 4)
    torch.testing.assert_close(G, G_ref, atol=1e-6, rtol=0)
    assert G.abs().min() > 0  # every output is exercised, the comparison is not trivially 0 == 0


def test_basis_outputs_depend_on_where_the_terrain_is():
    basis = _basis()
    x, u, elev, sem = _inputs(16, seed=3)
    with torch.no_grad():
        G = basis(x, u, elev, sem)
        assert (basis(x, u, elev.flip(-1), sem) - G).abs().max() > 1e-6  # where terrain is, matters
        assert (basis(x, u, elev, sem + 1) - G).abs().max() > 1e-6


def test_shapes_are_refused_with_clear_messages():
    basis = _basis()
    x, u, elev, sem = _inputs(5)
    with pytest.raises(ValueError, match=r"x must have shape \(\*, 8\)"):
        basis(x[:, :6], u, elev, sem)
    with pytest.raises(ValueError, match=r"u must have shape \(5, 2\)"):
        basis(x, u[:4], elev, sem)
    with pytest.raises(ValueError, match=r"elevation features must have shape \(5, 3, 2, 2\)"):
        basis(x, u, elev[:, :2], sem)
    with pytest.raises(ValueError, match="semantic features"):
        basis(x, u, elev, sem[:3])
    G = basis(x, u, elev, sem)
    with pytest.raises(ValueError, match=r"alpha must be \(4,\) or \(5, 4\)"):
        combine(G, torch.ones(3))
    with pytest.raises(ValueError, match="unknown integrator"):
        TerrainConditionedBasis(SHAPE, integrator="rk45")


def test_ridge_least_squares_recovers_known_coefficients_and_matches_the_closed_form():
    g = torch.Generator().manual_seed(0)
    G = torch.randn(3, 40 * 6, 8, generator=g, dtype=torch.float64)
    alpha = torch.randn(3, 8, generator=g, dtype=torch.float64)
    y = (G @ alpha.unsqueeze(-1)).squeeze(-1)
    torch.testing.assert_close(ridge_coefficients(G, y, 1e-12), alpha, atol=1e-6, rtol=0)
    noisy = y + 0.3 * torch.randn(y.shape, generator=g, dtype=torch.float64)
    lam = 2.5
    closed = [
        np.linalg.inv(a.T @ a + lam * np.eye(8)) @ a.T @ b
        for a, b in zip(G.numpy(), noisy.numpy(), strict=True)
    ]
    torch.testing.assert_close(ridge_coefficients(G, noisy, lam), torch.from_numpy(np.stack(closed)))
    # float32 inputs are solved in float64 and returned in float32
    assert ridge_coefficients(G.float(), y.float(), 1e-3).dtype == torch.float32


def test_ridge_centred_on_a_prior_matches_the_closed_form_and_its_limits():
    g = torch.Generator().manual_seed(1)
    G = torch.randn(30 * 6, 8, generator=g, dtype=torch.float64)
    y = torch.randn(30 * 6, generator=g, dtype=torch.float64)
    centre = torch.randn(8, generator=g, dtype=torch.float64)
    lam = 4.0
    a, b, c = G.numpy(), y.numpy(), centre.numpy()
    closed = np.linalg.solve(a.T @ a + lam * np.eye(8), a.T @ b + lam * c)
    torch.testing.assert_close(ridge_coefficients(G, y, lam, centre), torch.from_numpy(closed))
    # A huge ridge returns the centre; a zero centre is the plain Eqn. 2.
    torch.testing.assert_close(ridge_coefficients(G, y, 1e12, centre), centre, atol=1e-6, rtol=0)
    torch.testing.assert_close(
        ridge_coefficients(G, y, lam, torch.zeros(8, dtype=torch.float64)), ridge_coefficients(G, y, lam)
    )
    with pytest.raises(ValueError, match=r"centre must have shape \(8,\)"):
        ridge_coefficients(G, y, lam, torch.zeros(7, dtype=torch.float64))


def test_ridge_refuses_bad_shapes_and_singular_systems():
    G = torch.randn(12, 4, dtype=torch.float64)
    with pytest.raises(ValueError, match=r"y must have shape \(12,\)"):
        ridge_coefficients(G, torch.zeros(11, dtype=torch.float64), 1e-3)
    with pytest.raises(ValueError, match="rank-deficient"):
        ridge_coefficients(torch.zeros(12, 4, dtype=torch.float64), torch.zeros(12, dtype=torch.float64), 0.0)


def test_ridge_is_differentiable():
    G = torch.randn(18, 3, dtype=torch.float64, requires_grad=True)
    y = torch.randn(18, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda a, b: ridge_coefficients(a, b, 0.1), (G, y))


def test_alpha_prior_is_the_renormalised_weighted_sum():
    alphas = torch.tensor([[1.0, 0.0], [0.0, 1.0], [2.0, 2.0]])
    weights = np.array([0.5, 0.3, 0.1])  # retained set of a 0.9 rule: sums to 0.9
    expected = (0.5 * alphas[0] + 0.3 * alphas[1] + 0.1 * alphas[2]) / 0.9
    torch.testing.assert_close(alpha_prior(weights, alphas), expected)
    with pytest.raises(ValueError, match=r"weights \(k,\) and alphas \(k, K_b\)"):
        alpha_prior(weights[:2], alphas)
    with pytest.raises(ValueError, match="non-negative"):
        alpha_prior(np.array([0.5, -0.1, 0.2]), alphas)


def test_predict_keeps_roll_pitch_absolute_and_accepts_shared_or_per_sample_alpha():
    basis = _basis()
    x, u, elev, sem = _inputs(6)
    alpha = torch.randn(4, dtype=torch.float64)
    with torch.no_grad():
        shared = predict(basis, alpha, x, u, (elev, sem))
        per_sample = predict(basis, alpha.expand(6, 4), x, u, (elev, sem))
        still = predict(basis, torch.zeros(4, dtype=torch.float64), x, u, (elev, sem))
        G = basis(x, u, elev, sem)
    torch.testing.assert_close(shared, per_sample)
    torch.testing.assert_close(still, initial_state(x))  # alpha = 0: no motion, attitude unchanged
    torch.testing.assert_close(increment_targets(x, shared), G @ alpha)


def test_rollout_recrops_terrain_at_the_predicted_poses():
    basis = _basis()
    x, u, _, _ = _inputs(4)
    seen: list[torch.Tensor] = []

    def terrain_fn(poses: torch.Tensor):
        seen.append(poses.clone())
        return _terrain_at(poses)

    pose0 = torch.tensor([[1.0, 2.0, 0.0, 0.0, 0.0, 0.3]], dtype=torch.float64).repeat(4, 1)
    u_seq = u.unsqueeze(1).repeat(1, 5, 1)
    alpha = torch.tensor([1.0, 0.5, -0.5, 1.0], dtype=torch.float64)
    with torch.no_grad():
        out = rollout(basis, alpha, x, pose0, u_seq, terrain_fn)
    assert out.x_next.shape == (4, 5, 6) and out.poses.shape == (4, 6, 6)
    assert len(seen) == 5
    for t in range(5):
        torch.testing.assert_close(seen[t], out.poses[:, t])
        torch.testing.assert_close(out.poses[:, t + 1], compose(out.poses[:, t], out.x_next[:, t]))
    # The second step starts from the state formed from the first prediction.
    with torch.no_grad():
        x1 = next_state(out.x_next[:, 0])
        second = predict(basis, alpha, x1, u_seq[:, 1], _terrain_at(out.poses[:, 1]))
    torch.testing.assert_close(out.x_next[:, 1], second)
    torch.testing.assert_close(x1[:, 7], out.x_next[:, 0, 0] / DT)


def test_with_history_carries_the_previous_rates_within_each_episode():
    x = torch.zeros(6, 8, dtype=torch.float64)
    x[:, 6] = torch.arange(6) * 0.1  # yaw rate
    x[:, 7] = torch.arange(6) + 1.0  # speed
    episode = torch.tensor([0, 0, 0, 1, 1, 1])
    torch.testing.assert_close(with_history(x, episode, 0), x)
    out = with_history(x, episode, 2)
    assert out.shape == (6, 12)
    torch.testing.assert_close(out[:, :8], x)
    # [v_t - v_{t-1}, v_{t-1} - v_{t-2}]: speed rises by 1 m/s a step; no change before an episode starts
    changes = torch.tensor([[0, 0], [1, 0], [1, 1], [0, 0], [1, 0], [1, 1]], dtype=torch.float64)
    torch.testing.assert_close(out[:, [9, 11]], changes)
    torch.testing.assert_close(out[:, [8, 10]], changes * 0.1)
    with pytest.raises(ValueError, match="history must be >= 0"):
        with_history(x, episode, -1)
    with pytest.raises(ValueError, match=r"episode must have shape \(6,\)"):
        with_history(x, episode[:5], 1)


def test_rollout_with_history_steps_from_the_states_it_left():
    """A basis reading two earlier steps: its history enters the prediction, and each rollout step
    shifts it by one, the change of the rates over the step just predicted first (checked against
    hand stepping)."""
    basis = _basis(history=2)
    assert basis.state_dim == 12 and basis.spec["history"] == 2
    x, u, elev, sem = _inputs(4)
    x = _with_rates(x, 2, seed=3)
    with torch.no_grad():
        moved = basis(torch.cat([x[:, :8], x[:, 8:] + 0.5], 1), u, elev, sem)
        assert not torch.allclose(moved, basis(x, u, elev, sem)), "the history must reach the basis"
    with pytest.raises(ValueError, match=r"x must have shape \(\*, 12\)"):
        basis(x[:, :10], u, elev, sem)
    pose0 = torch.tensor([[1.0, 2.0, 0.0, 0.0, 0.0, 0.3]], dtype=torch.float64).repeat(4, 1)
    u_seq = u.unsqueeze(1).repeat(1, 3, 1)
    alpha = torch.tensor([1.0, 0.5, -0.5, 1.0], dtype=torch.float64)
    with torch.no_grad():
        out = rollout(basis, alpha, x, pose0, u_seq, _terrain_at)
        state = x
        for t in range(3):
            step = predict(basis, alpha, state, u_seq[:, t], _terrain_at(out.poses[:, t]))
            torch.testing.assert_close(out.x_next[:, t], step)
            following = advance(state, step)
            torch.testing.assert_close(following[:, :8], next_state(step))
            change = next_state(step)[:, 6:8] - state[:, 6:8]
            torch.testing.assert_close(following[:, 8:], torch.cat([change, state[:, 8:10]], 1))
            state = following


# --- Synthetic kinematic car: two parameter settings stand in for two descriptors --------------------


def _terrain_at(poses: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Features of a smooth synthetic world, a function of the planar pose (N, 6) -> 2 x (N, *SHAPE)."""
    x, y, yaw = poses[:, 0, None, None, None], poses[:, 1, None, None, None], poses[:, 5, None, None, None]
    c = torch.arange(SHAPE[0], dtype=poses.dtype)[:, None, None]
    i = torch.arange(SHAPE[1], dtype=poses.dtype)[:, None]
    j = torch.arange(SHAPE[2], dtype=poses.dtype)
    elev = torch.sin(0.3 * x + c + 0.5 * i * torch.cos(yaw)) * torch.cos(0.2 * y + j)
    sem = torch.cos(0.25 * x - c) * torch.sin(0.15 * y + 0.3 * j + i)
    return elev.float(), sem.float()


def _car_segments(speed_gain: float, steer_gain: float, m: int, t: int, seed: int) -> TrajectorySegments:
    """Kinematic bicycle (wheelbase 0.5 m) on a world whose roll and pitch follow the map."""
    rng = np.random.default_rng(seed)
    xs, us, xn, ps = [], [], [], []
    for _ in range(m):
        pose = np.array([*rng.uniform(-5, 5, 2), 0.0, 0.0, 0.0, rng.uniform(-math.pi, math.pi)])
        w_s, w_v, phase = rng.uniform(0.5, 2.0), rng.uniform(0.5, 3.0), rng.uniform(0, 2 * math.pi)
        v_prev, yaw_rate_prev = 0.0, 0.0
        for k in range(t):
            u = np.array([math.sin(w_s * k * DT + phase), 0.5 + 0.3 * math.sin(w_v * k * DT)])
            v = speed_gain * MAX_SPEED_MPS * u[1]
            yaw_rate = v * math.tan(steer_gain * MAX_STEER_RAD * u[0]) / 0.5
            dyaw = yaw_rate * DT
            step = np.array([v * DT * math.cos(dyaw / 2), v * DT * math.sin(dyaw / 2), 0.0, 0.0, 0.0, dyaw])
            roll, pitch = 0.1 * math.sin(0.3 * pose[0]), 0.1 * math.cos(0.2 * pose[1])
            pose = np.array([*pose[:3], roll, pitch, pose[5]])
            nxt = compose(pose, step)
            nxt[3], nxt[4] = 0.1 * math.sin(0.3 * nxt[0]), 0.1 * math.cos(0.2 * nxt[1])
            xs.append([0, 0, 0, roll, pitch, 0, yaw_rate_prev, v_prev])
            us.append(u)
            xn.append([*step[:3], nxt[3], nxt[4], dyaw])
            ps.append(pose)
            pose, v_prev, yaw_rate_prev = nxt, v, yaw_rate
    f = lambda a: torch.tensor(np.array(a), dtype=torch.float32).reshape(m, t, -1)  # noqa: E731
    poses = f(ps)
    elev, sem = _terrain_at(poses.reshape(-1, 6))
    history = preset("quick").function_encoder.history  # each segment is one episode
    x = with_history(f(xs).reshape(-1, 8), torch.arange(m).repeat_interleave(t), history).reshape(m, t, -1)
    return TrajectorySegments(
        x, f(us), f(xn), poses, ("w",) * m, elev.reshape(m, t, *SHAPE), sem.reshape(m, t, *SHAPE)
    )


def _world_terrain(world_ids: Sequence[str], poses: torch.Tensor):
    assert set(world_ids) == {"w"}
    return _terrain_at(poses)


@pytest.mark.usefixtures("one_thread")
@pytest.mark.slow
def test_training_lowers_the_rollout_loss_and_coefficients_tell_descriptors_apart():
    torch.manual_seed(0)
    groups = {"slow": _car_segments(0.6, 1.0, 16, 16, 0), "fast": _car_segments(1.0, 0.7, 16, 16, 1)}
    cfg = preset("quick").function_encoder.model_copy(update={"hidden": 32, "steps": 60})
    calls: list[tuple[int, int]] = []
    result = train_function_encoder(
        groups, _world_terrain, cfg, seed=0, progress=lambda d, n, _: calls.append((d, n))
    )
    assert calls[-1] == (60, 60) and len(result.losses) == 60
    first, last = np.mean(result.losses[:10]), np.mean(result.losses[-10:])
    assert last < 0.5 * first, (first, last)

    basis = result.basis
    alphas = {name: fit_coefficients(basis, seg, cfg.ridge_lambda) for name, seg in groups.items()}
    held_out = _car_segments(0.6, 1.0, 6, 16, 2)  # new trajectories of the "slow" vehicle
    own = prediction_errors(basis, alphas["slow"], held_out, _world_terrain)
    other = prediction_errors(basis, alphas["fast"], held_out, _world_terrain)
    assert own.step_sq.shape == (6, 16, 6) and own.pose_sq.shape == (6, 16, 6)
    summary = own.summary()
    assert len(summary["step"]["component_mse"]) == 6 and len(summary["pose"]["step_mse"]) == 16
    assert summary["pose"]["mse"] < other.summary()["pose"]["mse"]
    assert summary["pose"]["median"] == pytest.approx(float(np.median(own.pose_sq.mean(axis=(1, 2)))))
    # the position error of an autoregressive prediction grows along the horizon
    assert own.pose_sq[:, -1, :2].mean() > own.pose_sq[:, 0, :2].mean()
    # forward travel: the truth is the windows' own dx, the ratio compares the two sums
    assert own.travel.shape == (6, 2)
    np.testing.assert_allclose(own.travel[:, 1], held_out.x_next[..., 0].sum(1).double().numpy(), rtol=1e-5)
    assert summary["forward_travel_ratio"] == pytest.approx(own.travel[:, 0].sum() / own.travel[:, 1].sum())
    assert 0.5 < summary["forward_travel_ratio"] < 1.5


def test_fit_coefficients_recovers_the_coefficients_that_generated_the_data():
    basis = _basis()
    x, u, elev, sem = _inputs(30, seed=11)
    alpha = torch.tensor([0.7, -0.2, 1.1, 0.4], dtype=torch.float64)
    with torch.no_grad():
        x_next = predict(basis, alpha, x, u, (elev, sem))
    seg = TrajectorySegments(
        x.reshape(10, 3, 8), u.reshape(10, 3, 2), x_next.reshape(10, 3, 6), torch.zeros(10, 3, 6),
        ("w",) * 10, elev.reshape(10, 3, *SHAPE), sem.reshape(10, 3, *SHAPE),
    )  # fmt: skip
    torch.testing.assert_close(fit_coefficients(basis, seg, 1e-12, batch=7), alpha, atol=1e-6, rtol=0)


def test_training_refuses_groups_too_small_for_the_sampling_rule():
    cfg = preset("quick").function_encoder
    small = {"a": _car_segments(1.0, 1.0, 5, 16, 0)}
    with pytest.raises(ValueError, match=r"descriptor 'a' has 5 segments, fewer than traj_per_descriptor=12"):
        train_function_encoder(small, _world_terrain, cfg, seed=0)
    short = {"a": _car_segments(1.0, 1.0, 12, 8, 0)}
    with pytest.raises(ValueError, match="rollout_steps=16"):
        train_function_encoder(short, _world_terrain, cfg, seed=0)
    seg = _car_segments(1.0, 1.0, 12, 16, 0)
    paper_state = {"a": dataclasses.replace(seg, x=seg.x[..., :8])}
    with pytest.raises(ValueError, match=r"width 8, the basis with history=1 reads 10"):
        train_function_encoder(paper_state, _world_terrain, cfg.model_copy(update={"history": 1}), seed=0)


def _rolled_segments(
    basis: TerrainConditionedBasis, alpha: torch.Tensor, m: int, t: int
) -> TrajectorySegments:
    """Segments the model itself generates with ``alpha``: its rollouts from random starts."""
    x0, u, _, _ = _inputs(m, seed=5)
    g = torch.Generator().manual_seed(6)
    pose0 = torch.zeros(m, 6, dtype=torch.float64)
    pose0[:, :2] = 4 * torch.rand(m, 2, generator=g, dtype=torch.float64) - 2
    pose0[:, 3:5] = x0[:, 3:5]
    u_seq = (u.unsqueeze(1) + 0.3 * torch.randn(m, t, 2, generator=g, dtype=torch.float64)).clamp(-1, 1)
    with torch.no_grad():
        out = rollout(basis, alpha, x0, pose0, u_seq, _terrain_at)
    x = torch.cat([x0.unsqueeze(1), next_state(out.x_next[:, :-1].reshape(-1, 6)).reshape(m, t - 1, 8)], 1)
    elev, sem = _terrain_at(out.poses[:, :t].reshape(-1, 6))
    return TrajectorySegments(
        x,
        u_seq,
        out.x_next,
        out.poses[:, :t],
        ("w",) * m,
        elev.reshape(m, t, *SHAPE),
        sem.reshape(m, t, *SHAPE),
    )


@pytest.mark.usefixtures("one_thread")
@pytest.mark.slow
def test_refinement_on_rollouts_recovers_the_generating_coefficients_with_the_basis_frozen():
    basis = _basis()
    alpha = torch.tensor([0.7, -0.2, 1.1, 0.4], dtype=torch.float64)
    seg = _rolled_segments(basis, alpha, m=8, t=8)
    before = {k: v.clone() for k, v in basis.state_dict().items()}
    start = alpha + torch.tensor([0.3, 0.25, -0.3, 0.2], dtype=torch.float64)
    refined, losses = refine_coefficients(basis, start, seg, _world_terrain, steps=60, lr=0.05)
    assert len(losses) == 61 and losses[0] > 0
    assert min(losses) < 1e-3 * losses[0]
    assert (refined - alpha).abs().max() < 0.2 * (start - alpha).abs().max()
    assert refined.dtype == start.dtype and not refined.requires_grad
    for k, v in basis.state_dict().items():
        torch.testing.assert_close(v, before[k], rtol=0, atol=0)
    assert all(p.requires_grad for p in basis.parameters())
    # Re-reading the terrain every 20 steps: exact losses at steps 0, 20, 40 and 60, reads only there.
    calls: list[int] = []

    def counted(world_ids, poses):
        calls.append(len(poses))
        return _world_terrain(world_ids, poses)

    cached, exact = refine_coefficients(basis, start, seg, counted, steps=60, lr=0.05, terrain_every=20)
    assert len(exact) == 4 and len(calls) == 4 * (seg.horizon - 1)
    assert exact[0] == pytest.approx(losses[0]) and min(exact) < 1e-2 * exact[0]
    assert (cached - alpha).abs().max() < 0.5 * (start - alpha).abs().max()
    # the true coefficients are a minimum: zero steps return them with a zero loss
    same, loss0 = refine_coefficients(basis, alpha, seg, _world_terrain, steps=0, lr=0.02)
    torch.testing.assert_close(same, alpha)
    assert loss0 == [pytest.approx(0.0, abs=1e-12)]


def test_refinement_refuses_a_wrong_alpha_shape_and_bad_settings():
    basis = _basis()
    seg = _rolled_segments(basis, torch.ones(4, dtype=torch.float64), m=2, t=3)
    with pytest.raises(ValueError, match="alpha0"):
        refine_coefficients(basis, torch.ones(5, dtype=torch.float64), seg, _world_terrain, steps=1, lr=0.1)
    with pytest.raises(ValueError, match="lr > 0"):
        refine_coefficients(basis, torch.ones(4, dtype=torch.float64), seg, _world_terrain, steps=1, lr=0.0)
    with pytest.raises(ValueError, match="terrain_every >= 1"):
        refine_coefficients(
            basis, torch.ones(4, dtype=torch.float64), seg, _world_terrain, steps=1, lr=0.1, terrain_every=0
        )
