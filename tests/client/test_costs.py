"""Reference path geometry and the navigation cost, against hand-computed cases."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch
from pydantic import ValidationError

from client.costs import NavigationCost, NavigationCostConfig, ReferencePath
from client.mppi import MPPI, MPPIConfig

# An L: 2 m along +x, then 2 m along +y.
ELL = ReferencePath(torch.tensor([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0]]))


def states(xy: list[list[float]], roll: float = 0.0, pitch: float = 0.0) -> torch.Tensor:
    """Packed sample states (K, 14): pose [x, y, 0, roll, pitch, 0] then a zero body state x_t (8)."""
    out = torch.zeros(len(xy), 14)
    out[:, :2] = torch.tensor(xy)
    out[:, 3], out[:, 4] = roll, pitch
    return out


def test_point_to_polyline_distance_and_progress_by_hand() -> None:
    points = torch.tensor(
        [
            [1.0, 0.5],  # above the first segment
            [1.0, -1.0],  # below it
            [3.0, 1.0],  # right of the second segment
            [-1.0, 0.0],  # before the start: nearest is the start point
            [2.0, 3.0],  # beyond the goal: nearest is the goal point
            [3.0, -1.0],  # outside the corner: nearest is the corner
            [1.5, 1.0],  # inside the corner, nearer the second segment
        ]
    )
    dist, progress = ELL.closest(points)
    expected_dist = torch.tensor([0.5, 1.0, 1.0, 1.0, 1.0, math.sqrt(2.0), 0.5])
    expected_progress = torch.tensor([1.0, 1.0, 3.0, 0.0, 4.0, 2.0, 3.0])
    assert torch.allclose(dist, expected_dist, atol=1e-6)
    assert torch.allclose(progress, expected_progress, atol=1e-6)


def test_queries_keep_the_leading_shape() -> None:
    points = torch.tensor([[1.0, 0.5], [3.0, 1.0]]).expand(4, 3, 2, 2)  # (..., 2) with (...) = (4, 3, 2)
    dist = ELL.distance(points)
    assert dist.shape == (4, 3, 2)
    assert torch.allclose(dist[..., 0], torch.tensor(0.5)) and torch.allclose(dist[..., 1], torch.tensor(1.0))
    with pytest.raises(ValueError, match=r"points must have shape \(\.\.\., 2\), got \(5, 3\)"):
        ELL.distance(torch.zeros(5, 3))


def test_a_window_restricts_the_search_to_part_of_the_path() -> None:
    point = torch.tensor([1.5, 1.0])  # 0.5 m from the second segment, 1 m from the first
    assert float(ELL.distance(point)) == pytest.approx(0.5)
    dist, progress = ELL.closest(point, window=(0.0, 1.8))  # the first segment only
    assert float(dist) == pytest.approx(1.0) and float(progress) == pytest.approx(1.5)
    with pytest.raises(ValueError, match="s_min <= s_max"):
        ELL.closest(point, window=(2.0, 1.0))


def test_arc_length_point_at_and_resample() -> None:
    assert ELL.length == pytest.approx(4.0)
    assert torch.allclose(ELL.arc_length, torch.tensor([0.0, 2.0, 4.0]))
    at = ELL.point_at(torch.tensor([-1.0, 0.5, 2.0, 3.0, 9.0]))
    assert torch.allclose(at, torch.tensor([[0.0, 0.0], [0.5, 0.0], [2.0, 0.0], [2.0, 1.0], [2.0, 2.0]]))
    fine = ELL.resample(0.5)
    assert fine.waypoints.shape == (9, 2)
    assert fine.length == pytest.approx(4.0)
    assert torch.allclose(fine.waypoints[[0, -1]], ELL.waypoints[[0, -1]])
    assert torch.allclose(fine.arc_length.diff(), torch.tensor(0.5))


def test_duplicate_waypoints_are_dropped_and_degenerate_paths_refused() -> None:
    path = ReferencePath(torch.tensor([[0.0, 0.0], [0.0, 0.0], [1.0, 0.0], [1.0, 0.0]]))
    assert path.waypoints.shape == (2, 2) and path.length == pytest.approx(1.0)
    with pytest.raises(ValueError, match="at least 2 distinct waypoints"):
        ReferencePath(torch.ones(3, 2))
    with pytest.raises(ValueError, match=r"waypoints must have shape \(M, 2\)"):
        ReferencePath(torch.zeros(4, 3))
    with pytest.raises(ValueError, match="finite"):
        ReferencePath(torch.tensor([[0.0, 0.0], [float("nan"), 1.0]]))


@pytest.mark.parametrize("name", ["straight", "s-curve", "loop"])
def test_named_paths_have_the_asked_length_and_start_at_the_origin_heading_x(name: str) -> None:
    path = ReferencePath.named(name, length=30.0, spacing=0.5)
    assert path.length == pytest.approx(30.0, rel=1e-5)
    assert torch.allclose(path.waypoints[0], torch.zeros(2), atol=1e-6)
    heading = path.waypoints[1] - path.waypoints[0]
    assert abs(math.atan2(float(heading[1]), float(heading[0]))) < 0.06  # a loop's first chord turns
    assert float(path.arc_length.diff().max()) == pytest.approx(0.5, rel=0.01)
    assert path.closed == (name == "loop")


def test_unknown_named_path_lists_the_choices() -> None:
    with pytest.raises(ValueError, match="straight, s-curve, loop"):
        ReferencePath.named("zigzag")


def test_paths_load_from_csv_and_json(tmp_path: Path) -> None:
    csv_file = tmp_path / "path.csv"
    csv_file.write_text("x,y\n0,0\n2,0\n2,2\n")
    json_list = tmp_path / "list.json"
    json_list.write_text(json.dumps([[0, 0], [2, 0], [2, 2]]))
    json_obj = tmp_path / "obj.json"
    json_obj.write_text(json.dumps({"waypoints": [[0, 0], [2, 0], [2, 2]]}))
    no_header = tmp_path / "bare.csv"
    no_header.write_text("0,0\n2,0\n2,2\n")
    for f in (csv_file, json_list, json_obj, no_header):
        assert torch.equal(ReferencePath.load(f).waypoints, ELL.waypoints)
    assert ReferencePath.load("loop", length=12.0).length == pytest.approx(12.0, rel=1e-5)


def test_bad_path_files_are_refused_naming_the_file(tmp_path: Path) -> None:
    one_column = tmp_path / "one.csv"
    one_column.write_text("x\n0\n1\n")
    words = tmp_path / "words.csv"
    words.write_text("x,y\n0,0\na,b\n")
    single = tmp_path / "single.json"
    single.write_text("[[1, 2]]")
    wrong = tmp_path / "path.txt"
    wrong.write_text("0 0\n1 1\n")
    for f, message in (
        (one_column, "two numbers"),
        (words, "two numbers"),
        (single, "at least 2 distinct"),
        (wrong, ".csv or .json"),
    ):
        with pytest.raises(ValueError, match=message) as err:
            ReferencePath.from_file(f)
        assert f.name in str(err.value)
    # A misspelt name or a missing file: neither is a path.
    for spec in ("s-curv", str(tmp_path / "missing.csv")):
        with pytest.raises(ValueError, match="neither a named path .straight, s-curve, loop. nor a waypoint"):
            ReferencePath.load(spec)


def test_path_cost_grows_with_the_distance_to_the_path() -> None:
    cost = NavigationCost(ELL)
    u = torch.zeros(3, 2)
    c = cost.running(states([[1.0, 0.0], [1.0, 0.5], [1.0, 1.0]]), u, 0)
    w = cost.config.path_weight
    # Same progress (1 m), so the differences are the path term alone.
    assert torch.allclose(c - c[0], torch.tensor([0.0, w * 0.25, w * 1.0]), atol=1e-5)


def test_attitude_penalty_is_zero_below_the_soft_limit_then_monotone_and_symmetric() -> None:
    cost = NavigationCost(ELL)
    cfg = cost.config
    zero = torch.zeros(())
    assert float(cost.attitude(torch.tensor(cfg.roll_soft - 0.01), zero)) == 0.0
    assert float(cost.attitude(zero, torch.tensor(-cfg.pitch_soft + 0.01))) == 0.0
    for angle_is_roll in (True, False):
        angles = torch.linspace(0.0, 1.0, 101)
        pen = (
            cost.attitude(angles, torch.zeros(101))
            if angle_is_roll
            else cost.attitude(torch.zeros(101), angles)
        )
        assert bool((pen.diff() >= 0).all())
        assert float(pen[-1]) > float(pen[30]) > 0
        mirrored = (
            cost.attitude(-angles, torch.zeros(101))
            if angle_is_roll
            else cost.attitude(torch.zeros(101), -angles)
        )
        assert torch.equal(pen, mirrored)
    # Quadratic beyond the soft limit: 0.1 rad over costs tilt_weight * 0.01.
    over = float(cost.attitude(torch.tensor(cfg.roll_soft + 0.1), zero))
    assert over == pytest.approx(cfg.tilt_weight * 0.01, rel=1e-4)


def test_rollover_dominates_every_other_term() -> None:
    cost = NavigationCost(ELL)
    cfg = cost.config
    bad_but_upright = cost.running(
        states([[1.0, 5.0], [-3.0, -3.0]], roll=cfg.roll_hard - 0.01, pitch=cfg.pitch_hard - 0.01),
        torch.ones(2, 2),
        0,
    )
    rolled_on_the_path = cost.running(states([[1.0, 0.0]], roll=cfg.roll_hard + 0.01), torch.zeros(1, 2), 0)
    pitched_on_the_path = cost.running(
        states([[1.0, 0.0]], pitch=-cfg.pitch_hard - 0.01), torch.zeros(1, 2), 0
    )
    assert float(rolled_on_the_path) > 10 * float(bad_but_upright.max())
    assert float(pitched_on_the_path) > 10 * float(bad_but_upright.max())


def test_terminal_cost_is_the_remaining_arc_length() -> None:
    cost = NavigationCost(ELL)
    end = states([[1.0, 0.3], [2.2, 1.0], [2.0, 2.5]])
    expected = cost.config.progress_weight * torch.tensor([3.0, 1.0, 0.0])
    assert torch.allclose(cost.terminal(end), expected, atol=1e-5)


def test_anchor_tracks_progress_and_bounds_the_search() -> None:
    cost = NavigationCost(ELL, NavigationCostConfig(lookahead=1.0, lookbehind=0.5))
    assert cost.progress == 0.0 and cost.remaining == pytest.approx(4.0)
    # From the start, the second segment (beyond 1 m of arc) is out of reach: (1.5, 1.0) is 1 m off.
    c_far = cost.running(states([[1.5, 1.0]]), torch.zeros(1, 2), 0)
    assert cost.anchor(torch.tensor([1.9, 0.1, 0, 0, 0, 0])) == pytest.approx(1.9)
    c_near = cost.running(states([[1.5, 1.0]]), torch.zeros(1, 2), 0)
    w = cost.config
    assert float(c_far) == pytest.approx(w.path_weight * 1.0 + w.arrival_weight * 2.5, rel=1e-4)
    assert float(c_near) == pytest.approx(w.path_weight * 0.25 + w.arrival_weight * 1.0, rel=1e-4)
    assert cost.remaining == pytest.approx(2.1)
    cost.reset()
    assert cost.progress == 0.0
    with pytest.raises(ValueError, match="progress must lie in"):
        cost.reset(5.0)


def test_on_a_loop_reversing_from_the_start_is_not_arriving() -> None:
    loop = ReferencePath.named("loop", length=20.0)
    cost = NavigationCost(loop)
    behind = loop.point_at(torch.tensor([19.0]))  # 1 m behind the start, along the loop
    ahead = loop.point_at(torch.tensor([1.0]))
    end = states(torch.cat([behind, ahead]).tolist())
    length = loop.length
    remaining = cost.terminal(end) / cost.config.progress_weight
    assert torch.allclose(remaining, torch.tensor([length + (length - 19.0), length - 1.0]), atol=1e-3)
    # Near the end of the loop the start region is the goal, and beyond it nothing is left.
    cost.reset(18.5)
    remaining = cost.terminal(end) / cost.config.progress_weight
    assert torch.allclose(remaining, torch.tensor([length - 19.0, 0.0]), atol=1e-3)


def test_uncertainty_term_is_added_per_sample() -> None:
    def variance_column(state: torch.Tensor, u: torch.Tensor, t: int) -> torch.Tensor:
        return state[:, -1]

    plain = NavigationCost(ELL)
    careful = NavigationCost(ELL, NavigationCostConfig(uncertainty_weight=3.0), uncertainty=variance_column)
    s = states([[1.0, 0.0], [1.0, 0.0]])
    s[:, -1] = torch.tensor([0.0, 2.0])
    u = torch.zeros(2, 2)
    assert torch.allclose(careful.running(s, u, 0) - plain.running(s, u, 0), torch.tensor([0.0, 6.0]))

    def wrong(state: torch.Tensor, u: torch.Tensor, t: int) -> torch.Tensor:
        return state[:, -2:]

    with pytest.raises(ValueError, match=r"uncertainty must return \(2,\), got \(2, 2\)"):
        NavigationCost(ELL, uncertainty=wrong).running(s, u, 0)


def test_cost_shape_errors_are_clear() -> None:
    cost = NavigationCost(ELL)
    with pytest.raises(ValueError, match=r"state must have shape \(K, n\) with n >= 6, got \(4, 3\)"):
        cost.running(torch.zeros(4, 3), torch.zeros(4, 2), 0)
    with pytest.raises(ValueError, match=r"u must have shape \(4, m\), got \(3, 2\)"):
        cost.running(torch.zeros(4, 14), torch.zeros(3, 2), 0)
    with pytest.raises(ValueError, match=r"state must have shape \(n,\) with n >= 6"):
        cost.anchor(torch.zeros(2, 14))
    with pytest.raises(ValidationError, match="soft roll and pitch limits"):
        NavigationCostConfig(roll_soft=0.7)


def kinematic_bicycle(state: torch.Tensor, u: torch.Tensor, t: int) -> torch.Tensor:
    """Pose (K, 6) with u = [steer, speed] (K, 2) normalised: 0.45 rad, 3 m/s, wheelbase 0.5 m, dt 0.1 s."""
    speed, yaw = 3.0 * u[:, 1], state[:, 5]
    out = state.clone()
    out[:, 0] = state[:, 0] + 0.1 * speed * torch.cos(yaw)
    out[:, 1] = state[:, 1] + 0.1 * speed * torch.sin(yaw)
    out[:, 5] = yaw + 0.1 * speed / 0.5 * torch.tan(0.45 * u[:, 0])
    return out


@pytest.mark.slow
@pytest.mark.parametrize("name", ["s-curve", "loop"])
def test_mppi_with_the_navigation_cost_follows_the_path_to_the_goal(name: str) -> None:
    path = ReferencePath.named(name, length=12.0)
    cost = NavigationCost(path)
    controller = MPPI(kinematic_bicycle, cost.running, cost.terminal, MPPIConfig(samples=128, horizon=15))
    pose, off_path = torch.zeros(6), []
    for _ in range(80):
        cost.anchor(pose)
        if cost.remaining < 0.3:
            break
        pose = kinematic_bicycle(pose[None], controller.command(pose)[None], 0)[0]
        off_path.append(float(path.distance(pose[:2])))
    assert cost.remaining < 0.3
    assert max(off_path) < 0.4 and sum(off_path) / len(off_path) < 0.2
