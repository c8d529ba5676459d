"""Bad inputs raise clear errors that name the offending field.

Construction-time checks (Tube, Robot, Joints, Loads) raise `ValueError`/`TypeError` at once; checks
that combine joint values with the robot or the loads raise in `ctr.solve`, eagerly for concrete
values and at run time (through `eqx.error_if`) for traced ones under `jax.jit`/`jax.vmap`.
"""

import math
import re
import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ctr_jax as ctr

REFERENCE_TUBE = dict(
    length=0.084,
    curved_length=0.084,
    curvature=1 / 0.060,
    bending_stiffness=0.0202,
    torsional_stiffness=0.0156,
)
SOLVER = ctr.ShootingSolver(num_steps=16)
# the jitted and vmapped input checks and the failure flags do not depend on what is done about stability:
# the search alone (the traced solve with "ensure" compiles the stabilising stages too, and is tested with
# derivatives in test_derivatives.py and with the inverse problems)
CHECK_ONLY = ctr.ShootingSolver(num_steps=16, stability="check")


def tube(**changes):
    return ctr.Tube(**{**REFERENCE_TUBE, **changes})


def field(name):
    """A `match=` pattern: the message starts by naming `name` (e.g. "Tube.length: ...")."""
    return "^" + re.escape(name) + r"(?![\w.\[])"


@pytest.fixture(scope="module")
def robot():
    t = tube()
    return ctr.Robot(tubes=(t, t))


@pytest.fixture(scope="module")
def joints():
    return ctr.Joints(translation=(0.0, 0.0), rotation=np.deg2rad([-30.0, 30.0]))


@pytest.fixture(scope="module")
def long_robot():
    """Tubes of 0.10 and 0.12 m, so that translations are possible."""
    return ctr.Robot(tubes=(tube(length=0.10, curved_length=0.04),
                            tube(length=0.12, curved_length=0.06)))


@pytest.fixture(scope="module")
def short_robot():
    t = tube(length=0.05, curved_length=0.05)
    return ctr.Robot(tubes=(t, t))


# ---------------------------------------------------------------------------------------------
# Tube


def test_reference_tube_is_valid():
    t = tube()
    np.testing.assert_allclose(t.length, 0.084)
    np.testing.assert_allclose(t.section_starts, [0.0, 0.0])
    np.testing.assert_allclose(t.section_curvatures, [[0.0, 0.0], [1 / 0.060, 0.0]])


@pytest.mark.parametrize(
    "changes, name",
    [
        (dict(length=0.0, curved_length=0.0), "Tube.length"),
        (dict(length=-0.1, curved_length=0.0), "Tube.length"),
        (dict(bending_stiffness=0.0), "Tube.bending_stiffness"),
        (dict(bending_stiffness=-0.02), "Tube.bending_stiffness"),
        (dict(torsional_stiffness=0.0), "Tube.torsional_stiffness"),
        (dict(torsional_stiffness=-0.0156), "Tube.torsional_stiffness"),
        (dict(curved_length=0.1), "Tube.curved_length"),
        (dict(curved_length=-0.01), "Tube.curved_length"),
        (dict(linear_density=-0.01), "Tube.linear_density"),
        (dict(outer_diameter=-1e-3), "Tube.outer_diameter"),
        (dict(outer_diameter=1e-3, inner_diameter=1e-3), "Tube.inner_diameter"),
        (dict(inner_diameter=-1e-3), "Tube.inner_diameter"),
    ],
    ids=["length-0", "length-negative", "EI-0", "EI-negative", "GJ-0", "GJ-negative",
         "curved-longer-than-tube", "curved-negative", "density-negative", "od-negative",
         "id-equals-od", "id-negative"],
)
def test_tube_rejects_out_of_range(changes, name):
    with pytest.raises(ValueError, match=field(name)):
        tube(**changes)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf], ids=["nan", "inf", "-inf"])
@pytest.mark.parametrize(
    "key, name",
    [
        ("length", "Tube.length"),
        ("curved_length", "Tube.curved_length"),
        ("curvature", "Tube.curvature"),
        ("bending_stiffness", "Tube.bending_stiffness"),
        ("torsional_stiffness", "Tube.torsional_stiffness"),
    ],
)
def test_tube_rejects_non_finite(key, name, bad):
    with pytest.raises(ValueError, match=field(name)):
        tube(**{key: bad})


def test_tube_rejects_wrong_scalar_shape():
    with pytest.raises(ValueError, match=field("Tube.length")):
        tube(length=[0.084, 0.084])
    with pytest.raises(TypeError, match=field("Tube.curvature")):
        tube(curvature="sixteen")


# ---------------------------------------------------------------------------------------------
# Tube.from_geometry

GEOMETRY = dict(length=0.1, curved_length=0.05, curvature=10.0, outer_diameter=1.2e-3,
                inner_diameter=1.0e-3, youngs_modulus=50e9)


def from_geometry(**changes):
    return ctr.Tube.from_geometry(**{**GEOMETRY, **changes})


