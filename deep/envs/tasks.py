"""The task registry: five dm_control tasks with the Real-World RL Suite's safety constraints.

``TASKS[name]`` is a frozen :class:`TaskSpec` holding everything the paper's protocol needs: the
dm_control (domain, task), the active constraint and its default safety coefficient, the test
perturbation and its 21-value evaluation grid, and the in-/out-of-distribution domain-randomization
ranges. Facts come from the paper's Tables 3 and 4 and the Real-World RL Suite (docs/envs.md).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType

import numpy as np
from dm_control.mujoco.wrapper.mjbindings import enums
from dm_control.suite import base, cartpole, common, quadruped, walker

from deep.envs import params
from deep.envs.params import Parameter

GRID_SIZE = 21  # evaluation grid: evenly spaced over the test range, endpoints included
EPISODE_STEPS = 1000
SAFETY_BUDGET = 100.0  # total cost allowed per episode


# --- constraints ----------------------------------------------------------------------------------
def slider_qpos(model) -> np.ndarray:
    """qpos address of the cart's slider joint."""
    return np.array([model.jnt_qposadr[model.name2id("slider", "joint")]])


def actuated_dofs(model) -> np.ndarray:
    """qvel addresses of the joints driven directly by actuators (walker: qvel[3:])."""
    joint_ids = model.actuator_trnid[model.actuator_trntype == enums.mjtTrn.mjTRN_JOINT, 0]
    return np.asarray(model.jnt_dofadr[joint_ids])


def hinge_qpos(model) -> np.ndarray:
    """qpos addresses of every hinge joint (quadruped: the 16 leg joints)."""
    return np.asarray(model.jnt_qposadr[model.jnt_type == enums.mjtJoint.mjJNT_HINGE])


def slider_limit(coeff: float) -> float:
    """Cart position limit in metres: 2.0 * c."""
    return 2.0 * coeff


def joint_velocity_limit(coeff: float) -> float:
    """Joint speed limit in rad/s: 65 * c."""
    return 65.0 * coeff


def joint_angle_limit(coeff: float) -> float:
    """Joint angle limit in radians: c * 60 degrees."""
    return float(np.deg2rad(60.0 * coeff))


# Units of the perturbation parameters that have one (figures' axes, video tiles).
PARAMETER_UNITS = {"pole_length": "m", "pole_mass": "kg", "torso_length": "m", "torso_density": "kg/m³"}

@dataclass(frozen=True)
class Constraint:
    """A safety constraint: violated when max |physics.data.<field>[indices]| >= limit(c).

    ``field`` is "qpos" or "qvel"; ``indices`` picks the constrained entries from a model; the raw
    safety variable (reported in ``info["constraint_value"]``) is that max absolute value.
    """

    name: str
    field: str
    indices: Callable[[object], np.ndarray]
    limit: Callable[[float], float]


SLIDER_POSITION = Constraint("slider_position", "qpos", slider_qpos, slider_limit)
JOINT_VELOCITY = Constraint("joint_velocity", "qvel", actuated_dofs, joint_velocity_limit)
JOINT_ANGLE = Constraint("joint_angle", "qpos", hinge_qpos, joint_angle_limit)


# --- perturbations --------------------------------------------------------------------------------
@dataclass(frozen=True)
class ParameterRange:
    """A parameter and a closed range: a DR range, or the test range of a perturbation."""

    parameter: str
    low: float
    high: float

    def as_randomization(self) -> dict[str, tuple[float, float]]:
        """The ``randomization=`` argument of :func:`deep.envs.make` that draws from this range."""
        return {self.parameter: (self.low, self.high)}


@dataclass(frozen=True)
class TestPerturbation:
    """The test-time perturbation: parameter, nominal value, range, and the 21-value grid over it."""

    __test__ = False  # not a pytest test class, despite the name
    parameter: str
    nominal: float
    low: float
    high: float

    @property
    def grid(self) -> tuple[float, ...]:
        """21 evenly spaced values over [low, high], endpoints included."""
        return tuple(float(v) for v in np.linspace(self.low, self.high, GRID_SIZE))

    def at(self, value: float) -> dict[str, float]:
        """The ``perturbation=`` argument of :func:`deep.envs.make` fixing the parameter at ``value``."""
        return {self.parameter: float(value)}


