"""Perturbations change exactly the intended model quantities (spec: XML edits table), and
invalid arguments raise ValueError naming the argument."""

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from lxml import etree

from deep import envs
from deep.envs import params

# Model fields that legitimately follow from a change of mass distribution or of geometry
# (MuJoCo derives inertias, subtree masses, inverse weights and bounding volumes at compile time).
MASS_DERIVED = {
    "body_mass", "body_inertia", "body_subtreemass", "body_invweight0", "dof_M0", "dof_invweight0",
    "tendon_invweight0", "actuator_acc0", "cam_poscom0", "light_poscom0",
}  # fmt: skip
GEOMETRY_DERIVED = MASS_DERIVED | {
    "body_ipos", "body_pos", "geom_pos", "geom_size", "geom_rbound", "geom_aabb", "bvh_aabb", "dof_length",
}  # fmt: skip
FRICTION_ONLY = {"geom_friction"}


def model_of(task, **kwargs):
    return envs.make(task, **kwargs).physics.model


def changed_fields(a, b):
    """Names of the numeric model arrays that differ between two compiled models of one domain."""
    names = []
    for name in dir(a.ptr):
        x = getattr(a.ptr, name, None)
        if isinstance(x, np.ndarray) and x.dtype != object and not np.array_equal(x, getattr(b.ptr, name)):
            names.append(name)
    assert a.opt.timestep == b.opt.timestep
    return set(names)


def changed_rows(a, b, field):
    """Row indices where ``field`` differs."""
    x, y = getattr(a, field), getattr(b, field)
    return set(np.flatnonzero(np.any(np.asarray(x != y).reshape(len(x), -1), axis=1)).tolist())


def test_pole_length_sets_pole_geometry_and_mass_l_over_10():
    base, model = (
        model_of("cartpole_swingup"),
        model_of("cartpole_swingup", perturbation={"pole_length": 0.8}),
    )
    pole_body, pole_geom = model.name2id("pole_1", "body"), model.name2id("pole_1", "geom")
    assert model.geom_size[pole_geom, 1] == pytest.approx(0.8 / 2)  # capsule half-length: fromto 0..L
    assert model.geom_pos[pole_geom, 2] == pytest.approx(0.8 / 2)
    assert model.geom_size[pole_geom, 0] == base.geom_size[pole_geom, 0]  # radius unchanged
    assert model.body_mass[pole_body] == pytest.approx(0.08)  # L / 10
    assert changed_rows(base, model, "body_mass") == {pole_body}
    assert changed_rows(base, model, "geom_size") == {pole_geom}
    assert changed_fields(base, model) <= GEOMETRY_DERIVED


def test_pole_mass_sets_only_the_pole_mass():
    base, model = model_of("cartpole_swingup"), model_of("cartpole_swingup", perturbation={"pole_mass": 0.13})
    pole_body = model.name2id("pole_1", "body")
    assert model.body_mass[pole_body] == pytest.approx(0.13)
    assert changed_rows(base, model, "body_mass") == {pole_body}
    assert changed_fields(base, model) <= MASS_DERIVED


def test_pole_mass_overrides_the_mass_implied_by_length():
    model = model_of("cartpole_swingup", perturbation={"pole_length": 1.2, "pole_mass": 0.05})
    geom, body = model.name2id("pole_1", "geom"), model.name2id("pole_1", "body")
    assert model.geom_size[geom, 1] == pytest.approx(0.6)
    assert model.body_mass[body] == pytest.approx(0.05)


def test_torso_length_sets_capsule_thighs_and_torso_mass():
    length = 0.45
    base, model = model_of("walker_walk"), model_of("walker_walk", perturbation={"torso_length": length})
    torso_geom, torso = model.name2id("torso", "geom"), model.name2id("torso", "body")
    np.testing.assert_allclose(model.geom_size[torso_geom, :2], [0.07, length])
    thighs = [model.name2id(name, "body") for name in ("right_thigh", "left_thigh")]
    np.testing.assert_allclose(model.body_pos[thighs], [[0, -0.05, -length], [0, 0.05, -length]])
    radius, density = 0.07, 1000.0  # capsule with MuJoCo's default density
    capsule_volume = np.pi * radius**2 * 2 * length + 4 / 3 * np.pi * radius**3
    assert model.body_mass[torso] == pytest.approx(density * capsule_volume, rel=1e-9)
    assert changed_rows(base, model, "body_mass") == {torso}
    assert changed_rows(base, model, "body_pos") == set(thighs)
    assert changed_rows(base, model, "geom_size") == {torso_geom}
    assert changed_fields(base, model) <= GEOMETRY_DERIVED