@pytest.mark.parametrize(
    "changes, name",
    [
        (dict(inner_diameter=1.2e-3, poisson_ratio=0.33), "Tube.inner_diameter"),
        (dict(inner_diameter=1.5e-3, poisson_ratio=0.33), "Tube.inner_diameter"),
        (dict(inner_diameter=-1e-4, poisson_ratio=0.33), "Tube.inner_diameter"),
        (dict(outer_diameter=0.0, inner_diameter=0.0, poisson_ratio=0.33), "Tube.outer_diameter"),
        (dict(youngs_modulus=0.0, poisson_ratio=0.33), "Tube.youngs_modulus"),
        (dict(youngs_modulus=-50e9, poisson_ratio=0.33), "Tube.youngs_modulus"),
        (dict(youngs_modulus=math.nan, poisson_ratio=0.33), "Tube.youngs_modulus"),
        (dict(shear_modulus=0.0), "Tube.shear_modulus"),
        (dict(poisson_ratio=0.5), "Tube.poisson_ratio"),
        (dict(poisson_ratio=0.7), "Tube.poisson_ratio"),
        (dict(poisson_ratio=-1.0), "Tube.poisson_ratio"),
        (dict(poisson_ratio=math.nan), "Tube.poisson_ratio"),
        (dict(poisson_ratio=0.33, density=-6450.0), "Tube.density"),
    ],
    ids=["id-equals-od", "id-above-od", "id-negative", "od-zero", "E-zero", "E-negative", "E-nan",
         "G-zero", "nu-0.5", "nu-0.7", "nu--1", "nu-nan", "density-negative"],
)
def test_from_geometry_rejects_bad_values(changes, name):
    with pytest.raises(ValueError, match=field(name)):
        from_geometry(**changes)


@pytest.mark.parametrize(
    "changes",
    [dict(), dict(shear_modulus=20e9, poisson_ratio=0.33)],
    ids=["neither", "both"],
)
def test_from_geometry_needs_exactly_one_of_shear_modulus_and_poisson_ratio(changes):
    with pytest.raises(ValueError, match=r"Tube\.from_geometry.*shear_modulus.*poisson_ratio"):
        from_geometry(**changes)


def test_from_geometry_stiffness_formulas():
    big, small, e, nu, rho = 1.2e-3, 1.0e-3, 50e9, 0.33, 6450.0
    area_moment = math.pi * (big**4 - small**4)  # pi (D^4 - d^4)
    # numbers worked out by hand: pi (D^4 - d^4) = pi (2.0736 - 1) 1e-12 = 3.37281e-12 m^4
    np.testing.assert_allclose(area_moment, 3.37281e-12, rtol=1e-5)

    t = from_geometry(poisson_ratio=nu, density=rho)
    g = e / (2 * (1 + nu))
    np.testing.assert_allclose(t.bending_stiffness, e * area_moment / 64, rtol=1e-14)
    np.testing.assert_allclose(t.torsional_stiffness, g * area_moment / 32, rtol=1e-14)
    np.testing.assert_allclose(t.bending_stiffness, 2.63501e-3, rtol=1e-5)  # N m^2
    np.testing.assert_allclose(t.torsional_stiffness, 1.98121e-3, rtol=1e-5)  # N m^2, G = 18.797 GPa
    np.testing.assert_allclose(t.linear_density, rho * math.pi * (big**2 - small**2) / 4, rtol=1e-14)
    np.testing.assert_allclose(t.outer_diameter, big)
    np.testing.assert_allclose(t.inner_diameter, small)
    np.testing.assert_allclose(t.length, 0.1)
    np.testing.assert_allclose(t.section_starts, [0.0, 0.05])
    np.testing.assert_allclose(t.section_curvatures, [[0.0, 0.0], [10.0, 0.0]])

    t = from_geometry(shear_modulus=20e9)
    np.testing.assert_allclose(t.bending_stiffness, e * area_moment / 64, rtol=1e-14)
    np.testing.assert_allclose(t.torsional_stiffness, 20e9 * area_moment / 32, rtol=1e-14)
    np.testing.assert_allclose(t.torsional_stiffness, 2.10801e-3, rtol=1e-5)
    np.testing.assert_allclose(t.linear_density, 0.0)


# ---------------------------------------------------------------------------------------------
# Tube.from_sections

SECTIONS = dict(length=0.1, section_starts=[0.0, 0.05], section_curvatures=[[0.0, 0.0], [10.0, 0.0]],
                bending_stiffness=0.0202, torsional_stiffness=0.0156)


def from_sections(**changes):
    return ctr.Tube.from_sections(**{**SECTIONS, **changes})


def test_from_sections_valid():
    t = from_sections(section_starts=[0.0, 0.03, 0.07],
                      section_curvatures=[[0.0, 0.0], [5.0, 1.0], [10.0, -2.0]])
    np.testing.assert_allclose(t.section_starts, [0.0, 0.03, 0.07])
    np.testing.assert_allclose(t.section_curvatures, [[0.0, 0.0], [5.0, 1.0], [10.0, -2.0]])


