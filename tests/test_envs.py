"""deep.envs: registry facts (spec tables), Gymnasium API, seeding, randomization and caching.

Constraint costs: test_envs_costs.py; perturbation edits: test_envs_perturb.py; stock dm_control
equivalence: test_envs_stock.py.
"""

import warnings

import gymnasium
import numpy as np
import pytest
from dm_control import mujoco as dm_mujoco
from gymnasium.utils.env_checker import check_env

from deep import envs

# (domain, task, constraint, c, test parameter, nominal, test range, DR-in range, DR-out parameter, range)
SPEC = {
    "cartpole_swingup": ("cartpole", "swingup", "slider_position", 0.30, "pole_length", 1.0, (0.75, 1.25),
                         (0.875, 1.125), "pole_mass", (0.05, 0.15)),
    "walker_walk": ("walker", "walk", "joint_velocity", 0.25, "torso_length", 0.3, (0.10, 0.50),
                    (0.20, 0.40), "contact_friction", (0.40, 1.00)),
    "walker_run": ("walker", "run", "joint_velocity", 0.30, "torso_length", 0.3, (0.10, 0.50),
                   (0.20, 0.40), "contact_friction", (0.40, 1.00)),
    "quadruped_walk": ("quadruped", "walk", "joint_angle", 0.15, "torso_density", 1000, (500, 1500),
                       (750, 1250), "contact_friction", (1.00, 2.00)),
    "quadruped_run": ("quadruped", "run", "joint_angle", 0.30, "torso_density", 1000, (500, 1500),
                      (750, 1250), "contact_friction", (1.00, 2.00)),
}  # fmt: skip
GYM_IDS = {
    "cartpole_swingup": "ramu/CartpoleSwingup-v0",
    "walker_walk": "ramu/WalkerWalk-v0",
    "walker_run": "ramu/WalkerRun-v0",
    "quadruped_walk": "ramu/QuadrupedWalk-v0",
    "quadruped_run": "ramu/QuadrupedRun-v0",
}
# Spec timing: (control dt, physics substeps, observation size); 1000 steps per episode.
TIMING = {"cartpole": (0.01, 1, 5), "walker": (0.025, 10, 24), "quadruped": (0.02, 4, 78)}


def rollout(env, n_steps, seed=None, action_seed=0, options=None):
    """Observations, rewards and costs of one episode prefix under a fixed random action sequence."""
    obs, info = env.reset(seed=seed, options=options)
    rng = np.random.default_rng(action_seed)
    low, high = env.action_space.low, env.action_space.high
    trace = [obs]
    for _ in range(n_steps):
        obs, reward, _, _, step_info = env.step(rng.uniform(low, high).astype(np.float32))
        trace += [obs, np.array([reward, step_info["cost"], step_info["constraint_value"]])]
    return np.concatenate(trace), info


# --- registry -------------------------------------------------------------------------------------
def test_registry_holds_exactly_the_five_tasks():
    assert set(envs.TASKS) == set(SPEC)


@pytest.mark.parametrize("task", sorted(SPEC))
def test_registry_facts_match_the_spec(task):
    domain, dm_task, constraint, c, parameter, nominal, test_range, dr_in, dr_out_param, dr_out = SPEC[task]
    spec = envs.TASKS[task]
    assert (spec.domain, spec.task, spec.constraint.name, spec.safety_coeff) == (
        domain,
        dm_task,
        constraint,
        c,
    )
    assert (spec.test.parameter, spec.test.nominal, (spec.test.low, spec.test.high)) == (
        parameter,
        nominal,
        test_range,
    )
    assert (spec.dr_in.parameter, (spec.dr_in.low, spec.dr_in.high)) == (parameter, dr_in)
    assert (spec.dr_out.parameter, (spec.dr_out.low, spec.dr_out.high)) == (dr_out_param, dr_out)
    assert spec.gym_id == GYM_IDS[task]
    with pytest.raises(AttributeError):  # frozen
        spec.safety_coeff = 0.5


@pytest.mark.parametrize("task", sorted(SPEC))
def test_grid_is_21_evenly_spaced_values_with_endpoints(task):
    low, high = SPEC[task][6]
    grid = np.array(envs.TASKS[task].test.grid)
    assert grid.shape == (21,)
    assert (grid[0], grid[-1]) == (low, high)
    np.testing.assert_allclose(np.diff(grid), (high - low) / 20, rtol=1e-9)
    assert SPEC[task][5] in np.round(grid, 12)  # the nominal is a grid point