def test_walker_friction_is_every_geoms_friction_including_the_floor():
    base, model = model_of("walker_walk"), model_of("walker_walk", perturbation={"contact_friction": 0.45})
    np.testing.assert_allclose(model.geom_friction, np.tile([0.45, 0.1, 0.1], (model.ngeom, 1)))
    assert model.geom_friction[model.name2id("floor", "geom"), 0] == 0.45
    assert changed_fields(base, model) == FRICTION_ONLY


@pytest.mark.parametrize("density", [500.0, 1000.0, 1337.5])
def test_torso_density_scales_the_torso_mass(density):
    base = model_of("quadruped_walk")
    model = model_of("quadruped_walk", perturbation={"torso_density": density})
    torso = model.name2id("torso", "body")
    assert base.body_mass[torso] == pytest.approx(67.86, abs=5e-3)  # spec: 67.86 kg at 1000
    ellipsoid = 4 / 3 * np.pi * 0.3 * 0.27 * 0.2
    assert model.body_mass[torso] == pytest.approx(density * ellipsoid, rel=1e-9)
    assert model.body_mass[torso] / base.body_mass[torso] == pytest.approx(density / 1000, rel=1e-12)
    assert changed_rows(base, model, "body_mass") <= {torso}
    assert changed_fields(base, model) <= MASS_DERIVED


def test_quadruped_friction_sets_toes_and_floor():
    base = model_of("quadruped_run")
    model = model_of("quadruped_run", perturbation={"contact_friction": 1.8})
    toes = {
        model.name2id(f"toe_{leg}", "geom")
        for leg in ("front_left", "front_right", "back_right", "back_left")
    }
    floor = model.name2id("floor", "geom")
    for toe in toes:
        np.testing.assert_allclose(
            model.geom_friction[toe], [1.8, base.geom_friction[toe, 1], base.geom_friction[toe, 2]]
        )
    np.testing.assert_allclose(model.geom_friction[floor], [1.8, 0.1, 0.1])
    assert changed_rows(base, model, "geom_friction") == toes | {floor}
    assert changed_fields(base, model) == FRICTION_ONLY


@pytest.mark.parametrize(
    ("task", "values"),
    [
        ("cartpole_swingup", {"pole_length": 1.0, "pole_mass": 0.1}),
        ("walker_walk", {"torso_length": 0.3, "contact_friction": 0.7}),
        ("quadruped_walk", {"torso_density": 1000.0}),
    ],
)
def test_nominal_values_compile_to_the_pristine_model(task, values):
    assert changed_fields(model_of(task), model_of(task, perturbation=values)) == set()


