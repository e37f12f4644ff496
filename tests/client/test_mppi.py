"""MPPI on toy systems: it drives the cost down, respects bounds, is deterministic, and says what is wrong."""

from __future__ import annotations

import pytest
import torch
from pydantic import ValidationError

from client.costs import ControlRateCost
from client.mppi import MPPI, MPPIConfig

DT = 0.1  # s
TARGET = 1.0  # m


def double_integrator(state: torch.Tensor, u: torch.Tensor, t: int) -> torch.Tensor:
    """state (K, 2) = [p (m), v (m/s)], u (K, 1) = acceleration (m/s^2) -> next state (K, 2)."""
    p, v = state[:, 0], state[:, 1]
    return torch.stack([p + v * DT, v + u[:, 0] * DT], 1)


def reach_cost(state: torch.Tensor, u: torch.Tensor, t: int) -> torch.Tensor:
    """(K,): squared distance to the target plus a little speed, so the target is reached at rest."""
    return (state[:, 0] - TARGET).square() + 0.1 * state[:, 1].square()


def toy_config(**overrides: object) -> MPPIConfig:
    base: dict[str, object] = {"samples": 128, "horizon": 15, "noise_sigma": (0.5,), "u_min": (-1.0,)}
    base["u_max"] = (1.0,)
    return MPPIConfig(**{**base, **overrides})


def drive(
    controller: MPPI, state: torch.Tensor, steps: int
) -> tuple[torch.Tensor, list[float], torch.Tensor]:
    """Closed loop on the double integrator: the commands (steps, 1), the true stage cost after each
    step, and the final state (2,)."""
    commands, costs = [], []
    for _ in range(steps):
        u = controller.command(state)
        state = double_integrator(state[None], u[None], 0)[0]
        commands.append(u)
        costs.append(float(reach_cost(state[None], u[None], 0)))
    return torch.stack(commands), costs, state


def test_double_integrator_reaches_the_target_and_the_cost_falls() -> None:
    controller = MPPI(double_integrator, reach_cost, config=toy_config())
    _, costs, final = drive(controller, torch.zeros(2), 60)
    assert sum(costs[:5]) / 5 > 0.8  # starts 1 m away
    assert sum(costs[20:30]) / 10 < 0.5 * sum(costs[:10]) / 10
    assert sum(costs[-10:]) / 10 < 0.01
    assert abs(float(final[0]) - TARGET) < 0.1 and abs(float(final[1])) < 0.2


def test_every_control_respects_asymmetric_bounds() -> None:
    # Noise of sigma 1 against bounds of a few tenths: most samples are clamped.
    cfg = toy_config(u_min=(-0.3,), u_max=(0.2,), noise_sigma=(1.0,))
    controller = MPPI(double_integrator, reach_cost, config=cfg)
    values = drive(controller, torch.zeros(2), 30)[0]
    lo, hi = torch.tensor(-0.3), torch.tensor(0.2)  # float32, as the controller compares

    def within(t: torch.Tensor) -> bool:
        return bool(((t >= lo) & (t <= hi)).all())

    assert within(values)
    assert float(values.max()) > 0.1  # it does push towards the bound
    assert controller.last is not None
    sampled = controller.last.controls
    assert within(sampled) and within(controller.nominal)
    assert bool((sampled == hi).any()) and bool((sampled == lo).any())  # the noise was clamped


def test_zero_is_clamped_into_bounds_that_exclude_it() -> None:
    controller = MPPI(double_integrator, reach_cost, config=toy_config(u_min=(0.1,), u_max=(0.5,)))
    assert torch.all(controller.nominal == 0.1)
    assert 0.1 <= float(controller.command(torch.zeros(2))[0]) <= 0.5


def test_weights_sum_to_one_and_favour_cheap_samples() -> None:
    controller = MPPI(double_integrator, reach_cost, config=toy_config(temperature=0.05))
    controller.command(torch.zeros(2))
    last = controller.last
    assert last is not None
    assert float(last.weights.sum()) == pytest.approx(1.0, abs=1e-6)
    assert bool((last.weights >= 0).all())
    assert int(last.weights.argmax()) == int(last.costs.argmin())
    cfg = controller.config
    assert last.states.shape == (cfg.samples, cfg.horizon, 2)
    assert last.controls.shape == (cfg.samples, cfg.horizon, 1)
    assert last.nominal.shape == (cfg.horizon, 1)