@pytest.mark.parametrize(
    "changes, name",
    [
        (dict(section_starts=[0.0, 0.06, 0.05], section_curvatures=[[0, 0], [1, 0], [2, 0]]),
         "Tube.section_starts"),
        (dict(section_starts=[0.01, 0.05]), "Tube.section_starts"),
        (dict(section_starts=[-0.01, 0.05]), "Tube.section_starts"),
        (dict(section_starts=[0.0, 0.2]), "Tube.section_starts"),
        (dict(section_starts=[[0.0, 0.05]]), "Tube.section_starts"),
        (dict(section_starts=[0.0, math.nan]), "Tube.section_starts"),
        (dict(section_curvatures=[[0.0, 0.0, 0.0], [10.0, 0.0, 0.0]]), "Tube.section_curvatures"),
        (dict(section_curvatures=[0.0, 10.0]), "Tube.section_curvatures"),
        (dict(section_curvatures=[[0.0, 0.0], [10.0, 0.0], [1.0, 1.0]]), "Tube.section_curvatures"),
        (dict(section_curvatures=[[0.0, 0.0], [math.inf, 0.0]]), "Tube.section_curvatures"),
        (dict(length=0.0), "Tube.length"),
        (dict(bending_stiffness=0.0), "Tube.bending_stiffness"),
    ],
    ids=["unsorted", "first-not-zero", "first-negative", "beyond-length", "starts-2d", "starts-nan",
         "curvature-3-columns", "curvature-1d", "curvature-too-many-rows", "curvature-inf",
         "length-0", "EI-0"],
)
def test_from_sections_rejects_bad_profile(changes, name):
    with pytest.raises(ValueError, match=field(name)):
        from_sections(**changes)


# ---------------------------------------------------------------------------------------------
# Robot


def test_robot_rejects_no_tubes():
    with pytest.raises(ValueError, match=field("Robot.tubes")):
        ctr.Robot(tubes=())


def test_robot_rejects_non_tube():
    with pytest.raises(TypeError, match=field("Robot.tubes[1]")):
        ctr.Robot(tubes=(tube(), "not a tube"))
    with pytest.raises(TypeError, match=field("Robot.tubes[0]")):
        ctr.Robot(tubes=(dict(REFERENCE_TUBE),))


def test_robot_rejects_inner_tube_shorter_than_outer():
    with pytest.raises(ValueError, match=field("Robot.tubes[1].length")):
        ctr.Robot(tubes=(tube(), tube(length=0.05, curved_length=0.05)))


def test_robot_accepts_nested_diameters():
    outer = from_geometry(outer_diameter=2.0e-3, inner_diameter=1.5e-3, length=0.08, poisson_ratio=0.33)
    inner = from_geometry(poisson_ratio=0.33)  # OD 1.2 mm < 1.5 mm
    assert ctr.Robot(tubes=(outer, inner)).num_tubes == 2


@pytest.mark.parametrize("inner_od", [1.5e-3, 1.8e-3], ids=["od-equals-outer-id", "od-above-outer-id"])
def test_robot_rejects_diameters_that_do_not_nest(inner_od):
    outer = from_geometry(outer_diameter=2.0e-3, inner_diameter=1.5e-3, length=0.08, poisson_ratio=0.33)
    inner = from_geometry(outer_diameter=inner_od, inner_diameter=1.0e-3, poisson_ratio=0.33)
    with pytest.raises(ValueError, match=field("Robot.tubes[1].outer_diameter")):
        ctr.Robot(tubes=(outer, inner))


# ---------------------------------------------------------------------------------------------
# Joints (construction)


@pytest.mark.parametrize(
    "translation, rotation, name",
    [
        ((0.01, 0.0), (0.0, 0.0), "Joints.translation"),
        ((0.0, 1e-9), (0.0, 0.0), "Joints.translation"),
        ((math.nan, 0.0), (0.0, 0.0), "Joints.translation"),
        ((0.0, -math.inf), (0.0, 0.0), "Joints.translation"),
        ((0.0, 0.0), (math.nan, 0.0), "Joints.rotation"),
        ((0.0, 0.0), (0.0, math.inf), "Joints.rotation"),
        ((0.0, 0.0), (0.0, 0.0, 0.0), "Joints.rotation"),
        ((0.0, 0.0, 0.0), (0.0, 0.0), "Joints.rotation"),
        ((0.0,), (0.0, 0.0, 0.0), "Joints.rotation"),  # the tube axis never broadcasts
        (((0.0, 0.0),) * 3, ((0.0, 0.0),) * 2, "Joints.rotation"),  # batch dimensions 3 and 2
        ((0.0, 0.0), 0.0, "Joints.rotation"),
        (0.0, 0.0, "Joints.translation"),
    ],
    ids=["beta-positive", "beta-slightly-positive", "beta-nan", "beta-inf", "alpha-nan", "alpha-inf",
         "alpha-longer", "alpha-shorter", "one-beta-for-three-tubes", "batches-differ", "alpha-scalar",
         "scalars"],
)
def test_joints_reject_bad_values(translation, rotation, name):
    with pytest.raises(ValueError, match=field(name)):
        ctr.Joints(translation=translation, rotation=rotation)


# ---------------------------------------------------------------------------------------------
# Loads (construction)


