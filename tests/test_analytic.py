"""Closed-form solutions the solver must reproduce."""

import jax.numpy as jnp
import numpy as np
import pytest
from scipy import optimize, special

import ctr_jax as ctr
from helpers import joints_deg, reference_robot, solver

EI, GJ, L = 0.02, 0.015, 0.1


def straight_tube(length=L, **kwargs):
    return ctr.Tube(length=length, curved_length=0.0, curvature=0.0, bending_stiffness=EI,
                    torsional_stiffness=GJ, **kwargs)


def single(tube, translation=0.0, rotation=0.0):
    return ctr.Robot(tubes=(tube,)), ctr.Joints(jnp.array([translation]), jnp.array([rotation]))


def test_tip_moment_bends_a_straight_tube_into_a_circular_arc():
    robot, joints = single(straight_tube())
    moment = 0.1
    eq = ctr.solve(robot, joints, ctr.Loads(tip_moment=jnp.array([moment, 0.0, 0.0])), solver=solver(64))
    kappa = moment / EI
    s = np.asarray(eq.arc_length)
    expected = np.stack([0 * s, -(1 - np.cos(kappa * s)) / kappa, np.sin(kappa * s) / kappa], axis=1)
    np.testing.assert_allclose(eq.positions, expected, atol=1e-11)
    np.testing.assert_allclose(eq.tube_twist, 0.0, atol=1e-13)
    np.testing.assert_allclose(eq.bending_curvature, np.broadcast_to([kappa, 0.0], (s.size, 2)), atol=1e-10)


@pytest.mark.parametrize("direction", [(1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.6, -0.8, 0.0)])
def test_small_tip_force_matches_linear_cantilever(direction):
    robot, joints = single(straight_tube(), rotation=0.3)
    force = 1e-4 * np.asarray(direction)
    eq = ctr.solve(robot, joints, ctr.Loads(tip_force=jnp.asarray(force)), solver=solver(32))
    np.testing.assert_allclose(eq.tip_position[:2], force[:2] * L**3 / (3 * EI), rtol=1e-6, atol=1e-15)


def test_small_distributed_and_point_forces_match_linear_beam_theory():
    robot, joints = single(straight_tube(linear_density=0.05))
    w, a, f = 1e-4, 0.04, 1e-4
    distributed = ctr.solve(robot, joints, ctr.Loads(distributed_force=jnp.array([0.0, w, 0.0])),
                            solver=solver(32))
    np.testing.assert_allclose(distributed.tip_position[1], w * L**4 / (8 * EI), rtol=1e-6)
    point = ctr.solve(robot, joints, ctr.Loads(point_force_positions=jnp.array([a]),
                                               point_forces=jnp.array([[0.0, f, 0.0]])), solver=solver(32))
    np.testing.assert_allclose(point.tip_position[1], f * a**2 * (3 * L - a) / (6 * EI), rtol=1e-6)
    # the tube's weight (gravity helper) along -y equals the same uniform load
    gravity = ctr.gravity_force(robot, acceleration=jnp.array([0.0, -9.80665, 0.0]))
    weight = ctr.solve(robot, joints, ctr.Loads(tube_distributed_force=gravity), solver=solver(32))
    np.testing.assert_allclose(weight.tip_position[1], -0.05 * 9.80665 * L**4 / (8 * EI), rtol=1e-4)


def elastica_tip(alpha):
    """Tip of a cantilever under a dead tip load perpendicular to its base, alpha = P L^2 / EI.

    Bisshopp & Drucker (1945): with tip slope phi, k^2 = (1 + sin phi) / 2, psi = asin(1/(k sqrt 2)),
    sqrt(alpha) = K(k) - F(psi, k); deflection along the load / L = 1 - 2 (E(k) - E(psi, k)) / sqrt(alpha);
    tip coordinate along the base axis / L = sqrt(2 sin phi / alpha).
    """
    def parts(phi):
        m = (1 + np.sin(phi)) / 2
        psi = np.arcsin(1 / np.sqrt(2 * m))
        return m, psi

    def equation(phi):
        m, psi = parts(phi)
        return special.ellipk(m) - special.ellipkinc(psi, m) - np.sqrt(alpha)

    phi = optimize.brentq(equation, 1e-9, np.pi / 2 - 1e-12, xtol=1e-15)
    m, psi = parts(phi)
    deflection = 1 - 2 * (special.ellipe(m) - special.ellipeinc(psi, m)) / np.sqrt(alpha)
    return deflection, np.sqrt(2 * np.sin(phi) / alpha)