def test_temperature_controls_how_greedy_the_weights_are() -> None:
    def entropy(temperature: float) -> float:
        controller = MPPI(double_integrator, reach_cost, config=toy_config(temperature=temperature))
        controller.command(torch.zeros(2))
        assert controller.last is not None
        w = controller.last.weights.clamp(min=1e-30)
        return float(-(w * w.log()).sum())

    assert entropy(0.01) < entropy(1.0) < entropy(100.0)


def test_returned_control_is_the_weighted_mean_of_the_samples() -> None:
    controller = MPPI(double_integrator, reach_cost, config=toy_config())
    u = controller.command(torch.zeros(2))
    last = controller.last
    assert last is not None
    expected = (last.weights[:, None] * last.controls[:, 0]).sum(0)
    assert torch.allclose(u, expected, atol=1e-6)
    # The warm start for the next call is the plan shifted by one step, the last step held.
    assert torch.equal(controller.nominal[:-1], last.nominal[1:])
    assert torch.equal(controller.nominal[-1], last.nominal[-1])


def test_sample_zero_is_the_nominal_plan() -> None:
    controller = MPPI(double_integrator, reach_cost, config=toy_config())
    controller.command(torch.zeros(2))
    warm = controller.nominal
    controller.command(torch.zeros(2))
    assert controller.last is not None
    assert torch.equal(controller.last.controls[0], warm)


def test_same_seed_same_controls_different_seed_different_controls() -> None:
    def run(seed: int) -> torch.Tensor:
        controller = MPPI(double_integrator, reach_cost, config=toy_config(seed=seed))
        return drive(controller, torch.zeros(2), 5)[0]

    assert torch.equal(run(3), run(3))
    assert not torch.equal(run(3), run(4))


def test_reset_replays_the_same_controls() -> None:
    controller = MPPI(double_integrator, reach_cost, config=toy_config())
    first = drive(controller, torch.zeros(2), 5)[0]
    controller.reset()
    assert controller.last is None
    assert torch.equal(drive(controller, torch.zeros(2), 5)[0], first)


def test_the_global_random_state_is_left_alone() -> None:
    torch.manual_seed(123)
    expected = torch.rand(3)
    torch.manual_seed(123)
    MPPI(double_integrator, reach_cost, config=toy_config()).command(torch.zeros(2))
    assert torch.equal(torch.rand(3), expected)


def test_smoothed_noise_makes_smoother_samples() -> None:
    def roughness(beta: float) -> float:
        controller = MPPI(double_integrator, reach_cost, config=toy_config(noise_smoothing=beta))
        controller.command(torch.zeros(2))
        assert controller.last is not None
        return float(controller.last.controls.diff(dim=1).square().mean())

    assert roughness(0.8) < 0.5 * roughness(0.0)


def test_terminal_cost_is_added() -> None:
    def no_cost(state: torch.Tensor, u: torch.Tensor, t: int) -> torch.Tensor:
        return state.new_zeros(state.shape[0])

    def end_near_target(state: torch.Tensor) -> torch.Tensor:
        return 100.0 * (state[:, 0] - TARGET).square()

    controller = MPPI(double_integrator, no_cost, end_near_target, toy_config())
    controller.command(torch.zeros(2))
    assert controller.last is not None
    final_p = controller.last.states[:, -1, 0]
    assert torch.allclose(controller.last.costs, 100.0 * (final_p - TARGET).square())
    assert float(controller.nominal[0, 0]) > 0  # it accelerates towards the target


def test_a_diverging_sample_gets_no_weight() -> None:
    def nan_for_fast_pushes(state: torch.Tensor, u: torch.Tensor, t: int) -> torch.Tensor:
        cost = reach_cost(state, u, t)
        return torch.where(u[:, 0] > 0.9, torch.nan, cost)

    controller = MPPI(double_integrator, nan_for_fast_pushes, config=toy_config())
    u = controller.command(torch.zeros(2))
    assert controller.last is not None
    bad = (controller.last.controls[:, :, 0] > 0.9).any(1)
    assert bool(bad.any()) and bool(torch.isinf(controller.last.costs[bad]).all())
    assert float(controller.last.weights[bad].sum()) == 0.0
    assert bool(torch.isfinite(u).all())