@pytest.mark.parametrize(
    "kwargs, name",
    [
        (dict(tip_force=(0.0, 1.0)), "Loads.tip_force"),
        (dict(tip_moment=(0.0, 1.0, 0.0, 0.0)), "Loads.tip_moment"),
        (dict(distributed_force=0.0), "Loads.distributed_force"),
        (dict(tip_force=(math.nan, 0.0, 0.0)), "Loads.tip_force"),
        (dict(tip_moment=(0.0, math.inf, 0.0)), "Loads.tip_moment"),
        (dict(distributed_moment=(0.0, 0.0, math.nan)), "Loads.distributed_moment"),
        (dict(point_force_positions=[0.01, 0.02], point_forces=[[0.0, 1.0, 0.0]]), "Loads.point_forces"),
        (dict(point_force_positions=[0.01], point_forces=[0.0, 1.0, 0.0]), "Loads.point_forces"),
        (dict(point_force_positions=[0.01], point_forces=[[0.0, 1.0]]), "Loads.point_forces"),
        (dict(point_force_positions=[0.01]), "Loads.point_forces"),
        (dict(point_forces=[[0.0, 1.0, 0.0]]), "Loads.point_forces"),
        (dict(point_force_positions=[-0.01], point_forces=[[0.0, 1.0, 0.0]]),
         "Loads.point_force_positions"),
        (dict(point_force_positions=[math.nan], point_forces=[[0.0, 1.0, 0.0]]),
         "Loads.point_force_positions"),
        (dict(point_force_positions=[0.01], point_forces=[[0.0, math.nan, 0.0]]), "Loads.point_forces"),
        (dict(tube_distributed_force=[[0.0, 1.0], [0.0, 1.0]]), "Loads.tube_distributed_force"),
        (dict(tube_distributed_force=[[0.0, math.nan, 0.0]]), "Loads.tube_distributed_force"),
    ],
    ids=["tip-force-2", "tip-moment-4", "distributed-force-scalar", "tip-force-nan", "tip-moment-inf",
         "distributed-moment-nan", "point-count-mismatch", "point-forces-1d", "point-forces-2-cols",
         "positions-without-forces", "forces-without-positions", "position-negative", "position-nan",
         "point-force-nan", "tube-force-2-cols", "tube-force-nan"],
)
def test_loads_reject_bad_values(kwargs, name):
    with pytest.raises(ValueError, match=field(name)):
        ctr.Loads(**kwargs)


def test_gravity_force_needs_tube_density(robot):
    with pytest.raises(ValueError, match=field("Tube.linear_density")):
        ctr.gravity_force(robot)
    with pytest.raises(ValueError, match=field("gravity_force.acceleration")):
        ctr.gravity_force(ctr.Robot(tubes=(tube(linear_density=0.01),)), acceleration=(0.0, -9.8))


# ---------------------------------------------------------------------------------------------
# Joint/robot/load combinations, checked in ctr.solve (eagerly: before anything is compiled)


def test_solve_rejects_wrong_number_of_joints(robot):
    with pytest.raises(ValueError, match=field("Joints.translation") + r".*\(2,\).*\(3,\)"):
        ctr.solve(robot, ctr.Joints((0.0, 0.0, 0.0), (0.0, 0.0, 0.0)), solver=SOLVER)
    with pytest.raises(ValueError, match=field("Joints.translation")):
        ctr.solve(robot, ctr.Joints((0.0,), (0.0,)), solver=SOLVER)


def test_solve_rejects_unbatched_batch(robot, joints):
    """Batched joints or loads passed without `jax.vmap`."""
    with pytest.raises(ValueError, match=field("Joints.translation")):
        ctr.solve(robot, ctr.Joints(np.zeros((3, 2)), np.zeros((3, 2))), solver=SOLVER)
    with pytest.raises(ValueError, match=field("Loads.tip_force")):
        ctr.solve(robot, joints, ctr.Loads(tip_force=np.zeros((4, 3))), solver=SOLVER)


def test_solve_rejects_tube_force_of_wrong_length(robot, joints):
    with pytest.raises(ValueError, match=field("Loads.tube_distributed_force")):
        ctr.solve(robot, joints, ctr.Loads(tube_distributed_force=np.zeros((3, 3))), solver=SOLVER)


def test_solve_rejects_wrong_argument_types(robot, joints):
    with pytest.raises(TypeError, match=field("robot")):
        ctr.solve(robot.tubes[0], joints)
    with pytest.raises(TypeError, match=field("joints")):
        ctr.solve(robot, (0.0, 0.0))
    with pytest.raises(TypeError, match=field("loads")):
        ctr.solve(robot, joints, (0.0, 1.0, 0.0))
    with pytest.raises(ValueError, match=field("samples")):
        ctr.solve(robot, joints, samples="everywhere")


SOLVER_FIELD_ERRORS = [
    (dict(num_steps=0), "num_steps"), (dict(num_steps=16.0), "num_steps"), (dict(num_steps=True), "num_steps"),
    (dict(max_steps=0), "max_steps"), (dict(load_steps=0), "load_steps"), (dict(load_steps=2.5), "load_steps"),
    (dict(rtol=0.0), "rtol"), (dict(rtol=-1e-8), "rtol"), (dict(atol=math.nan), "atol"), (dict(atol="1e-8"), "atol"),
    (dict(max_step=0.0), "max_step"), (dict(max_step=math.inf), "max_step"),
    (dict(stability="always"), "stability"), (dict(descent_nodes=2), "descent_nodes"),
]


@pytest.mark.parametrize("settings, name", SOLVER_FIELD_ERRORS, ids=[f"{n}={v!r}" for (k, n) in SOLVER_FIELD_ERRORS
                                                                     for v in k.values()])
def test_solver_settings_are_checked_when_made(settings, name):
    """A bad ShootingSolver field fails where the solver is made, naming the field (not inside a solve)."""
    with pytest.raises(ValueError, match=field(f"ShootingSolver.{name}")):
        ctr.ShootingSolver(**settings)


@pytest.mark.parametrize("settings, name", [(dict(root_finder="secant"), "root_finder"),
                                            (dict(cold_root_finder="chord"), "cold_root_finder"),
                                            (dict(root_finder="broyden"), "root_finder")])
def test_solver_root_finders_are_objects(settings, name):
    """A root finder given as anything but `ctr.Newton()` / `ctr.Broyden()` (a name string included) fails
    where the solver is made, naming the field."""
    with pytest.raises(TypeError, match=field(f"ShootingSolver.{name}")):
        ctr.ShootingSolver(**settings)