def test_elastica_formula_matches_published_table():
    # Bisshopp & Drucker: alpha = 1 -> vertical 0.30172, horizontal 1 - 0.05643
    deflection, along = elastica_tip(1.0)
    assert abs(deflection - 0.30172) < 2e-5 and abs(along - (1 - 0.05643)) < 2e-5


@pytest.mark.parametrize("alpha, load_steps", [(1.0, 1), (3.0, 1), (8.0, 4)])
def test_large_tip_force_matches_the_elastica(alpha, load_steps):
    robot, joints = single(straight_tube())
    force = alpha * EI / L**2
    settings = ctr.ShootingSolver(num_steps=128, rtol=1e-12, atol=1e-12, load_steps=load_steps)
    eq = ctr.solve(robot, joints, ctr.Loads(tip_force=jnp.array([0.0, force, 0.0])), solver=settings)
    assert bool(eq.converged)
    deflection, along = elastica_tip(alpha)
    np.testing.assert_allclose(eq.tip_position, [0.0, deflection * L, along * L], atol=1e-9)


def test_identical_tubes_at_half_turn_stay_straight():
    # kappa L sqrt(EI/GJ) = 0.948 < pi/2: the straight equilibrium is the stable one
    tube = ctr.Tube(length=0.05, curved_length=0.05, curvature=1 / 0.06, bending_stiffness=0.0202,
                    torsional_stiffness=0.0156)
    robot = ctr.Robot(tubes=(tube, tube))
    for alpha in ((0, 180), (37, 217), (-90, 90)):
        eq = ctr.solve(robot, joints_deg((0, 0), alpha), solver=solver(32))
        np.testing.assert_allclose(eq.positions[:, :2], 0.0, atol=1e-13)
        np.testing.assert_allclose(eq.tip_position[2], 0.05, atol=1e-14)
        np.testing.assert_allclose(eq.tube_twist, 0.0, atol=1e-12)


def rotation_z(angle):
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def test_rotating_all_tubes_rotates_the_shape_rigidly_about_z():
    robot = reference_robot()
    force = np.array([0.3, -0.5, 0.2])
    moment = np.array([0.002, 0.001, -0.003])
    loads = ctr.Loads(tip_force=jnp.asarray(force), tip_moment=jnp.asarray(moment))
    base = ctr.solve(robot, joints_deg((0, 0), (10, 70)), loads, solver=solver(32))
    for turn_deg in (25.0, -140.0):
        rz = rotation_z(np.deg2rad(turn_deg))
        turned = ctr.solve(robot, joints_deg((0, 0), (10 + turn_deg, 70 + turn_deg)),
                           ctr.Loads(tip_force=jnp.asarray(rz @ force), tip_moment=jnp.asarray(rz @ moment)),
                           solver=solver(32))
        np.testing.assert_allclose(turned.positions, np.asarray(base.positions) @ rz.T, atol=1e-13)
        np.testing.assert_allclose(turned.tip_rotation, rz @ np.asarray(base.tip_rotation), atol=1e-12)
        np.testing.assert_allclose(turned.tube_twist, base.tube_twist, atol=1e-12)


def bending_only_tip(kappa, length, alpha):
    """Torsionally rigid model of identical fully overlapped tubes: one circular arc."""
    curvature = kappa * np.array([np.mean(np.cos(alpha)), np.mean(np.sin(alpha))])
    k = np.linalg.norm(curvature)
    direction = np.array([curvature[1], -curvature[0]]) / k  # R' = R hat(u): bends toward u x e3
    lateral = (1 - np.cos(k * length)) / k
    return np.array([lateral * direction[0], lateral * direction[1], np.sin(k * length) / k])


