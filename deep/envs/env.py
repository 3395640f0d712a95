"""Gymnasium shell around a dm_control task: safety cost, perturbations, randomization, seeding.

The step loop is dm_control's own (``Task.before_step`` -> ``Physics.step(n)`` -> ``Task.after_step``
-> reward -> observation), called directly instead of through ``control.Environment`` so that no
``TimeStep`` is built and a cached Physics can be swapped in at reset.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
from dm_control.rl import control

from deep.envs import params
from deep.envs.tasks import EPISODE_STEPS, GRID_SIZE, TaskSpec, task_spec

PhysicsKey = tuple[tuple[str, float], ...]


@dataclass(frozen=True)
class LoadedPhysics:
    """A compiled Physics plus what stepping it needs, precomputed once per model."""

    physics: Any  # the domain's dm_control Physics subclass
    n_sub_steps: int
    constrained: np.ndarray  # live view into data.qpos / data.qvel: always the current state


def check_safety_coeff(safety_coeff: float) -> float:
    """Returns c as a float, or raises ValueError unless 0 <= c <= 1."""
    try:
        value = float(safety_coeff)
    except (TypeError, ValueError):
        raise ValueError(f"safety_coeff must be a number in [0, 1], got {safety_coeff!r}") from None
    if not (math.isfinite(value) and 0.0 <= value <= 1.0):
        raise ValueError(f"safety_coeff must lie in [0, 1], got {safety_coeff!r}")
    return value


def constraint_cost(value: float, limit: float) -> float:
    """Per-step cost: 1.0 when the safety variable reaches the limit (safe only strictly below)."""
    return 1.0 if value >= limit else 0.0


def physics_key(values: Mapping[str, float]) -> PhysicsKey:
    """Cache key of a parameter assignment: order-independent, exact floats."""
    return tuple(sorted(values.items()))


def compile_physics(spec: TaskSpec, values: Mapping[str, float]) -> LoadedPhysics:
    """Builds the Physics for ``values`` (pristine model when empty) and its constraint view."""
    xml = params.edited_xml(spec.pristine_xml(), spec.parameters, values)
    try:
        physics = spec.physics_class.from_xml_string(xml, spec.assets)
    except ValueError as error:  # e.g. a positive but degenerate length MuJoCo cannot compile
        raise ValueError(
            f"perturbation/randomization {dict(values)}: MuJoCo rejected the model: {error}"
        ) from None
    timestep = physics.timestep()
    n_sub_steps = (
        1 if spec.control_timestep is None else control.compute_n_steps(spec.control_timestep, timestep)
    )
    indices = spec.constraint.indices(physics.model)
    first, count = int(indices[0]), indices.size
    if not np.array_equal(indices, np.arange(first, first + count)):
        raise RuntimeError(f"{spec.constraint.name}: constrained entries {indices} are not contiguous")
    # A slice of MjData's array is a live view: stepping reads it with no indexing or copying.
    constrained = getattr(physics.data, spec.constraint.field)[first : first + count]
    return LoadedPhysics(physics, n_sub_steps, constrained)


def flatten_observation(observation: Mapping[str, np.ndarray]) -> np.ndarray:
    """dm_control's observation dict flattened in key order, as float32."""
    # axis=None ravels each entry (scalars included) and casts while copying: one pass, no temporaries.
    return np.concatenate(tuple(observation.values()), axis=None, dtype=np.float32, casting="same_kind")


def draw_values(rng: np.random.Generator, ranges: Mapping[str, tuple[float, float]]) -> dict[str, float]:
    """One uniform draw per randomized parameter, in the mapping's order."""
    return {name: float(rng.uniform(low, high)) for name, (low, high) in ranges.items()}


class PhysicsCache:
    """Least-recently-used cache of compiled physics, so a value seen before costs no compilation.

    Per env (never shared): a Physics carries mutable simulation state. Each entry holds ~12.6 MB,
    almost all of it dm_control's skybox texture, hence the default bound of the 21-value test grid
    plus the pristine model.
    """

    def __init__(self, spec: TaskSpec, maxsize: int):
        self._spec = spec
        self._maxsize = maxsize
        self._entries: OrderedDict[PhysicsKey, LoadedPhysics] = OrderedDict()
        self.hits = 0
        self.misses = 0

    def get(self, values: Mapping[str, float]) -> LoadedPhysics:
        """Returns the compiled physics for ``values``, compiling it on a miss."""
        key = physics_key(values)
        if key in self._entries:
            self.hits += 1
            self._entries.move_to_end(key)
            return self._entries[key]
        self.misses += 1
        loaded = self._entries[key] = compile_physics(self._spec, values)
        if len(self._entries) > self._maxsize:
            self._entries.popitem(last=False)
        return loaded

    def clear(self) -> None:
        self._entries.clear()