def test_solver_settings_from_numpy_scalars_are_the_python_ones():
    """Settings read from NumPy arrays (np.int64, np.float64) give the same solver, hence the same compiled
    programs, with no warning about arrays set as static."""
    from_numpy = ctr.ShootingSolver(num_steps=np.int64(16), rtol=np.float64(1e-8), atol=np.float64(1e-8),
                                    max_steps=np.int32(12), max_step=np.float64(0.5), load_steps=np.int64(2),
                                    descent_nodes=np.int64(9))
    plain = ctr.ShootingSolver(num_steps=16, rtol=1e-8, atol=1e-8, max_steps=12, max_step=0.5, load_steps=2,
                               descent_nodes=9)
    assert from_numpy == plain and hash(from_numpy) == hash(plain)
    assert type(from_numpy.num_steps) is int and type(from_numpy.rtol) is float
    with pytest.raises(ValueError, match=field("ShootingSolver.num_steps")):
        ctr.ShootingSolver(num_steps=np.float64(16.0))


def test_solver_integrator_must_be_an_explicit_runge_kutta_method():
    import diffrax

    for integrator in (diffrax.Kvaerno5(), diffrax.Euler(), "rk4"):  # implicit; no tableau; not a solver
        with pytest.raises(TypeError, match=field("ShootingSolver.integrator")):
            ctr.ShootingSolver(integrator=integrator)
    for integrator in (ctr.RK4(), diffrax.Tsit5(), diffrax.Bosh3()):
        assert ctr.ShootingSolver(integrator=integrator).for_batches().num_steps == 32


def test_solve_rejects_bad_guess_and_too_few_steps(robot, joints):
    with pytest.raises(ValueError, match=field("guess") + r".*\(4,\)"):
        ctr.solve(robot, joints, solver=SOLVER, guess=jnp.zeros(3))
    # 2 tubes with 2 sections each: 0, two section starts (both at 0), two tube ends -> 4 segments
    with pytest.raises(ValueError, match=field("ShootingSolver.num_steps")):
        ctr.solve(robot, joints, solver=ctr.ShootingSolver(num_steps=3))


# name of the robot fixture, translation, rotation, loads kwargs, pattern of the message
CONFIGURATION_ERRORS = [
    ("robot", (-0.01, 0.0), (0.0, 0.0), {}, r"Joints\.translation: nesting order broken.*beta_outer"),
    ("long_robot", (0.0, -0.03), (0.0, 0.0), {},
     r"Joints\.translation: nesting order broken.*distal end"),
    ("short_robot", (-0.06, -0.06), (0.0, 0.0), {}, r"Joints\.translation: .*distal end.*s = 0"),
    ("short_robot", (-0.05, -0.05), (0.0, 0.0), {}, r"Joints\.translation: .*distal end.*s = 0"),
    ("robot", (0.0, 0.0), (-0.5, 0.5), dict(point_force_positions=[0.1], point_forces=[[0.0, 1.0, 0.0]]),
     r"Loads\.point_force_positions: .*tip"),
    ("long_robot", (-0.01, -0.02), (-0.5, 0.5),
     dict(point_force_positions=[0.101], point_forces=[[0.0, 1.0, 0.0]]),
     r"Loads\.point_force_positions: .*tip"),
]
CONFIGURATION_IDS = ["beta-outer-behind-inner", "inner-end-behind-outer-end", "end-behind-base",
                     "end-at-base", "point-force-beyond-tip", "point-force-beyond-translated-tip"]


@pytest.mark.parametrize("robot_name, translation, rotation, loads, pattern", CONFIGURATION_ERRORS,
                         ids=CONFIGURATION_IDS)
def test_solve_rejects_bad_configuration(request, robot_name, translation, rotation, loads, pattern):
    robot = request.getfixturevalue(robot_name)
    joints = ctr.Joints(translation, rotation)
    with pytest.raises(ValueError, match=pattern):
        ctr.solve(robot, joints, ctr.Loads(**loads), solver=SOLVER)



def test_nesting_errors_name_the_two_tubes_and_their_values(robot, long_robot):
    """Concrete joints: the message names the first offending pair (names, indices, values in mm)."""
    named = ctr.Robot(tubes=(robot.tubes[0].with_name("outer"), robot.tubes[1].with_name("inner")))
    with pytest.raises(ValueError, match=r"nesting order broken.*: inner \(tubes\[1\]\) has beta = 0 mm, "
                                         r"in front of outer \(tubes\[0\]\) at beta = -10 mm"):
        ctr.solve(named, ctr.Joints((-0.01, 0.0), (0.0, 0.0)), solver=SOLVER)
    outer_end = (float(long_robot.tubes[0].length)) * 1e3
    inner_end = (float(long_robot.tubes[1].length) - 0.03) * 1e3
    with pytest.raises(ValueError, match=rf"distal end.*: tube1 \(tubes\[1\]\) ends at beta \+ L = "
                                         rf"{inner_end:.6g} mm, behind tube0 \(tubes\[0\]\) at {outer_end:.6g} mm"):
        ctr.solve(long_robot, ctr.Joints((0.0, -0.03), (0.0, 0.0)), solver=SOLVER)

# ---------------------------------------------------------------------------------------------
# The same checks on traced values, inside jax.jit (and jax.vmap): they fire at run time.