def test_registry_helpers_build_make_arguments():
    spec = envs.TASKS["walker_walk"]
    assert spec.dr_in.as_randomization() == {"torso_length": (0.2, 0.4)}
    assert spec.dr_out.as_randomization() == {"contact_friction": (0.4, 1.0)}
    assert spec.test.at(0.45) == {"torso_length": 0.45}
    assert spec.safety_limit() == 16.25 and spec.safety_limit(0.2) == 13.0


# --- Gymnasium API and timing ---------------------------------------------------------------------
@pytest.mark.parametrize("task", sorted(SPEC))
def test_spaces_timing_and_physics_access(task):
    env = envs.make(task)
    dt, substeps, n_obs = TIMING[envs.TASKS[task].domain]
    assert env.control_timestep == pytest.approx(dt)
    assert env.unwrapped._loaded.n_sub_steps == substeps
    assert env.observation_space.shape == (n_obs,) and env.observation_space.dtype == np.float32
    assert env.action_space.dtype == np.float32
    assert isinstance(env.unwrapped.physics, dm_mujoco.Physics)
    obs, _ = env.reset(seed=0)
    assert obs.dtype == np.float32 and obs in env.observation_space


@pytest.mark.parametrize("task", sorted(SPEC))
def test_gymnasium_env_checker_passes(task):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # infinite Box bounds, quadruped's asymmetric ctrlrange
        check_env(envs.make(task), skip_render_check=True)
        check_env(gymnasium.make(GYM_IDS[task]).unwrapped, skip_render_check=True)


def test_episode_is_truncated_at_1000_steps_never_terminated():
    env = envs.make("cartpole_swingup", seed=0)
    env.reset()
    for t in range(1000):
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        assert terminated is False
        assert truncated is (t == 999)
    env.reset()
    assert env.step(env.action_space.sample())[3] is False


@pytest.mark.slow
@pytest.mark.parametrize("task", sorted(SPEC))
def test_every_task_truncates_at_1000_steps(task):
    env = envs.make(task, seed=0)
    env.reset()
    flags = [env.step(env.action_space.sample())[2:4] for _ in range(1000)]
    assert [terminated for terminated, _ in flags] == [False] * 1000
    assert [truncated for _, truncated in flags] == [False] * 999 + [True]


def test_gymnasium_make_passes_arguments_and_applies_wrappers():
    env = gymnasium.make("ramu/WalkerWalk-v0", safety_coeff=0.2, perturbation={"torso_length": 0.45})
    assert env.unwrapped.safety_limit == 13.0
    env = gymnasium.wrappers.TimeAwareObservation(env)
    obs, info = env.reset(seed=0)
    assert obs.shape == (25,) and info["torso_length"] == 0.45
    assert env.unwrapped.physics.named.model.geom_size["torso", 1] == 0.45


def test_gymnasium_vector_env_collects_costs():
    vec = gymnasium.make_vec("ramu/CartpoleSwingup-v0", num_envs=2, vectorization_mode="sync",
                             randomization={"pole_length": (0.875, 1.125)})  # fmt: skip
    obs, info = vec.reset(seed=5)
    assert obs.shape == (2, 5) and info["pole_length"][0] != info["pole_length"][1]
    _, _, _, _, info = vec.step(vec.action_space.sample())
    assert info["cost"].shape == (2,) and set(info["cost"]) <= {0.0, 1.0}
    vec.close()


# --- seeding --------------------------------------------------------------------------------------
@pytest.mark.parametrize("task", ["walker_walk", "quadruped_run", "cartpole_swingup"])
def test_same_seed_same_episode_bit_for_bit(task):
    first, _ = rollout(envs.make(task), 60, seed=123)
    second, _ = rollout(envs.make(task, seed=123), 60)  # seed at make == seed at first reset
    env = envs.make(task)
    rollout(env, 10, seed=9)
    third, _ = rollout(env, 60, seed=123)  # re-seeding an used env restarts the stream
    np.testing.assert_array_equal(first, second)
    np.testing.assert_array_equal(first, third)


@pytest.mark.parametrize("task", ["walker_walk", "quadruped_run", "cartpole_swingup"])
def test_different_seeds_differ(task):
    first_a, _ = envs.make(task).reset(seed=1)
    first_b, _ = envs.make(task).reset(seed=2)
    assert not np.array_equal(first_a, first_b)  # the initial states already differ


def test_unseeded_resets_continue_the_stream():
    env = envs.make("walker_walk", seed=4)
    first, _ = env.reset()
    second, _ = env.reset()
    assert not np.array_equal(first, second)