def test_torsionally_stiff_tubes_approach_the_bending_only_model():
    alpha = np.deg2rad([-50.0, 40.0])
    expected = bending_only_tip(1 / 0.060, 0.084, alpha)
    errors = []
    for ratio in (1e2, 1e3, 1e4):
        tube = ctr.Tube(length=0.084, curved_length=0.084, curvature=1 / 0.060, bending_stiffness=0.0202,
                        torsional_stiffness=0.0202 * ratio)
        eq = ctr.solve(ctr.Robot(tubes=(tube, tube)), ctr.Joints(jnp.zeros(2), jnp.asarray(alpha)),
                       solver=solver(64))
        errors.append(np.linalg.norm(np.asarray(eq.tip_position) - expected))
    assert errors[-1] < 1e-6
    # the torsional correction is proportional to EI/GJ
    assert 7 < errors[0] / errors[1] < 13 and 7 < errors[1] / errors[2] < 13


def test_translating_a_tube_back_keeps_its_exposed_shape():
    tube = ctr.Tube(length=0.1, curved_length=0.04, curvature=10.0, bending_stiffness=EI,
                    torsional_stiffness=GJ)
    robot, _ = single(tube)
    reference = ctr.solve(robot, ctr.Joints(jnp.array([0.0]), jnp.array([0.4])), solver=solver(64))
    back = ctr.solve(robot, ctr.Joints(jnp.array([-0.03]), jnp.array([0.4])), solver=solver(64))
    expected = np.asarray(reference.tip_position) - [0, 0, 0.03]
    np.testing.assert_allclose(back.tip_position, expected, atol=1e-12)
    np.testing.assert_allclose(back.tip_rotation, reference.tip_rotation, atol=1e-12)


@pytest.mark.parametrize("translation", [0.0, -0.03])
def test_axial_tip_moment_twists_the_whole_tube_including_the_transmission(translation):
    robot, joints = single(straight_tube(), translation=translation, rotation=0.2)
    torque = 1e-3
    eq = ctr.solve(robot, joints, ctr.Loads(tip_moment=jnp.array([0.0, 0.0, torque])), solver=solver(32))
    # a straight tube under a pure axial moment only twists, uniformly over its whole length L,
    # the part behind s = 0 included
    np.testing.assert_allclose(eq.tube_twist, [torque * L / GJ], rtol=1e-12)
    np.testing.assert_allclose(eq.tube_angles[0], [0.2 - translation * torque / GJ], rtol=1e-12)
    np.testing.assert_allclose(eq.tip_position, [0.0, 0.0, L + translation], atol=1e-14)


def test_load_ramping_recovers_a_load_that_a_cold_start_fails_on():
    robot, joints = single(straight_tube())
    loads = ctr.Loads(tip_force=jnp.array([0.0, 5.0 * EI / L**2, 0.0]))
    cold = ctr.solve(robot, joints, loads, solver=solver(64, stability="check"))
    assert not bool(cold.converged) and not bool(cold.stable)  # failure is reported, not hidden
    ramped = ctr.solve(robot, joints, loads, solver=ctr.ShootingSolver(num_steps=64, load_steps=2))
    assert bool(ramped.converged) and bool(ramped.stable) and not bool(ramped.stabilised)
    deflection, along = elastica_tip(5.0)
    np.testing.assert_allclose(ramped.tip_position, [0.0, deflection * L, along * L], atol=1e-7)
    # by default the failed search is followed by the descent of the energy from the straight shape,
    # which reaches the same (unique, stable) elastica
    rescued = ctr.solve(robot, joints, loads, solver=solver(64))
    assert bool(rescued.converged) and bool(rescued.stable) and bool(rescued.stabilised)
    np.testing.assert_allclose(rescued.tip_position, [0.0, deflection * L, along * L], atol=1e-7)