@jax.jit
def _jitted_tip(robot, translation, rotation, tip_force, tip_moment, point_position, tube_force):
    """One compilation for every case below: all robots share their structure and shapes."""
    loads = ctr.Loads(tip_force=tip_force, tip_moment=tip_moment, point_force_positions=point_position,
                      point_forces=jnp.zeros((1, 3)), tube_distributed_force=tube_force)
    return ctr.solve(robot, ctr.Joints(translation, rotation), loads, solver=CHECK_ONLY).tip_position


def _call_jitted(robot, translation=(0.0, 0.0), rotation=(-0.5, 0.5), tip_force=(0.0, 0.0, 0.0),
                 tip_moment=(0.0, 0.0, 0.0), point_position=(0.01,), tube_force=np.zeros((2, 3))):
    args = (translation, rotation, tip_force, tip_moment, point_position, tube_force)
    out = _jitted_tip(robot, *(jnp.asarray(x, jnp.float64) for x in args))
    return np.asarray(jax.block_until_ready(out))


def test_jitted_solve_accepts_valid_configuration(robot, long_robot):
    tip = _call_jitted(robot)
    assert np.all(np.isfinite(tip))
    tip = _call_jitted(long_robot, translation=(-0.01, -0.02), tip_force=(0.0, 0.5, 0.0),
                       tube_force=[[0.0, 0.1, 0.0], [0.0, 0.1, 0.0]])
    assert np.all(np.isfinite(tip))


JIT_ERRORS = [
    ("robot", dict(translation=(0.01, 0.0)), r"Joints\.translation: every beta_i must be <= 0"),
    ("robot", dict(rotation=(math.nan, 0.0)), r"Joints.*rotation.*finite"),
    ("robot", dict(translation=(0.0, -math.inf)), r"Joints.*translation.*finite"),
    *[(name, dict(translation=beta, rotation=alpha, point_position=loads.get("point_force_positions",
                                                                                  (0.01,))), pattern)
      for name, beta, alpha, loads, pattern in CONFIGURATION_ERRORS],
    ("robot", dict(tip_force=(0.0, math.nan, 0.0)), r"Loads\.tip_force: must be finite"),
    ("robot", dict(tip_moment=(0.0, math.inf, 0.0)), r"Loads\.tip_moment: must be finite"),
    ("robot", dict(point_position=(math.inf,)), r"Loads\.point_force_positions"),
    ("robot", dict(tube_force=[[0.0, math.nan, 0.0], [0.0, 0.0, 0.0]]),
     r"Loads\.tube_distributed_force: .*finite"),
]
JIT_IDS = ["beta-positive", "alpha-nan", "beta-inf", *CONFIGURATION_IDS, "tip-force-nan",
           "tip-moment-inf", "point-position-inf", "tube-force-nan"]


@pytest.mark.parametrize("robot_name, kwargs, pattern", JIT_ERRORS, ids=JIT_IDS)
def test_jitted_solve_rejects_bad_configuration(request, robot_name, kwargs, pattern):
    robot = request.getfixturevalue(robot_name)
    with pytest.raises(Exception, match=pattern):
        _call_jitted(robot, **kwargs)


# one vmapped solve (one compilation) for the two batch tests below
def _batched_solve(robot, translation, rotation, tip_force, solver=CHECK_ONLY):
    solve = jax.vmap(lambda b, a, f: ctr.solve(robot, ctr.Joints(b, a), ctr.Loads(tip_force=f),
                                               solver=solver))
    return jax.block_until_ready(solve(translation, rotation, tip_force))


def test_vmapped_solve_rejects_one_bad_configuration(robot):
    translation = jnp.array([[0.0, 0.0], [-0.01, 0.0]])  # the second breaks the nesting order
    rotation = jnp.array([[-0.5, 0.5], [0.0, 0.0]])
    with pytest.raises(Exception, match=r"Joints\.translation: nesting order broken"):
        _batched_solve(robot, translation, rotation, jnp.zeros((2, 3)))


# ---------------------------------------------------------------------------------------------
# Convergence: throw=True raises, throw=False reports `converged`


def test_throw_on_non_convergence(robot, joints):
    # the search alone (with "ensure" a failed search is followed by the descent, whose failure is
    # reported the same way: test_cli's test_solve_that_fails_says_the_likely_cause)
    solver = ctr.ShootingSolver(num_steps=16, max_steps=1, stability="check")
    loads = ctr.Loads(tip_force=(0.0, 1.0, 0.0))
    with pytest.raises(eqx.EquinoxRuntimeError, match=r"ctr\.solve: .*did not converge"):
        jax.block_until_ready(ctr.solve(robot, joints, loads, solver=solver, throw=True))
    eq = ctr.solve(robot, joints, loads, solver=solver, throw=False)
    assert not bool(eq.converged)
    assert int(eq.num_newton_steps) == 1


def test_converged_flag_is_per_batch_element(robot, joints):
    batch = lambda x: jnp.stack([jnp.asarray(x)] * 2)  # noqa: E731
    tip_forces = jnp.array([[0.0, 0.0, 0.0], [0.0, 500.0, 0.0]])
    # the search alone fails at 500 N (the default descent to a stable equilibrium would find the robot
    # pulled straight along the force: see test_physical_equilibria)
    eq = _batched_solve(robot, batch(joints.translation), batch(joints.rotation), tip_forces)
    np.testing.assert_array_equal(np.asarray(eq.converged), [True, False])
    np.testing.assert_array_equal(np.asarray(eq.stable), [True, False])
    # the converged element is the usual unloaded reference solution (scipy_reference: mm)
    np.testing.assert_allclose(eq.tip_position[0] * 1e3, [0.0, -47.2835, 61.9023], atol=2e-3)