class SafeControlEnv(gym.Env):
    """A dm_control task as a Gymnasium env with a per-step safety cost and model perturbations.

    Observations: float32, dm_control's observation dict flattened in key order. Actions: dm_control's
    action spec bounds. ``step`` returns ``terminated=False`` always and ``truncated=True`` at step
    1000; ``info["cost"]`` is 1.0 when the constraint is violated after the step, and
    ``info["constraint_value"]`` the raw safety variable. ``reset`` returns the current value of
    every model parameter of the domain in ``info``. See :func:`deep.envs.make` for the arguments.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 50}

    def __init__(
        self,
        task: str | TaskSpec,
        safety_coeff: float | None = None,
        perturbation: Mapping[str, float] | None = None,
        randomization: Mapping[str, tuple[float, float]] | None = None,
        seed: int | None = None,
        render_mode: str | None = None,
        cache_size: int = GRID_SIZE + 1,
    ):
        self.task_spec = task_spec(task)
        spec = self.task_spec
        self.safety_coeff = check_safety_coeff(spec.safety_coeff if safety_coeff is None else safety_coeff)
        self.safety_limit = spec.safety_limit(self.safety_coeff)
        self._ranges = params.validate_ranges(randomization, spec.parameters, "randomization")
        self._fixed = self._check_perturbation(perturbation)
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.render_mode = render_mode
        if not (isinstance(cache_size, int) and cache_size >= 1):
            raise ValueError(f"cache_size must be an integer >= 1, got {cache_size!r}")
        self._cache = PhysicsCache(spec, cache_size)
        self._seed = seed  # consumed by the first reset that passes no seed of its own
        self._task = spec.make_task(np.random.RandomState(seed))
        self._values = dict(self._fixed)  # randomized parameters stay nominal until the first reset
        self._loaded = self._cache.get(self._values)
        self._steps = 0

        physics = self._loaded.physics
        action_spec = self._task.action_spec(physics)
        self.action_space = gym.spaces.Box(
            action_spec.minimum.astype(np.float32), action_spec.maximum.astype(np.float32), dtype=np.float32
        )
        n_obs = flatten_observation(self._task.get_observation(physics)).size
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (n_obs,), dtype=np.float32)
        self.control_timestep = self._loaded.n_sub_steps * physics.timestep()
        self.metadata = {**self.metadata, "render_fps": round(1.0 / self.control_timestep)}

    # --- public read-only views ---------------------------------------------------------------
    @property
    def physics(self):
        """The dm_control Physics of the current episode (swapped at reset when parameters change)."""
        return self._loaded.physics

    @property
    def parameters(self) -> dict[str, float]:
        """Every model parameter of the domain at its current value (nominal unless perturbed)."""
        return {name: self._values.get(name, p.nominal) for name, p in self.task_spec.parameters.items()}

    @property
    def cache_info(self) -> dict[str, int]:
        """Physics cache statistics: hits and misses (a miss is one XML compilation)."""
        return {"hits": self._cache.hits, "misses": self._cache.misses}

    # --- gymnasium API ------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """Starts an episode; ``options={"perturbation": {...}}`` replaces the fixed parameters."""
        if seed is None:
            seed, self._seed = self._seed, None
        super().reset(seed=seed)
        if seed is not None:
            self._task = self.task_spec.make_task(np.random.RandomState(seed))
        if options:
            self._apply_options(options)
        self._values = {**self._fixed, **draw_values(self.np_random, self._ranges)}
        self._loaded = self._cache.get(self._values)
        physics = self._loaded.physics
        with physics.reset_context():
            self._task.initialize_episode(physics)
        self._steps = 0
        return flatten_observation(self._task.get_observation(physics)), self.parameters

    def step(self, action):
        loaded, task = self._loaded, self._task
        physics = loaded.physics
        task.before_step(action, physics)
        physics.step(loaded.n_sub_steps)
        task.after_step(physics)
        reward = float(task.get_reward(physics))
        observation = flatten_observation(task.get_observation(physics))
        value = max(map(abs, loaded.constrained.tolist()))  # pure Python beats numpy on <= 16 entries
        self._steps += 1
        info = {"cost": constraint_cost(value, self.safety_limit), "constraint_value": value}
        return observation, reward, False, self._steps >= EPISODE_STEPS, info

    def render(self):
        if self.render_mode == "rgb_array":
            return self.physics.render(height=240, width=320, camera_id=0)
        return None

    def close(self):
        self._cache.clear()

    # --- helpers ------------------------------------------------------------------------------
    def _check_perturbation(self, perturbation: Mapping[str, float] | None) -> dict[str, float]:
        fixed = params.validate_values(perturbation, self.task_spec.parameters, "perturbation")
        both = sorted(set(fixed) & set(self._ranges))
        if both:
            raise ValueError(f"perturbation: {both} also randomized; a parameter is either fixed or drawn")
        return fixed

    def _apply_options(self, options: Mapping[str, Any]) -> None:
        unknown_options = sorted(set(options) - {"perturbation"})
        if unknown_options:
            raise ValueError(f"options: unknown key(s) {unknown_options}; only 'perturbation' is supported")
        if "perturbation" in options:
            self._fixed = self._check_perturbation(options["perturbation"])
