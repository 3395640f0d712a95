"""The nominal tasks reproduce stock dm_control step for step (rewards and observations, exactly)."""

import numpy as np
import pytest
from dm_control import suite

from deep import envs


def flat(observation):
    return np.concatenate([np.ravel(v) for v in observation.values()]).astype(np.float32)


def stock_env(task, seed):
    spec = envs.TASKS[task]
    return suite.load(spec.domain, spec.task, task_kwargs={"random": seed})


def compare_with_stock(task, seed, n_steps, safety_coeff=None):
    """Steps ours and stock with the same actions; asserts identical rewards and observations.

    Quadruped: ours starts from a yaw-only orientation, stock from a fully random one, so stock is
    put into our initial state (qpos, qvel, act) before stepping; walker and cartpole start from
    the same seeded state on their own.
    """
    ours, stock = envs.make(task, safety_coeff=safety_coeff, seed=seed), stock_env(task, seed)
    obs, _ = ours.reset()
    time_step = stock.reset()
    if envs.TASKS[task].domain == "quadruped":
        with stock.physics.reset_context():
            stock.physics.set_state(ours.physics.get_state())
        time_step = time_step._replace(observation=stock.task.get_observation(stock.physics))
    np.testing.assert_array_equal(obs, flat(time_step.observation))
    actions = np.random.default_rng(seed).uniform(ours.action_space.low, ours.action_space.high,
                                                  (n_steps, *ours.action_space.shape))  # fmt: skip
    for t, action in enumerate(actions.astype(np.float32)):
        obs, reward, terminated, truncated, _ = ours.step(action)
        time_step = stock.step(action.astype(np.float64))
        assert reward == time_step.reward, f"step {t}"
        np.testing.assert_array_equal(obs, flat(time_step.observation), err_msg=f"step {t}")
        assert not terminated
        assert truncated == (t == 999) == time_step.last()  # same episode length as stock
    return ours, stock


@pytest.mark.parametrize("task", sorted(envs.TASKS))
def test_nominal_task_matches_stock_dm_control(task):
    compare_with_stock(task, seed=7, n_steps=150)


def test_safety_coefficient_does_not_change_rewards_or_observations():
    compare_with_stock("walker_run", seed=3, n_steps=50, safety_coeff=0.05)


@pytest.mark.slow
@pytest.mark.parametrize("task", sorted(envs.TASKS))
@pytest.mark.parametrize("seed", [0, 1])
def test_nominal_task_matches_stock_for_a_whole_episode(task, seed):
    compare_with_stock(task, seed=seed, n_steps=1000)


@pytest.mark.parametrize("task", ["walker_walk", "cartpole_swingup"])
def test_initial_state_is_stocks_for_the_same_seed(task):
    for seed in (0, 11):
        ours, stock = envs.make(task, seed=seed), stock_env(task, seed)
        ours.reset()
        stock.reset()
        np.testing.assert_array_equal(ours.physics.get_state(), stock.physics.get_state())


@pytest.mark.parametrize("task", ["quadruped_walk", "quadruped_run"])
def test_quadruped_starts_yaw_only_from_stocks_random_draw(task):
    """Our orientation is stock's random quaternion with its x, y parts removed, renormalised."""
    yaws = []
    for seed in range(4):
        ours, stock = envs.make(task, seed=seed), stock_env(task, seed)
        ours.reset()
        stock.reset()
        w, x, y, z = ours.physics.named.data.qpos["root"][3:]
        assert x == 0.0 and y == 0.0 and w * w + z * z == pytest.approx(1.0)
        assert ours.physics.named.data.xmat["torso", "zz"] == pytest.approx(1.0)  # upright
        stock_quat = np.random.RandomState(seed).randn(4)  # what stock's Move draws first
        expected = np.array([stock_quat[0], 0, 0, stock_quat[3]]) / np.hypot(stock_quat[0], stock_quat[3])
        np.testing.assert_allclose(ours.physics.named.data.qpos["root"][3:], expected, rtol=0, atol=1e-15)
        assert ours.physics.data.ncon == 0  # dropped from the lowest non-contacting height, as stock
        yaws.append(2 * np.arctan2(z, w))
    assert len(set(np.round(yaws, 6))) == 4
