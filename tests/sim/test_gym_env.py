import importlib
import warnings

import numpy as np
import pytest

gymnasium = pytest.importorskip("gymnasium")

from gymnasium.utils.env_checker import check_env  # noqa: E402

import sim.gym_env  # noqa: E402
from sim.gym_env import ENV_ID, GOAL_RADIUS_M, MAX_EPISODE_STEPS, RENDER_PX  # noqa: E402
from sim.terrain import WorldSpec  # noqa: E402
from vertiakd.config import VehicleConfig, preset  # noqa: E402

FULL_AHEAD = np.array([0.0, 1.0], dtype=np.float32)  # [steer, speed]


@pytest.fixture(scope="module")
def env():
    env = gymnasium.make(ENV_ID, render_mode="rgb_array")
    yield env
    env.close()


def rollout(env, seed: int, steps: int = 20) -> tuple[list[dict], list[float]]:
    """Observations and rewards of ``steps`` seeded random actions after ``reset(seed=seed)``."""
    obs, _ = env.reset(seed=seed)
    actions = np.random.default_rng(0).uniform(-1, 1, (steps, 2)).astype(np.float32)
    observations, rewards = [obs], []
    for u in actions:
        obs, reward, terminated, _, _ = env.step(u)
        observations.append(obs)
        rewards.append(reward)
        if terminated:
            break
    return observations, rewards


@pytest.mark.slow  # about 1.5 s: it builds three more environments
def test_passes_the_gymnasium_env_checker(env):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
    # The float boxes are unbounded on purpose (speeds, rates and elevation have no hard limit).
    unexpected = [str(w.message) for w in caught if "infinity" not in str(w.message)]
    assert unexpected == []


def test_registration_is_idempotent():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        importlib.reload(sim.gym_env)
        sim.gym_env.register()
    assert gymnasium.registry[ENV_ID].max_episode_steps == MAX_EPISODE_STEPS


def test_make_honours_vehicle_world_and_goal_kwargs():
    env = gymnasium.make(ENV_ID, vehicle="1.6,0.65,1.5", world="3:mid", goal_distance_m=5.0)
    sim_ = env.unwrapped.sim
    assert sim_.vehicle == VehicleConfig.parse("1.6,0.65,1.5")
    assert sim_.world.spec == WorldSpec.parse("3:mid")
    obs, info = env.reset(seed=1)
    assert info["distance_to_goal"] == pytest.approx(5.0, abs=0.05)  # the start settles by millimetres
    size = preset("quick").patch.size
    assert obs["elevation"].shape == (size, size) and obs["rgb"].shape == (size, size, 3)
    env.close()


def test_same_seed_reproduces_a_different_seed_does_not(env):
    observations, rewards = rollout(env, seed=7)
    fresh = gymnasium.make(ENV_ID)
    again, again_rewards = rollout(fresh, seed=7)
    fresh.close()
    assert len(rewards) == 20 and again_rewards == rewards
    for a, b in zip(observations, again, strict=True):
        for key in a:
            np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    _, first = env.reset(seed=7)
    _, other = env.reset(seed=8)
    assert not np.allclose(first["pose"][:2], other["pose"][:2])


def test_full_throttle_toward_the_goal_earns_reward_and_reaches_it(env):
    _, info = env.reset(seed=0, options={"start": (0.0, 0.0, 0.0)})  # the start clearing, goal along +x
    distances, total = [info["distance_to_goal"]], 0.0
    for _ in range(40):
        _, reward, terminated, truncated, info = env.step(FULL_AHEAD)
        distances.append(info["distance_to_goal"])
        total += reward
        if terminated or truncated:
            break
    assert total > 0
    assert np.all(np.diff(distances) < 0)
    assert terminated and info["is_success"] and distances[-1] <= GOAL_RADIUS_M


@pytest.mark.parametrize(
    ("action", "match"),
    [
        ([np.nan, 0.5], "finite"),
        ([0.0, np.inf], "finite"),
        ([0.0, 0.5, 0.0], "shape"),
        ([[0.0, 0.5]], "shape"),
    ],
)
def test_bad_actions_raise_value_error(env, action, match):
    env.reset(seed=0)
    with pytest.raises(ValueError, match=match):
        env.step(np.array(action, dtype=np.float32))


def test_out_of_bounds_actions_are_clipped(env):
    env.reset(seed=3)
    clipped, *_ = env.step(np.array([0.0, 5.0]))
    env.reset(seed=3)
    bounded, *_ = env.step(FULL_AHEAD)
    np.testing.assert_array_equal(clipped["state"], bounded["state"])


@pytest.mark.parametrize(
    "options",
    [{"start": (0.0, 0.0)}, {"start": (10.0, 0.0, 0.0)}, {"goal": (1.0, 1.0)}],
    ids=["short-start", "goal-off-map", "unknown-key"],
)
def test_bad_reset_options_raise_value_error(env, options):
    with pytest.raises(ValueError):
        env.reset(seed=0, options=options)


def test_time_limit_truncates_at_max_episode_steps():
    env = gymnasium.make(ENV_ID, max_episode_steps=5)
    env.reset(seed=0)
    ends = [env.step(np.zeros(2, dtype=np.float32))[2:4] for _ in range(5)]  # (terminated, truncated)
    assert ends == [(False, False)] * 4 + [(False, True)]
    env.close()


def test_render_returns_a_top_down_rgb_image(env):
    env.reset(seed=0, options={"start": (0.0, 0.0, 0.0)})
    image = env.render()
    assert image.shape == (RENDER_PX, RENDER_PX, 3) and image.dtype == np.uint8
    centre = image[RENDER_PX // 2 - 3 : RENDER_PX // 2 + 3, RENDER_PX // 2 - 3 : RENDER_PX // 2 + 3]
    assert (centre == sim.gym_env.FRONT_RGB).all(axis=-1).any()  # the vehicle is drawn at the centre
    plain = gymnasium.make(ENV_ID)
    plain.reset(seed=0)
    assert plain.render() is None  # no render mode, no image
    plain.close()