def test_all_rollouts_non_finite_is_an_error() -> None:
    def nan_cost(state: torch.Tensor, u: torch.Tensor, t: int) -> torch.Tensor:
        return torch.full((state.shape[0],), torch.nan)

    with pytest.raises(ValueError, match="non-finite cost"):
        MPPI(double_integrator, nan_cost, config=toy_config()).command(torch.zeros(2))


def test_shape_errors_are_clear() -> None:
    controller = MPPI(double_integrator, reach_cost, config=toy_config())
    with pytest.raises(ValueError, match=r"state must have shape \(n,\), got \(1, 2\)"):
        controller.command(torch.zeros(1, 2))
    with pytest.raises(ValueError, match="state must be finite"):
        controller.command(torch.tensor([0.0, float("nan")]))

    def wrong_dynamics(state: torch.Tensor, u: torch.Tensor, t: int) -> torch.Tensor:
        return state[:, :1]

    with pytest.raises(ValueError, match=r"dynamics must return \(128, 2\) at step 0, got \(128, 1\)"):
        MPPI(wrong_dynamics, reach_cost, config=toy_config()).command(torch.zeros(2))

    def column_cost(state: torch.Tensor, u: torch.Tensor, t: int) -> torch.Tensor:
        return reach_cost(state, u, t)[:, None]

    with pytest.raises(ValueError, match=r"running_cost must return \(128,\) at step 0, got \(128, 1\)"):
        MPPI(double_integrator, column_cost, config=toy_config()).command(torch.zeros(2))

    def scalar_terminal(state: torch.Tensor) -> torch.Tensor:
        return state.sum()

    with pytest.raises(ValueError, match=r"terminal_cost must return \(128,\), got \(\)"):
        MPPI(double_integrator, reach_cost, scalar_terminal, toy_config()).command(torch.zeros(2))


def test_config_is_validated() -> None:
    assert MPPIConfig().samples == 256 and MPPIConfig().horizon == 20 and MPPIConfig().control_dim == 2
    with pytest.raises(ValidationError, match="one entry per control"):
        MPPIConfig(noise_sigma=(0.3,))
    with pytest.raises(ValidationError, match="u_min < u_max"):
        MPPIConfig(u_min=(-1.0, 1.0), u_max=(1.0, 1.0))
    with pytest.raises(ValidationError, match="noise_sigma must be positive"):
        MPPIConfig(noise_sigma=(0.3, 0.0))
    with pytest.raises(ValidationError, match="temperature"):
        MPPIConfig(temperature=0.0)
    with pytest.raises(ValidationError, match="noise_smoothing"):
        MPPIConfig(noise_smoothing=1.0)


def test_workers_roll_out_chunks_of_the_samples_and_plan_the_same() -> None:
    seen: list[int] = []

    def recording(state: torch.Tensor, u: torch.Tensor, t: int) -> torch.Tensor:
        if t == 0:
            seen.append(state.shape[0])
        return double_integrator(state, u, t)

    serial = drive(MPPI(double_integrator, reach_cost, config=toy_config()), torch.zeros(2), 10)
    chunked = drive(MPPI(recording, reach_cost, config=toy_config(workers=3)), torch.zeros(2), 10)
    # Per-sample arithmetic does not depend on the batch, so the plans agree exactly.
    assert torch.equal(serial[0], chunked[0]) and torch.equal(serial[2], chunked[2])
    assert sorted(seen[:3]) == [42, 43, 43] and len(seen) == 30


def test_an_error_in_a_worker_reaches_the_caller() -> None:
    def wrong_dynamics(state: torch.Tensor, u: torch.Tensor, t: int) -> torch.Tensor:
        return state[:, :1]

    controller = MPPI(wrong_dynamics, reach_cost, config=toy_config(workers=2))
    with pytest.raises(ValueError, match=r"dynamics must return \(64, 2\) at step 0, got \(64, 1\)"):
        controller.command(torch.zeros(2))
    with pytest.raises(ValidationError, match="workers"):
        toy_config(samples=4, workers=5)


