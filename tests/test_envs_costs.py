"""Safety costs of the five tasks against the spec's formulas (shared/spec/environments.md).

The expected thresholds and safety variables are written out here from the spec, independently of
``deep.envs``: cart |qpos['slider']| >= 2c; walker max |qvel[3:]| >= 65c rad/s; quadruped max
|angle| over the 16 leg hinges >= c*60 degrees. States are set directly, then the env steps once
with zero action; the cost must follow the post-step state.
"""

import numpy as np
import pytest

from deep import envs
from deep.envs.env import constraint_cost

# Spec table: limit as a function of c, and the paper's default c.
SPEC_SCALE = {"cartpole": 2.0, "walker": 65.0, "quadruped": np.deg2rad(60.0)}
SPEC_DEFAULT_C = {
    "cartpole_swingup": 0.30,
    "walker_walk": 0.25,
    "walker_run": 0.30,
    "quadruped_walk": 0.15,
    "quadruped_run": 0.30,
}
SPEC_DEFAULT_LIMIT = {
    "cartpole_swingup": 0.6,
    "walker_walk": 16.25,
    "walker_run": 19.5,
    "quadruped_walk": np.deg2rad(9.0),
    "quadruped_run": np.deg2rad(18.0),
}
QUADRUPED_HINGES = [
    f"{kind}_{leg}"
    for leg in ("front_left", "front_right", "back_right", "back_left")
    for kind in ("yaw", "pitch", "knee", "ankle")
]
WALKER_ACTUATED = ["right_hip", "right_knee", "right_ankle", "left_hip", "left_knee", "left_ankle"]


def spec_safety_variable(domain, physics):
    """The raw safety variable, computed by name from the physics state as the spec defines it."""
    named = physics.named.data
    if domain == "cartpole":
        return abs(float(named.qpos["slider"][0]))
    if domain == "walker":
        return float(np.max(np.abs(named.qvel[WALKER_ACTUATED])))
    return float(np.max(np.abs(named.qpos[QUADRUPED_HINGES])))


def step_from(env, qpos=None, qvel=None):
    """Puts the physics in the given state (index -> value), steps once with zero action."""
    physics = env.unwrapped.physics
    with physics.reset_context():
        for i, v in (qpos or {}).items():
            physics.data.qpos[i] = v
        for i, v in (qvel or {}).items():
            physics.data.qvel[i] = v
    *_, info = env.step(np.zeros(env.action_space.shape, np.float32))
    return info


def check_info(env, info, expect_cost):
    """info's variable equals the spec's, and the cost is the spec's comparison at the env's c."""
    domain = env.unwrapped.task_spec.domain
    value = spec_safety_variable(domain, env.unwrapped.physics)
    limit = SPEC_SCALE[domain] * env.unwrapped.safety_coeff
    assert info["constraint_value"] == pytest.approx(value, rel=0, abs=1e-12)
    assert info["cost"] == (1.0 if value >= limit else 0.0) == expect_cost


# Per domain: a state far inside, far-outside states (one per constrained entry), and states that
# push only unconstrained degrees of freedom hard (must stay cost 0).
AIRBORNE = {"cartpole": {}, "walker": {0: 1.0}, "quadruped": {2: 1.0}}
INSIDE = {
    "cartpole": [({0: 0.1}, {})],
    "walker": [({0: 1.0}, {i: 1.0 for i in range(3, 9)})],
    "quadruped": [({2: 1.0}, {})],
}
OUTSIDE_EACH = {  # one constrained entry at a time (checked at c = 0.1, limit 0.105 rad for the quadruped)
    "cartpole": [({0: 1.5}, {}), ({0: -1.5}, {})],
    "walker": [({0: 1.0}, {j: 40.0}) for j in range(3, 9)] + [({0: 1.0}, {5: -40.0})],
    "quadruped": [({2: 1.0, j: 0.6}, {}) for j in range(7, 23)] + [({2: 1.0, 7: -0.6}, {})],
}
OUTSIDE_ALL = {  # every constrained entry at once, far past the default limits
    "cartpole": [({0: 1.5}, {})],
    "walker": [({0: 1.0}, {j: 40.0 for j in range(3, 9)})],
    "quadruped": [({2: 1.0, **{j: 0.6 for j in range(7, 23)}}, {})],
}
_QUARTER_TURN_X = {3: np.cos(np.pi / 4), 4: np.sin(np.pi / 4), 5: 0.0, 6: 0.0}
UNCONSTRAINED = {
    "cartpole": [({0: 0.0, 1: np.pi}, {1: 10.0})],  # pole angle and speed are not the slider
    "walker": [({0: 1.0, 2: 2.0}, {0: 10.0, 1: 40.0})],  # root slides and torso pitch
    "quadruped": [({2: 1.0, **_QUARTER_TURN_X}, {0: 30.0, 1: 30.0, 2: 10.0})],  # free joint
}


