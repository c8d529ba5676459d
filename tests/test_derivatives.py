"""Tip Jacobian, compliance and stiffness (analytic cases, reciprocity, finite differences), and
derivatives with respect to geometric and material parameters through `Tube.from_geometry`."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ctr_jax as ctr
from helpers import joints_deg, reference_robot, solver, three_tube_robot

TIGHT = solver(48, 1e-13)
EI, GJ, L = 0.02, 0.015, 0.1


def straight_cantilever():
    tube = ctr.Tube(length=L, curved_length=0.0, curvature=0.0, bending_stiffness=EI, torsional_stiffness=GJ)
    return ctr.Robot(tubes=(tube,)), ctr.Joints(jnp.array([0.0]), jnp.array([0.3]))


def test_straight_cantilever_compliance_is_the_beam_formula():
    robot, joints = straight_cantilever()
    c = np.asarray(ctr.compliance(robot, joints, solver=TIGHT))
    lateral, coupling, bending, torsion = L**3 / (3 * EI), L**2 / (2 * EI), L / EI, L / GJ
    expected = np.zeros((6, 6))
    expected[0, 0] = expected[1, 1] = lateral
    # a force along +y turns the tangent toward +y: a rotation about -x (and reciprocally)
    expected[0, 4] = expected[4, 0] = coupling
    expected[1, 3] = expected[3, 1] = -coupling
    expected[3, 3] = expected[4, 4] = bending
    expected[5, 5] = torsion  # axial translation: zero, inextensible
    np.testing.assert_allclose(c, expected, atol=1e-9 * lateral)
    # the axial direction makes it singular: no stiffness
    assert np.all(np.isnan(np.asarray(ctr.stiffness(robot, joints, solver=TIGHT))))


def central_difference(fn, x, step):
    columns = []
    for k in range(x.shape[0]):
        e = np.zeros(x.shape[0])
        e[k] = step
        columns.append((np.asarray(fn(x + e)) - np.asarray(fn(x - e))) / (2 * step))
    return np.stack(columns, axis=-1)


def rotation_vector(rotation_new, rotation):
    """Rotation vector of R_new R^T (small)."""
    w = rotation_new @ rotation.T
    return 0.5 * np.array([w[2, 1] - w[1, 2], w[0, 2] - w[2, 0], w[1, 0] - w[0, 1]])


def two_tube_robot():
    inner = ctr.Tube(length=0.11, curved_length=0.06, curvature=1 / 0.05, bending_stiffness=0.008,
                     torsional_stiffness=0.006)
    return ctr.Robot(tubes=(reference_robot().tubes[0], inner))


# translations away from 0 so that central differences stay admissible and transmissions twist; stable
# equilibria (margin ~1), so that every perturbed solve stays on the branch (the 3-tube configuration at
# (0, 120, -100) deg, used here before, is an unstable root: test_stability documents it)
CASES = [
    ("two-tube", two_tube_robot, (-0.005, -0.02), (-30.0, 50.0), (0.5, 1.0, -0.3)),
    ("three-tube", three_tube_robot, (-0.003, -0.02, -0.045), (0.0, 60.0, -50.0), (0.2, -0.3, 0.1)),
]


@pytest.mark.parametrize("name, make_robot, translation, rotation_deg, force", CASES, ids=[c[0] for c in CASES])
def test_jacobian_matches_finite_differences(name, make_robot, translation, rotation_deg, force):
    robot = make_robot()
    joints = joints_deg(translation, rotation_deg)
    loads = ctr.Loads(tip_force=jnp.asarray(force))
    n = robot.num_tubes
    jac = np.asarray(ctr.jacobian(robot, joints, loads, solver=TIGHT))
    # eager solves: concrete inputs run the search-and-test program that ctr.jacobian's first solve compiled
    # (a jitted solve would compile the energy descent into a program of its own)
    def solve(q):
        return ctr.solve(robot, ctr.Joints(q[:n], q[n:]), loads, solver=TIGHT, samples="tip")

    q0 = np.concatenate([np.asarray(joints.translation), np.asarray(joints.rotation)])
    base = solve(jnp.asarray(q0))
    step = 1e-6
    fd_position = central_difference(lambda q: solve(jnp.asarray(q)).tip_position, q0, step)
    fd_rotation = central_difference(
        lambda q: rotation_vector(np.asarray(solve(jnp.asarray(q)).tip_rotation), np.asarray(base.tip_rotation)),
        q0, step)
    expected = np.concatenate([fd_position, fd_rotation])
    scale = np.max(np.abs(expected), axis=0, keepdims=True)
    assert np.max(np.abs(jac - expected) / scale) < 1e-5
    # warm-started (a control loop's previous equilibrium, here slightly off the root): the same Jacobian
    near = base.shooting_unknowns * 1.01
    warm = np.asarray(ctr.jacobian(robot, joints, loads, solver=TIGHT, guess=near))
    np.testing.assert_allclose(warm, jac, rtol=1e-8, atol=1e-10 * np.max(np.abs(jac)))


def test_rotating_all_tubes_together_is_a_rigid_rotation_about_z():
    robot = reference_robot()
    joints = joints_deg((0.0, 0.0), (-30.0, 50.0))
    eq = ctr.solve(robot, joints, solver=TIGHT)
    jac = np.asarray(ctr.jacobian(robot, joints, solver=TIGHT))
    together = jac[:, 2] + jac[:, 3]  # delta alpha_1 = delta alpha_2
    p = np.asarray(eq.tip_position)
    np.testing.assert_allclose(together, np.concatenate([np.cross([0, 0, 1.0], p), [0, 0, 1.0]]), atol=1e-10)


@pytest.mark.parametrize("name, make_robot, translation, rotation_deg, force", CASES, ids=[c[0] for c in CASES])
def test_compliance_matches_finite_differences_and_is_reciprocal(name, make_robot, translation, rotation_deg,
                                                                 force):
    robot = make_robot()
    joints = joints_deg(translation, rotation_deg)
    loads = ctr.Loads(tip_force=jnp.asarray(force))
    c = np.asarray(ctr.compliance(robot, joints, loads, solver=TIGHT))

    def solve(wrench):  # eager, as above
        changed = eqx.tree_at(lambda x: (x.tip_force, x.tip_moment), loads,
                              (loads.tip_force + wrench[:3], wrench[3:]))
        return ctr.solve(robot, joints, changed, solver=TIGHT, samples="tip")

    base = solve(jnp.zeros(6))
    steps = np.array([1e-4] * 3 + [1e-6] * 3)
    columns = []
    for k in range(6):
        e = np.zeros(6)
        e[k] = steps[k]
        plus, minus = solve(jnp.asarray(e)), solve(jnp.asarray(-e))
        dp = (np.asarray(plus.tip_position) - np.asarray(minus.tip_position)) / (2 * steps[k])
        dphi = (rotation_vector(np.asarray(plus.tip_rotation), np.asarray(base.tip_rotation))
                - rotation_vector(np.asarray(minus.tip_rotation), np.asarray(base.tip_rotation))) / (2 * steps[k])
        columns.append(np.concatenate([dp, dphi]))
    expected = np.stack(columns, axis=1)
    assert np.max(np.abs(c - expected)) < 1e-5 * np.max(np.abs(expected))
    # Maxwell-Betti: conservative (dead) tip loads with zero tip moment give a symmetric compliance;
    # the RK4-discretised model is symmetric up to its discretisation error (2e-9 relative here)
    assert np.max(np.abs(c - c.T)) < 1e-7 * np.max(np.abs(c))
    k = np.asarray(ctr.stiffness(robot, joints, loads, solver=TIGHT))
    np.testing.assert_allclose(k @ c, np.eye(6), atol=1e-6)
    # warm-started from a point off the root: the same stiffness
    warm = np.asarray(ctr.stiffness(robot, joints, loads, solver=TIGHT, guess=base.shooting_unknowns * 1.01))
    np.testing.assert_allclose(warm, k, rtol=1e-6, atol=1e-8 * np.max(np.abs(k)))


# --------------------------------------------- geometric and material parameters (Tube.from_geometry)

GEOMETRY_SOLVER = ctr.ShootingSolver(num_steps=32, rtol=1e-13, atol=1e-13)


def _tip_of_geometry(params):
    inner_length, outer_diameter, inner_modulus = params[0], params[1], params[2]
    outer = ctr.Tube.from_geometry(length=0.1, curved_length=0.04, curvature=10.0, outer_diameter=outer_diameter,
                                   inner_diameter=1.6e-3, youngs_modulus=50e9, poisson_ratio=0.33)
    inner = ctr.Tube.from_geometry(length=inner_length, curved_length=0.05, curvature=15.0, outer_diameter=1.4e-3,
                                   inner_diameter=1.0e-3, youngs_modulus=inner_modulus, poisson_ratio=0.33)
    joints = ctr.Joints(jnp.array([-0.01, -0.03]), jnp.array([0.3, -0.8]))
    loads = ctr.Loads(tip_force=jnp.array([0.1, 0.2, 0.0]))
    return ctr.solve(ctr.Robot(tubes=(outer, inner)), joints, loads, solver=GEOMETRY_SOLVER, samples="tip").tip_position


def test_length_diameter_and_modulus_derivatives_match_finite_differences():
    params = np.array([0.14, 2.0e-3, 55e9])
    jac = np.asarray(jax.jacfwd(_tip_of_geometry)(jnp.asarray(params)))
    # eager: concrete inputs solve without compiling the energy descent (jacfwd above traces it)
    solve = _tip_of_geometry
    columns = []
    for k in range(3):
        step = np.zeros(3)
        step[k] = 1e-6 * params[k]
        columns.append((np.asarray(solve(jnp.asarray(params + step))) - np.asarray(solve(jnp.asarray(params - step))))
                       / (2 * step[k]))
    expected = np.stack(columns, axis=1)
    scale = np.max(np.abs(expected), axis=0, keepdims=True)
    assert np.all(scale > 0)
    assert np.max(np.abs(jac - expected) / scale) < 1e-5