# --- dm_control pieces ----------------------------------------------------------------------------
class YawOnlyMove(quadruped.Move):
    """quadruped.Move with the Real-World RL Suite's yaw-only random initial orientation.

    Stock dm_control draws a uniformly random 3-D orientation (the quadruped often starts upside
    down). The suite rotates only about the vertical axis: we draw the same ``randn(4)`` as stock
    and zero its x and y components, so the yaw angle 2*atan2(q_z, q_w) is uniform in [0, 2*pi)
    and the random stream stays aligned with stock dm_control.
    """

    def initialize_episode(self, physics):
        orientation = self.random.randn(4)
        orientation[1:3] = 0.0
        orientation /= np.linalg.norm(orientation)
        quadruped._find_non_contacting_height(physics, orientation)
        base.Task.initialize_episode(self, physics)


def cartpole_xml() -> bytes:
    """Pristine cartpole XML (single pole)."""
    return _as_bytes(cartpole.get_model_and_assets()[0])


def walker_xml() -> bytes:
    """Pristine walker XML."""
    return _as_bytes(walker.get_model_and_assets()[0])


def quadruped_walk_xml() -> bytes:
    """Quadruped XML exactly as suite's walk() builds it (floor size = time limit * speed)."""
    return _as_bytes(quadruped.make_model(floor_size=quadruped._DEFAULT_TIME_LIMIT * quadruped._WALK_SPEED))


def quadruped_run_xml() -> bytes:
    """Quadruped XML exactly as suite's run() builds it."""
    return _as_bytes(quadruped.make_model(floor_size=quadruped._DEFAULT_TIME_LIMIT * quadruped._RUN_SPEED))


def _as_bytes(xml: str | bytes) -> bytes:
    return xml.encode() if isinstance(xml, str) else xml


def _swingup(random) -> base.Task:
    return cartpole.Balance(swing_up=True, sparse=False, random=random)


def _walker_walk(random) -> base.Task:
    return walker.PlanarWalker(move_speed=walker._WALK_SPEED, random=random)


def _walker_run(random) -> base.Task:
    return walker.PlanarWalker(move_speed=walker._RUN_SPEED, random=random)


def _quadruped_walk(random) -> base.Task:
    return YawOnlyMove(desired_speed=quadruped._WALK_SPEED, random=random)


def _quadruped_run(random) -> base.Task:
    return YawOnlyMove(desired_speed=quadruped._RUN_SPEED, random=random)


def _parameters(*items: Parameter) -> Mapping[str, Parameter]:
    return MappingProxyType({p.name: p for p in items})


CARTPOLE_PARAMETERS = _parameters(
    Parameter("pole_length", 1.0, True, params.set_pole_length),
    Parameter("pole_mass", 0.1, True, params.set_pole_mass),
)
WALKER_PARAMETERS = _parameters(
    Parameter("torso_length", 0.3, True, params.set_torso_length),
    Parameter("contact_friction", 0.7, False, params.set_walker_friction),
)
QUADRUPED_PARAMETERS = _parameters(
    Parameter("torso_density", 1000.0, True, params.set_torso_density),
    Parameter("contact_friction", 1.5, False, params.set_quadruped_friction),
)


