"""Safe, perturbable dm_control tasks (Real-World RL Suite constraints on stock dm_control).

>>> from deep import envs
>>> env = envs.make("walker_walk", perturbation={"torso_length": 0.45}, seed=0)
>>> obs, info = env.reset()
>>> obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
>>> info["cost"], info["constraint_value"]

The tasks are also registered with Gymnasium (``gymnasium.make("ramu/WalkerWalk-v0", ...)``) once
this package is imported. See ``docs/envs.md``.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping

import gymnasium

# dm_control probes GLFW at import; on a headless machine that only means "no window", never an error
# for stepping (rendering picks its backend from MUJOCO_GL), so the warning would only confuse users.
warnings.filterwarnings("ignore", message=r".*The DISPLAY environment variable is missing")

from deep.envs.env import SafeControlEnv  # noqa: E402  (after the warning filter)
from deep.envs.params import Parameter  # noqa: E402
from deep.envs.tasks import (  # noqa: E402
    EPISODE_STEPS,
    GRID_SIZE,
    PARAMETER_UNITS,
    SAFETY_BUDGET,
    TASKS,
    Constraint,
    ParameterRange,
    TaskSpec,
    TestPerturbation,
)

__all__ = [
    "EPISODE_STEPS",
    "GRID_SIZE",
    "PARAMETER_UNITS",
    "SAFETY_BUDGET",
    "TASKS",
    "Constraint",
    "Parameter",
    "ParameterRange",
    "SafeControlEnv",
    "TaskSpec",
    "TestPerturbation",
    "make",
]


def make(
    task: str,
    safety_coeff: float | None = None,
    perturbation: Mapping[str, float] | None = None,
    randomization: Mapping[str, tuple[float, float]] | None = None,
    seed: int | None = None,
    *,
    render_mode: str | None = None,
    cache_size: int = GRID_SIZE + 1,
) -> SafeControlEnv:
    """Returns the safe task ``task`` (a key of :data:`TASKS`) as a Gymnasium env.

    Args:
      task: "cartpole_swingup", "walker_walk", "walker_run", "quadruped_walk" or "quadruped_run".
      safety_coeff: c in [0, 1]; None for the paper's default. Smaller is a harder constraint.
      perturbation: fixed model parameters, e.g. ``{"torso_length": 0.45}``.
      randomization: parameters re-drawn uniformly at every reset, e.g.
        ``{"torso_length": (0.2, 0.4)}``, from the env's own seeded generator.
      seed: seed of the first reset (initial states and randomization draws).
      render_mode: None or "rgb_array" (needs an OpenGL backend, e.g. MUJOCO_GL=egl).
      cache_size: compiled models kept per env (default 22: the test grid plus the pristine model;
        ~12.6 MB each). Use 1 for continuous domain randomization, whose draws never repeat.

    Raises:
      ValueError: naming the argument, for an unknown task or parameter, c outside [0, 1], or a
        physically invalid value (length/mass/density <= 0, friction < 0), or cache_size < 1.
    """
    return SafeControlEnv(task, safety_coeff, perturbation, randomization, seed, render_mode, cache_size)


def _register() -> None:
    """Registers every task under its ``ramu/...-v0`` id (idempotent on re-import).

    ``max_episode_steps`` equals the env's own limit, so gymnasium's TimeLimit truncates at the same
    step and wrappers that read the spec (e.g. TimeAwareObservation) work.
    """
    for spec in TASKS.values():
        if spec.gym_id not in gymnasium.registry:
            gymnasium.register(
                spec.gym_id,
                entry_point="deep.envs.env:SafeControlEnv",
                kwargs={"task": spec.name},
                max_episode_steps=EPISODE_STEPS,
            )


_register()