def test_a_time_invariant_cost_is_scored_once_per_rollout_with_the_same_plan() -> None:
    calls: list[tuple[int, int]] = []

    def counted(state: torch.Tensor, u: torch.Tensor, t: int) -> torch.Tensor:
        calls.append((state.shape[0], t))
        return reach_cost(state, u, t)

    stepwise = drive(MPPI(double_integrator, reach_cost, config=toy_config()), torch.zeros(2), 10)
    for workers in (1, 2):
        calls.clear()
        cfg = toy_config(time_invariant_cost=True, workers=workers)
        once = drive(MPPI(double_integrator, counted, config=cfg), torch.zeros(2), 10)
        # Only the order of summation over the horizon differs.
        assert torch.allclose(stepwise[0], once[0], atol=1e-5) and torch.allclose(
            stepwise[2], once[2], atol=1e-5
        )
        assert sorted(calls[:workers]) == [(128 * 15 // workers, -1)] * workers and len(calls) == 10 * workers

    def per_sample(state: torch.Tensor, u: torch.Tensor, t: int) -> torch.Tensor:
        return reach_cost(state, u, t)[:128]

    controller = MPPI(double_integrator, per_sample, config=toy_config(time_invariant_cost=True))
    with pytest.raises(ValueError, match=r"running_cost must return \(1920,\) over the whole horizon"):
        controller.command(torch.zeros(2))


def test_control_rate_cost_by_hand() -> None:
    rate = ControlRateCost((1.0, 4.0))
    controls = torch.tensor([[[0.0, 0.0], [0.5, 0.0], [0.5, 0.5]], [[0.2, 0.1], [0.2, 0.1], [0.2, 0.1]]])
    # Sample 0: 0.5 of steer after the first step, 0.5 of speed after the second; sample 1 only its jump
    # from the previous control at the start.
    expected = torch.tensor([0.25 + 4 * 0.25, 0.04 + 4 * 0.01])
    assert torch.allclose(rate(controls, torch.zeros(2)), expected)
    assert torch.allclose(rate(controls[1:], torch.tensor([0.2, 0.1])), torch.zeros(1))


def command_rate(weight: float, seed: int = 0) -> tuple[float, torch.Tensor, torch.Tensor]:
    """Mean |delta u| per step over a closed loop on the double integrator, its commands and end state."""
    controller = MPPI(double_integrator, reach_cost, config=toy_config(seed=seed, noise_smoothing=0.0))
    controller.control_cost = ControlRateCost((weight,)) if weight else None
    commands, _, final = drive(controller, torch.zeros(2), 60)
    return float(commands.diff(dim=0).abs().mean()), commands, final


def test_a_higher_control_rate_weight_lowers_the_command_rate_and_the_same_seed_repeats() -> None:
    free = command_rate(0.0)[0]
    smooth, commands, final = command_rate(1.0)
    assert smooth < 0.7 * free, (smooth, free)  # measured 0.069 against 0.122
    assert abs(float(final[0]) - TARGET) < 0.4  # and it still gets there
    assert torch.equal(command_rate(1.0)[1], commands)
    assert not torch.equal(command_rate(1.0, seed=1)[1], commands)


def test_a_slow_plan_keeps_its_committed_prefix_and_shifts_by_the_periods_passed() -> None:
    controller = MPPI(double_integrator, reach_cost, config=toy_config())
    first = controller.plan(torch.zeros(2))
    controller.shift(3)
    assert torch.equal(controller.nominal[:-3], first[3:])
    assert torch.equal(controller.nominal[-3:], first[-1:].expand(3, -1))
    second = controller.plan(torch.zeros(2), samples=16, committed=2)
    assert torch.equal(second[:2], first[3:5])
    assert controller.last is not None and controller.last.controls.shape[0] == 16


def test_the_control_cost_is_gamma_lambda_u_sigma_inverse_eps_and_zero_for_the_nominal() -> None:
    state = torch.zeros(2, dtype=torch.float64)
    plain = MPPI(double_integrator, reach_cost, None, toy_config(temperature=0.5))
    costed = MPPI(double_integrator, reach_cost, None, toy_config(temperature=0.5, control_cost=2.0))
    for controller in (plain, costed):
        controller.command(state)  # a non-zero nominal for the second plan
        controller.plan(state)
    first, second = plain.last, costed.last
    assert first is not None and second is not None
    torch.testing.assert_close(first.controls, second.controls)  # the same seed samples the same
    nominal = second.controls[0]  # sample 0 is the nominal plan
    assert nominal.abs().sum() > 0
    eps = second.controls - nominal
    expected = 2.0 * 0.5 * (nominal / 0.5**2 * eps).sum((1, 2))
    torch.testing.assert_close(second.costs - first.costs, expected)
    assert float(second.costs[0] - first.costs[0]) == 0.0
    with pytest.raises(ValidationError):
        toy_config(control_cost=-1.0)