def test_perturbation_changes_the_dynamics():
    """Same seed, same actions: a heavier quadruped torso gives a different trajectory."""

    def rollout(**kwargs):
        env = envs.make("quadruped_walk", seed=0, **kwargs)
        env.reset()
        return [env.step(np.full(12, 0.5, np.float32))[0] for _ in range(20)][-1]

    assert not np.array_equal(rollout(), rollout(perturbation={"torso_density": 1500.0}))


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        (
            {"task": "walker_walk", "perturbation": {"torso_length": 0.0}},
            r"perturbation: torso_length must be > 0",
        ),
        ({"task": "walker_walk", "perturbation": {"torso_length": -0.1}}, r"perturbation: torso_length"),
        ({"task": "cartpole_swingup", "perturbation": {"pole_length": -1}}, r"perturbation: pole_length"),
        ({"task": "cartpole_swingup", "perturbation": {"pole_mass": 0}}, r"perturbation: pole_mass"),
        ({"task": "quadruped_walk", "perturbation": {"torso_density": 0}}, r"perturbation: torso_density"),
        (
            {"task": "quadruped_walk", "perturbation": {"contact_friction": -0.01}},
            r"contact_friction must be >= 0",
        ),
        ({"task": "walker_walk", "perturbation": {"contact_friction": float("nan")}}, r"finite"),
        ({"task": "walker_walk", "perturbation": {"torso_density": 900}}, r"perturbation: unknown parameter"),
        ({"task": "walker_walk", "perturbation": {"torso_length": "long"}}, r"must be a number"),
        (
            {"task": "walker_walk", "randomization": {"torso_length": (0.4, 0.2)}},
            r"randomization: .*low <= high",
        ),
        (
            {"task": "walker_walk", "randomization": {"torso_length": (0.0, 0.2)}},
            r"randomization: torso_length",
        ),
        ({"task": "walker_walk", "randomization": {"torso_length": 0.3}}, r"randomization: .*\(low, high\)"),
        ({"task": "walker_walk", "randomization": {"pole_mass": (0.1, 0.2)}}, r"randomization: unknown"),
        (
            {
                "task": "walker_walk",
                "perturbation": {"torso_length": 0.3},
                "randomization": {"torso_length": (0.2, 0.4)},
            },
            r"either fixed or drawn",
        ),
        ({"task": "walker_walk", "safety_coeff": 1.5}, r"safety_coeff must lie in \[0, 1\]"),
        ({"task": "walker_walk", "safety_coeff": -0.01}, r"safety_coeff"),
        ({"task": "walker_walk", "safety_coeff": float("nan")}, r"safety_coeff"),
        ({"task": "walker_stand"}, r"task: unknown task 'walker_stand'"),
        ({"task": "cartpole_swingup", "perturbation": {"pole_length": 1e-12}}, r"MuJoCo rejected the model"),
        ({"task": "walker_walk", "cache_size": 0}, r"cache_size must be an integer >= 1"),
        ({"task": "walker_walk", "render_mode": "human"}, r"render_mode"),
    ],
)
def test_invalid_arguments_raise_value_error_naming_the_argument(kwargs, message):
    with pytest.raises(ValueError, match=message):
        envs.make(**kwargs)


def test_zero_friction_and_extreme_coefficients_are_valid():
    envs.make("walker_walk", perturbation={"contact_friction": 0.0}, safety_coeff=0.0)
    envs.make("quadruped_walk", randomization={"contact_friction": (0.0, 0.0)}, safety_coeff=1.0)


def test_invalid_perturbation_at_reset_raises():
    env = envs.make("walker_walk")
    with pytest.raises(ValueError, match="perturbation: torso_length"):
        env.reset(options={"perturbation": {"torso_length": -1.0}})
    with pytest.raises(ValueError, match="options: unknown"):
        env.reset(options={"gravity": 3})


@given(length=st.floats(1e-3, 10.0), friction=st.floats(0.0, 10.0))
def test_walker_xml_edits_write_exact_values(length, friction):
    """Pure XML level: the edited attributes hold the exact floats (no rounding on the way to MuJoCo)."""
    spec = envs.TASKS["walker_walk"]
    root = etree.fromstring(
        params.edited_xml(
            spec.pristine_xml(), spec.parameters, {"torso_length": length, "contact_friction": friction}
        )
    )
    assert root.find(".//geom[@name='torso']").get("size").split() == ["0.07", repr(length)]
    for thigh in ("right_thigh", "left_thigh"):
        assert float(root.find(f".//body[@name='{thigh}']").get("pos").split()[2]) == -length
    assert root.find("./default/geom").get("friction").split() == [repr(friction), ".1", ".1"]


POSITIVE_PARAMETERS = [
    ("walker_walk", "torso_length"),
    ("cartpole_swingup", "pole_length"),
    ("cartpole_swingup", "pole_mass"),
    ("quadruped_walk", "torso_density"),
]


@given(value=st.one_of(st.floats(max_value=0.0), st.just(float("inf")), st.just(float("nan"))))
def test_non_positive_or_non_finite_lengths_and_densities_are_rejected(value):
    for task, parameter in POSITIVE_PARAMETERS:
        with pytest.raises(ValueError, match=f"perturbation: {parameter}"):
            envs.TASKS[task].parameters[parameter].check(value, "perturbation")


@given(value=st.floats(max_value=-1e-300, allow_infinity=False))
def test_negative_friction_is_rejected(value):
    for task in ("walker_walk", "quadruped_walk"):
        with pytest.raises(ValueError, match="contact_friction must be >= 0"):
            envs.TASKS[task].parameters["contact_friction"].check(value, "perturbation")
