"""The planner's time budget and how a plan is read at a later time (client.planner)."""

from __future__ import annotations

import itertools

import numpy as np

from client.planner import MAX_WAIT, PROBE_AFTER, Plan, SampleBudget


def test_a_plan_is_applied_from_the_time_it_has_reached_and_ends_with_its_horizon() -> None:
    plan = Plan(10.0, np.arange(5, dtype=np.float32)[:, None])
    assert plan.at(10.0) == 0 and plan.at(10.31) == 3 and plan.at(10.4) == 4
    assert plan.at(9.9) == 0 and plan.at(10.5) is None


def test_the_budget_halves_k_on_late_plans_down_to_the_floor_and_doubles_it_back() -> None:
    budget = SampleBudget(256, 16, deadline_s=0.08)
    assert budget.levels == [256, 128, 64, 32, 16]
    for _ in range(10):
        budget.record(0.02 * budget.samples)  # late at every K, each halving halves the time
    assert budget.samples == 16  # the floor: it plans with no fewer, late or not
    budget.record(0.01)
    assert budget.samples == 16  # one plan on time may be luck
    for _ in range(PROBE_AFTER - 1):
        budget.record(0.01)
    assert budget.samples == 32
    budget.record(0.05)  # the try fits: K stays
    assert budget.samples == 32
    budget.record(0.09)
    assert budget.samples == 16


def settle(budget: SampleBudget, seconds_for_k, plans: int = 40) -> list[int]:
    """The K of ``plans`` consecutive plans whose time is ``seconds_for_k(K)``."""
    chosen = []
    for _ in range(plans):
        chosen.append(budget.samples)
        budget.record(seconds_for_k(budget.samples))
    return chosen


def test_the_budget_settles_on_the_largest_k_that_meets_the_deadline_and_tries_more_ever_more_rarely():
    chosen = settle(SampleBudget(256, 16, deadline_s=0.08), lambda k: 0.002 * k, plans=200)  # 64 ms at 32
    assert chosen[:4] == [256, 128, 64, 32] and set(chosen[4:]) == {32, 64}
    tries = [i for i, k in enumerate(chosen) if i >= 4 and k == 64]  # each one plan late, then back
    gaps = [b - a for a, b in itertools.pairwise(tries)]
    assert gaps == sorted(gaps) and gaps[-1] == MAX_WAIT + 1, gaps
    assert len(tries) <= 8


def test_a_one_off_slow_plan_does_not_keep_k_low() -> None:
    """The first plan late (a cold cache, a burst of other work): K halves, then comes back."""
    times = iter([0.3])
    chosen = settle(SampleBudget(128, 16, deadline_s=0.08), lambda k: next(times, 0.04 + 2e-4 * k))
    assert chosen[:2] == [128, 64] and set(chosen[-30:]) == {128}, chosen


def test_the_budget_keeps_the_full_k_when_fewer_samples_would_not_be_faster() -> None:
    """A plan slowed by a fixed 0.25 s (another process, a slow model call): halving K buys nothing,
    so after probing the budget goes back to the full K instead of planning worse at the floor."""
    chosen = settle(SampleBudget(64, 16, deadline_s=0.08), lambda k: 0.25 + 1e-4 * k)
    assert min(chosen) == 16 and set(chosen[-20:]) == {64}, chosen