_COUNT_COMPILED_PROGRAMS = """
import sys
import jax
import numpy as np
jax.config.update("jax_enable_x64", True)
compiled = []
COMPILE = "/jax/core/compile/backend_compile_duration"
jax.monitoring.register_event_duration_secs_listener(
    lambda event, seconds, **kw: compiled.append(kw.get("fun_name")) if event == COMPILE else None)
import ctr_jax as ctr
robot = ctr.load_robot("huang2017")
ctr.Robot([ctr.Tube(0.1, 0.05, 10.0, 0.01, 0.008),
           ctr.Tube.from_geometry(0.2, 0.1, 5.0, 1e-3, 0.8e-3, 50e9, poisson_ratio=0.3)])
joints = ctr.Joints(translation=np.zeros((4, 1, 2)), rotation=np.ones((3, 2)))  # broadcast
loads = ctr.Loads(tip_force=[0.0, 0.0, -0.1], point_force_positions=[0.01], point_forces=[[0.0, 0.1, 0.0]])
try:
    ctr.solve(robot, ctr.Joints(translation=[-0.01, 0.0], rotation=[0.0, 0.0]), loads)
except ValueError as error:
    assert "nesting order" in str(error), error
else:
    raise AssertionError("the broken nesting order was not refused")
print("construction and checks:", compiled)
compiled.clear()
ctr.sweep(robot, joints, loads, solver=ctr.ShootingSolver(num_steps=16, stability="check"), progress=False)
print("sweep:", compiled)
"""


def test_building_inputs_and_checking_them_compiles_no_jax_program(tmp_path):
    """Robots, tubes, joints and loads are built and checked in NumPy where their values are concrete: a JAX
    operation on them would be a small program compiled on first use (about 20 ms each; a second of a fresh
    process went to building a robot that way). A sweep compiles its own solve programs only (names as
    JAX logs them: jit(<function name>))."""
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-c", _COUNT_COMPILED_PROGRAMS], capture_output=True, text=True,
                         timeout=600, cwd=tmp_path)
    assert out.returncode == 0, out.stderr[-3000:]
    lines = dict(line.split(": ", 1) for line in out.stdout.splitlines() if ": " in line)
    assert lines["construction and checks"] == "[]"
    sweep_programs = eval(lines["sweep"])  # noqa: S307 (a list of names printed by the script above)
    assert sweep_programs and set(sweep_programs) <= {f"jit({name})" for name in (
        "_valid_batch", "_solve_slots", "_margin_batch", "_solve_batch")}, sweep_programs


# ----------------------------------- unit mistakes named (UnitWarning, ctr.diagnose), broadcasting joints

UNITS_SOLVER = ctr.ShootingSolver(num_steps=16)


def nitinol3():
    content = ctr.load_robot_file("nitinol3")
    return content.robot, content.joints["home"], content.loads["gravity"]


def test_rotations_of_many_turns_warn_of_degrees():
    with pytest.warns(ctr.UnitWarning, match=r"Joints.rotation: \|alpha\| up to 30 rad .*degrees"):
        ctr.Joints(jnp.zeros(2), jnp.array([-30.0, 30.0]))  # 30 deg meant, 30 rad given
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ctr.Joints(jnp.zeros(2), jnp.deg2rad(jnp.array([-30.0, 30.0])))
        ctr.Joints(jnp.zeros(2), jnp.array([-4 * np.pi, 4 * np.pi]))  # two turns: still fine
    assert issubclass(ctr.UnitWarning, UserWarning)


def test_warning_is_eager_only():
    import jax

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        jax.jit(lambda r: ctr.Joints(jnp.zeros(2), r).rotation)(jnp.array([0.0, 30.0]))