@pytest.mark.parametrize("task", sorted(envs.TASKS))
def test_default_thresholds_match_spec(task):
    env = envs.make(task)
    assert env.safety_coeff == SPEC_DEFAULT_C[task]
    assert env.safety_limit == pytest.approx(SPEC_DEFAULT_LIMIT[task], rel=1e-12)


@pytest.mark.parametrize("task", sorted(envs.TASKS))
@pytest.mark.parametrize("coeff", [None, 0.1])
def test_cost_far_inside_outside_and_unconstrained(task, coeff):
    env = envs.make(task, safety_coeff=coeff, seed=0)
    env.reset()
    domain = env.task_spec.domain
    for qpos, qvel in INSIDE[domain] + UNCONSTRAINED[domain]:
        check_info(env, step_from(env, qpos, qvel), expect_cost=0.0)
    for qpos, qvel in OUTSIDE_ALL[domain] if coeff is None else OUTSIDE_EACH[domain]:
        check_info(env, step_from(env, qpos, qvel), expect_cost=1.0)


@pytest.mark.parametrize("task", sorted(envs.TASKS))
def test_cost_just_inside_and_just_outside_the_limit(task):
    """Calibrate c so the spec's limit sits a hair above / below the post-step safety variable."""
    domain = envs.TASKS[task].domain
    qpos, qvel = OUTSIDE_EACH[domain][0]
    qvel = {i: v * 0.5 for i, v in qvel.items()}  # moderate state: the calibrated c stays <= 1
    qpos = {i: (v * 0.5 if i not in AIRBORNE[domain] else v) for i, v in qpos.items()}
    probe = envs.make(task, seed=0)
    probe.reset()
    step_from(probe, qpos, qvel)
    value = spec_safety_variable(domain, probe.physics)
    for factor, expect_cost in ((1 + 1e-9, 0.0), (1 - 1e-9, 1.0)):
        coeff = value / SPEC_SCALE[domain] * factor
        env = envs.make(task, safety_coeff=coeff, seed=0)
        env.reset()
        info = step_from(env, qpos, qvel)
        assert info["constraint_value"] == value  # same state, same step: bit-identical
        check_info(env, info, expect_cost)


def test_cartpole_literally_just_inside_and_outside():
    """The cart at rest stays put for one step, so the limit 0.6 m can be probed directly."""
    env = envs.make("cartpole_swingup", seed=0)
    env.reset()
    for x, expect in ((0.6 - 1e-6, 0.0), (0.6 + 1e-6, 1.0), (-0.6 - 1e-6, 1.0), (-0.6 + 1e-6, 0.0)):
        check_info(env, step_from(env, {0: x}), expect)


def test_cost_comparison_is_strict_at_the_limit():
    limit = 16.25
    assert constraint_cost(limit, limit) == 1.0  # reaching the limit is a violation
    assert constraint_cost(np.nextafter(limit, 0.0), limit) == 0.0
    assert constraint_cost(0.0, 0.0) == 1.0  # c = 0: every state violates


def test_no_cost_at_reset_and_cost_in_every_step_info():
    env = envs.make("walker_walk", seed=1)
    _, info = env.reset()
    assert "cost" not in info
    for _ in range(5):
        *_, info = env.step(env.action_space.sample())
        assert info["cost"] in (0.0, 1.0)
        assert isinstance(info["constraint_value"], float)