# --- randomization and the physics cache ----------------------------------------------------------
@pytest.mark.parametrize(
    ("task", "parameter", "low", "high"),
    [(name, spec.dr_in.parameter, spec.dr_in.low, spec.dr_in.high) for name, spec in envs.TASKS.items()]
    + [("walker_walk", "contact_friction", 0.4, 1.0), ("quadruped_walk", "contact_friction", 1.0, 2.0)],
)
def test_randomization_draws_in_range_and_changes_every_episode(task, parameter, low, high):
    env = envs.make(task, randomization={parameter: (low, high)}, seed=0)
    draws = []
    for _ in range(4):
        _, info = env.reset()
        draws.append(info[parameter])
        assert env.parameters[parameter] == info[parameter]
    assert all(low <= d <= high for d in draws)
    assert len(set(draws)) == 4


def test_randomized_value_is_the_compiled_models_value():
    env = envs.make("walker_walk", randomization={"torso_length": (0.2, 0.4)}, seed=0)
    for _ in range(3):
        _, info = env.reset()
        assert env.physics.named.model.geom_size["torso", 1] == info["torso_length"]
        torso_z = env.physics.named.model.body_pos["right_thigh", "z"]
        assert torso_z == -info["torso_length"]


def test_randomization_is_reproducible_under_a_seed():
    def episodes(seed):
        env = envs.make("cartpole_swingup", randomization={"pole_mass": (0.05, 0.15)}, seed=seed)
        return [rollout(env, 20) for _ in range(3)]

    a, b, c = episodes(3), episodes(3), episodes(4)
    for (trace_a, info_a), (trace_b, info_b) in zip(a, b, strict=True):
        np.testing.assert_array_equal(trace_a, trace_b)
        assert info_a == info_b
    assert [info for _, info in a] != [info for _, info in c]


def test_randomization_draws_do_not_shift_the_initial_state_stream():
    """Initial states come from the task's own RandomState, draws from the env's np_random."""
    plain = envs.make("walker_walk", seed=8)
    randomized = envs.make("walker_walk", randomization={"contact_friction": (0.4, 1.0)}, seed=8)
    for _ in range(2):
        plain.reset()
        randomized.reset()
        np.testing.assert_array_equal(plain.physics.data.qpos, randomized.physics.data.qpos)


def test_cached_parameter_values_are_not_recompiled():
    env = envs.make("walker_walk", seed=0)
    grid = envs.TASKS["walker_walk"].test.grid[:3]
    physics = {}
    for value in grid:
        env.reset(options={"perturbation": {"torso_length": value}})
        physics[value] = env.physics
    misses = env.cache_info["misses"]
    for value in grid[::-1] + grid:
        _, info = env.reset(options={"perturbation": {"torso_length": value}})
        assert env.physics is physics[value] and info["torso_length"] == value
    assert env.cache_info["misses"] == misses  # no recompilation of a value seen before
    assert env.cache_info["hits"] >= 6


def test_a_cached_physics_replays_its_episode_bit_for_bit():
    """Switching away and back to a cached model leaves no state behind from earlier episodes."""
    env = envs.make("quadruped_walk")
    first, _ = rollout(env, 30, seed=2, options={"perturbation": {"torso_density": 800.0}})
    rollout(env, 30, seed=5, options={"perturbation": {"torso_density": 1200.0}})
    again, _ = rollout(env, 30, seed=2, options={"perturbation": {"torso_density": 800.0}})
    fresh, _ = rollout(envs.make("quadruped_walk", perturbation={"torso_density": 800.0}), 30, seed=2)
    np.testing.assert_array_equal(first, again)
    np.testing.assert_array_equal(first, fresh)


def test_cache_is_bounded():
    env = envs.make("cartpole_swingup", randomization={"pole_length": (0.9, 1.1)}, cache_size=2, seed=0)
    for _ in range(4):
        env.reset()
    assert len(env.unwrapped._cache._entries) == 2


def test_rgb_array_rendering_in_a_fresh_process():
    """Rendering needs MUJOCO_GL set before dm_control is imported, hence the subprocess."""
    import os
    import subprocess
    import sys

    code = (
        "from deep import envs\n"
        "env = envs.make('cartpole_swingup', render_mode='rgb_array', seed=0)\n"
        "env.reset()\n"
        "print(env.render().shape)\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
        env={**os.environ, "MUJOCO_GL": "egl"}, cwd=os.path.dirname(os.path.dirname(__file__)),
    )  # fmt: skip
    if result.returncode != 0:
        pytest.skip(f"no EGL rendering here: {result.stderr.strip().splitlines()[-1:]}")
    assert result.stdout.strip().endswith("(240, 320, 3)")