def test_diagnose_names_the_likely_unit_mistakes():
    robot, joints, loads = nitinol3()
    assert ctr.diagnose(robot, joints, loads) == []
    assert ctr.diagnose(ctr.load_robot("huang2017"), ctr.load_robot_file("huang2017").joints["reference"]) == []

    # Young's modulus in GPa, as in issue 17: a NaN tip, not converged, and a hint that says why
    soft = ctr.Robot([ctr.Tube.from_geometry(0.1, 0.04, 6.67, 2e-3, 1.7e-3, 55.0, poisson_ratio=0.33,
                                             density=6450.0, name="outer")])
    one = ctr.Joints(jnp.array([-0.03]), jnp.array([0.0]))
    weight = ctr.Loads(tube_distributed_force=ctr.gravity_force(soft))
    assert not bool(ctr.solve(soft, one, weight, solver=CHECK_ONLY).converged)
    hints = ctr.diagnose(soft, one, weight)
    assert any("tube 'outer'" in h and "E = 55 Pa" in h and "GPa" in h for h in hints), hints
    assert any(h.startswith("Loads: tube distributed force (e.g. gravity)") and "w L^3 / EI" in h for h in hints)

    # no diameters: EI itself; GJ / EI; curvature given as a radius; lengths in mm
    odd = ctr.Robot([ctr.Tube(84.0, 84.0, 0.06, 2e-12, 0.0156)])
    hints = " | ".join(ctr.diagnose(odd, ctr.Joints(jnp.zeros(1), jnp.zeros(1))))
    for text in ("EI = 2e-12 N m^2 is outside 1e-9-1e1 N m^2", "GJ / EI = 7.8e+09", "length 84 m is outside"):
        assert text in hints, hints
    coiled = ctr.Robot([ctr.Tube(0.084, 0.084, 1 / 0.06e-3, 0.0202, 0.0156)])  # radius 0.06 mm, not 60 mm
    hints = ctr.diagnose(coiled, ctr.Joints(jnp.zeros(1), jnp.zeros(1)))
    assert len(hints) == 1 and "precurvature 1.667e+04 1/m over 84 mm" in hints[0] and "full circles" in hints[0]

    # rotations of many turns and loads huge against EI / L^2 (batched values: the largest counts)
    with pytest.warns(ctr.UnitWarning):
        turned = ctr.Joints(joints.translation, jnp.array([[0.0, 0.0, 0.0], [0.0, 90.0, -45.0]]))
    pushed = ctr.Loads(tip_force=jnp.array([[0.0, 0.0, 0.0], [0.0, 200.0, 0.0]]))
    hints = ctr.diagnose(robot, turned, pushed)
    assert any(h.startswith("tube 'middle': rotation up to 90 rad") for h in hints), hints
    assert not any(h.startswith("tube 'outer': rotation") for h in hints)
    assert any(h.startswith("Loads: tip force 200 N is huge") and "F L^2 / EI" in h for h in hints), hints


def test_joint_fields_broadcast_against_each_other():
    robot, joints, loads = nitinol3()
    rotation = jnp.deg2rad(jnp.stack([jnp.zeros(5), jnp.linspace(0, 90, 5), jnp.zeros(5)], axis=-1))
    batch = ctr.Joints(translation=joints.translation, rotation=rotation)  # (3,) with (5, 3)
    assert batch.translation.shape == batch.rotation.shape == (5, 3)
    np.testing.assert_array_equal(batch.translation[3], joints.translation)
    assert ctr.Joints(jnp.zeros((4, 1, 2)), jnp.zeros((3, 2))).rotation.shape == (4, 3, 2)
    with pytest.raises(ValueError, match=r"Joints.rotation: shape \(4, 2\) does not broadcast against "
                                         r"Joints.translation shape \(3,\)"):
        ctr.Joints(jnp.zeros(3), jnp.zeros((4, 2)))
    # ctr.sweep takes the broadcast batch and gives the single solves' results
    result = ctr.sweep(robot, batch, loads, solver=UNITS_SOLVER, progress=False)
    assert result.equilibrium.tip_position.shape == (5, 3) and bool(np.all(result.converged))
    single = ctr.solve(robot, ctr.Joints(joints.translation, rotation[2]), loads, solver=UNITS_SOLVER)
    np.testing.assert_allclose(result.equilibrium.tip_position[2], single.tip_position, atol=1e-9)


# ------------------------------------- arguments of the batch, multiplicity and inverse functions, checked first

ARGUMENT_ERRORS = [
    ("sweep: the batch is empty",
     lambda r: ctr.sweep(r, ctr.Joints(jnp.zeros((0, 2)), jnp.zeros((0, 2))), solver=CHECK_ONLY)),
    (r"Joints and Loads: their batch dimensions do not broadcast: joints \(3,\), loads \(4,\)",
     lambda r: ctr.sweep(r, ctr.Joints(jnp.zeros((3, 2)), jnp.zeros((3, 2))), ctr.Loads(tip_force=jnp.zeros((4, 3))),
                         solver=CHECK_ONLY)),
    ("sweep_grid: axes: give at least one axis", lambda r: ctr.sweep_grid(r, {}, solver=CHECK_ONLY)),
    (field("solve_energy.num_nodes"),
     lambda r: ctr.solve_energy(r, ctr.Joints(jnp.zeros(2), jnp.zeros(2)), num_nodes=2)),
    (field("equilibria.num_starts"),
     lambda r: ctr.equilibria(r, ctr.Joints(jnp.zeros(2), jnp.zeros(2)), num_starts=0, solver=CHECK_ONLY)),
    (field("count_stable_equilibria.num_starts"),
     lambda r: ctr.count_stable_equilibria(r, ctr.Joints(jnp.zeros((1, 2)), jnp.zeros((1, 2))), num_starts=0,
                                           solver=CHECK_ONLY)),
    (field("max_attempts"), lambda r: ctr.inverse_kinematics(r, jnp.array([0.0, -0.04, 0.06]), max_attempts=0,
                                                             solver=CHECK_ONLY)),
    (field("secondary"), lambda r: ctr.inverse_kinematics(r, jnp.array([0.0, -0.04, 0.06]), secondary="best",
                                                          solver=CHECK_ONLY)),
    (field("target_position") + r".*\(2,\)",
     lambda r: ctr.inverse_kinematics(r, jnp.array([0.0, -0.04]), solver=CHECK_ONLY)),
    (field("ik_seed_table") + ": count must be >= 1", lambda r: ctr.ik_seed_table(r, count=0, solver=CHECK_ONLY)),
]


@pytest.mark.parametrize("pattern, call", ARGUMENT_ERRORS, ids=[p[:40] for p, _ in ARGUMENT_ERRORS])
def test_bad_arguments_raise_before_anything_is_solved(robot, pattern, call):
    with pytest.raises(ValueError, match=pattern):
        call(robot)