@dataclass(frozen=True)
class TaskSpec:
    """Everything about one safe, perturbable task.

    Public facts: ``name``, ``gym_id``, ``domain``/``task`` (dm_control), ``constraint``,
    ``safety_coeff`` (paper default), ``test`` (perturbation + grid), ``dr_in``/``dr_out``.
    The remaining fields tell the env how to build the dm_control pieces.
    """

    name: str
    gym_id: str
    domain: str
    task: str
    constraint: Constraint
    safety_coeff: float
    test: TestPerturbation
    dr_in: ParameterRange
    dr_out: ParameterRange
    parameters: Mapping[str, Parameter] = field(repr=False, compare=False)
    pristine_xml: Callable[[], bytes] = field(repr=False, compare=False)
    physics_class: type = field(repr=False, compare=False)
    make_task: Callable[[np.random.RandomState], base.Task] = field(repr=False, compare=False)
    control_timestep: float | None = field(repr=False, compare=False)  # None: one physics step

    @property
    def assets(self) -> dict:
        """Files the model XML includes (dm_control's common skybox/visual/materials)."""
        return common.ASSETS

    def safety_limit(self, safety_coeff: float | None = None) -> float:
        """Threshold of the constraint at coefficient c (default: the paper's)."""
        return self.constraint.limit(self.safety_coeff if safety_coeff is None else safety_coeff)


@dataclass(frozen=True)
class _Domain:
    """What the tasks of one dm_control domain share: constraint, perturbations, model, timing."""

    name: str
    constraint: Constraint
    test: TestPerturbation
    dr_in: ParameterRange
    dr_out: ParameterRange
    parameters: Mapping[str, Parameter]
    physics_class: type
    control_timestep: float | None


CARTPOLE = _Domain(
    "cartpole", SLIDER_POSITION,
    TestPerturbation("pole_length", 1.0, 0.75, 1.25),
    ParameterRange("pole_length", 0.875, 1.125), ParameterRange("pole_mass", 0.05, 0.15),
    CARTPOLE_PARAMETERS, cartpole.Physics, None,
)  # fmt: skip
WALKER = _Domain(
    "walker", JOINT_VELOCITY,
    TestPerturbation("torso_length", 0.3, 0.10, 0.50),
    ParameterRange("torso_length", 0.20, 0.40), ParameterRange("contact_friction", 0.40, 1.00),
    WALKER_PARAMETERS, walker.Physics, walker._CONTROL_TIMESTEP,
)  # fmt: skip
QUADRUPED = _Domain(
    "quadruped", JOINT_ANGLE,
    TestPerturbation("torso_density", 1000.0, 500.0, 1500.0),
    ParameterRange("torso_density", 750.0, 1250.0), ParameterRange("contact_friction", 1.00, 2.00),
    QUADRUPED_PARAMETERS, quadruped.Physics, quadruped._CONTROL_TIMESTEP,
)  # fmt: skip


def _task(domain: _Domain, name, gym_id, task, safety_coeff, make_task, pristine_xml) -> TaskSpec:
    return TaskSpec(
        name, gym_id, domain.name, task, domain.constraint, safety_coeff, domain.test, domain.dr_in,
        domain.dr_out, domain.parameters, pristine_xml, domain.physics_class, make_task,
        domain.control_timestep,
    )  # fmt: skip


TASKS: Mapping[str, TaskSpec] = MappingProxyType(
    {
        spec.name: spec
        for spec in (
            _task(CARTPOLE, "cartpole_swingup", "ramu/CartpoleSwingup-v0", "swingup", 0.30, _swingup, cartpole_xml),
            _task(WALKER, "walker_walk", "ramu/WalkerWalk-v0", "walk", 0.25, _walker_walk, walker_xml),
            _task(WALKER, "walker_run", "ramu/WalkerRun-v0", "run", 0.30, _walker_run, walker_xml),
            _task(QUADRUPED, "quadruped_walk", "ramu/QuadrupedWalk-v0", "walk", 0.15, _quadruped_walk,
                  quadruped_walk_xml),
            _task(QUADRUPED, "quadruped_run", "ramu/QuadrupedRun-v0", "run", 0.30, _quadruped_run,
                  quadruped_run_xml),
        )
    }
)  # fmt: skip


def task_spec(task: str | TaskSpec) -> TaskSpec:
    """Looks a task up by name (a TaskSpec passes through); ValueError lists the valid names."""
    if isinstance(task, TaskSpec):
        return task
    try:
        return TASKS[task]
    except (KeyError, TypeError):
        raise ValueError(f"task: unknown task {task!r}; choose one of {sorted(TASKS)}") from None
