"""Tip-force estimation: hidden-truth recovery, calibrated covariance (Mahalanobis), the small-
deflection cantilever, unobservable directions, a prior, force and moment from a measured pose."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ctr_jax as ctr
from helpers import REFERENCE_EI, REFERENCE_GJ, REFERENCE_LENGTH, reference_robot, three_tube_robot, tube_specs
from scipy_reference import solve_equilibrium

SOLVER = ctr.ShootingSolver(num_steps=32)
NOISE = 5e-5  # m: 0.05 mm per coordinate
CHI2_3_99 = 11.345  # 99% quantile of chi-squared with 3 degrees of freedom
EXACT_FORCE_ATOL = 2e-5  # N: the 32-step model against the SciPy truth (measured 1e-5 N)


def random_forces(rng, count, largest):
    direction = rng.normal(size=(count, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    return direction * rng.uniform(0.1, 1.0, (count, 1)) * largest


def true_tips(robot, joints, forces):
    """Tip positions (m) and frames of `robot` under `forces`, by the independent SciPy solver (adaptive
    integration; started from the library's stable root, so that it is that equilibrium)."""
    eq = ctr.sweep(robot, joints, ctr.Loads(tip_force=jnp.asarray(forces)), solver=SOLVER, progress=False).equilibrium
    assert np.all(np.asarray(eq.stable))
    specs = tube_specs(robot)
    solved = [solve_equilibrium(specs, np.asarray(joints.translation[k]), np.asarray(joints.rotation[k]),
                                tip_force=forces[k], guess=np.asarray(eq.shooting_unknowns[k]))
              for k in range(len(forces))]
    assert all(r.success for r in solved)
    return np.stack([r.tip_position for r in solved]), np.stack([r.tip_rotation for r in solved])


def test_hidden_forces_are_recovered_and_the_covariance_is_calibrated():
    # the paper's robot at random (stable) rotations, random tip forces up to 1 N
    robot = reference_robot()
    rng = np.random.default_rng(0)
    count = 24
    rotation = rng.uniform(-1.0, 1.0, (count, 2))
    joints = ctr.Joints(jnp.zeros((count, 2)), jnp.asarray(rotation))
    forces = random_forces(rng, count, 1.0)
    tips, _ = true_tips(robot, joints, forces)

    # batches of 8, as the cantilever's below: one compiled estimation program for both tests
    exact = ctr.estimate_tip_force(robot, joints, tips, position_std=NOISE, solver=SOLVER, chunk_size=8)
    assert exact.force.shape == (count, 3) and exact.covariance.shape == (count, 3, 3)
    assert np.all(np.asarray(exact.converged)) and np.all(np.asarray(exact.observable))
    # noise-free: the truth (N), to the 32-step model's error against the adaptive SciPy solution
    np.testing.assert_allclose(exact.force, forces, atol=EXACT_FORCE_ATOL)
    np.testing.assert_array_equal(exact.moment, 0.0)
    assert np.all(np.asarray(exact.chi_squared) < 1e-6) and np.all(np.asarray(exact.degrees_of_freedom) == 0)

    noisy = tips + rng.normal(scale=NOISE, size=tips.shape)
    est = ctr.estimate_tip_force(robot, joints, noisy, position_std=NOISE, solver=SOLVER, chunk_size=8)
    assert np.all(np.asarray(est.converged)) and np.all(np.asarray(est.stable))
    error = np.asarray(est.force) - forces
    d2 = np.einsum("ki,kij,kj->k", error, np.linalg.inv(np.asarray(est.covariance)), error)
    # d2 ~ chi^2(3): mean 3, the mean of 24 has standard deviation 0.5
    assert 1.5 < d2.mean() < 4.5, d2
    assert np.mean(d2 < CHI2_3_99) >= 0.9, d2
    # the covariance is the inverse of J^T J / sigma^2 with J the compliance's force block
    block = np.stack([np.asarray(ctr.compliance(robot, ctr.Joints(joints.translation[k], joints.rotation[k]),
                                                ctr.Loads(tip_force=est.force[k]), solver=SOLVER))[:3, :3]
                      for k in range(count)])
    expected = np.linalg.inv(np.einsum("kji,kjl->kil", block, block) / NOISE**2)
    np.testing.assert_allclose(est.covariance, expected, rtol=1e-6)


def straight_pair() -> ctr.Robot:
    """Two identical straight tubes, flush: one straight rod of bending stiffness REFERENCE_EI, built
    like the paper's robot (two tubes, one curved section each of zero curvature), so that the
    estimation compiles to the program of the test above."""
    tube = ctr.Tube(length=REFERENCE_LENGTH, curved_length=REFERENCE_LENGTH, curvature=0.0,
                    bending_stiffness=REFERENCE_EI / 2, torsional_stiffness=REFERENCE_GJ / 2)
    return ctr.Robot((tube, tube))


def test_small_deflection_cantilever_and_the_unobservable_axial_force():
    # a straight rod: a sideways tip force F deflects the tip by delta = F L^3 / (3 EI); at the
    # straight shape the axial force moves nothing (inextensible rod): reported unobservable
    robot = straight_pair()
    length, ei = REFERENCE_LENGTH, REFERENCE_EI
    force = np.array([0.01, -0.02, 0.0])  # N: deflections of 0.1 and 0.2 mm
    joints = ctr.Joints(jnp.zeros((2, 2)), jnp.zeros((2, 2)))
    pushed = ctr.solve(robot, ctr.Joints(jnp.zeros(2), jnp.zeros(2)), ctr.Loads(tip_force=jnp.asarray(force)),
                       solver=SOLVER).tip_position
    measured = np.stack([[0.0, 0.0, length], np.asarray(pushed)])
    est = ctr.estimate_tip_force(robot, joints, measured, position_std=NOISE, solver=SOLVER)
    assert np.all(np.asarray(est.converged))
    beam = 3 * ei / length**3  # N/m: the lateral tip stiffness
    sigma = NOISE * beam  # N: the position noise through the beam formula

    straight = jax.tree_util.tree_map(lambda x: np.asarray(x)[0], est)
    assert not straight.observable
    np.testing.assert_allclose(straight.unobserved, np.diag([0.0, 0.0, 1.0]), atol=1e-12)
    np.testing.assert_array_equal(straight.force, 0.0)  # the prior mean (none given): zero
    np.testing.assert_allclose(np.sqrt(np.diag(straight.covariance)[:2]), sigma, rtol=1e-6)
    # the unseen direction is exactly z: infinite variance there, x and y untouched by it
    assert np.isinf(straight.covariance[2, 2]) and straight.covariance[0, 2] == 0.0

    bent = jax.tree_util.tree_map(lambda x: np.asarray(x)[1], est)
    np.testing.assert_allclose(bent.force, force, atol=1e-8)
    np.testing.assert_allclose(bent.force[:2], beam * np.asarray(pushed)[:2], rtol=1e-4)
    # bent, an axial force changes the deflection (beam-column effect), but only along the deflection,
    # as a small change of the lateral force would: from the tip position alone the two cannot be told
    # apart, and that near-axial direction is reported unobserved
    assert not bent.observable
    assert bent.unobserved[2, 2] > 0.999 and abs(np.trace(bent.unobserved) - 1.0) < 1e-9

    # a prior on the force (0.5 N standard deviation) fixes the axial direction at the straight shape
    prior = (np.zeros(3), np.diag([0.5**2] * 3))
    with_prior = ctr.estimate_tip_force(robot, joints, measured, position_std=NOISE, prior=prior, solver=SOLVER)
    assert np.all(np.asarray(with_prior.converged)) and np.all(np.asarray(with_prior.observable))
    np.testing.assert_allclose(float(with_prior.covariance[0, 2, 2]), 0.25, rtol=1e-9)
    assert np.all(np.asarray(with_prior.chi_squared) < 1.0)


def test_force_and_moment_from_a_measured_pose_on_three_tubes():
    robot = three_tube_robot()
    rng = np.random.default_rng(1)
    count = 6
    translation = np.stack([np.zeros(count), rng.uniform(-0.03, -0.02, count), rng.uniform(-0.06, -0.045, count)], 1)
    rotation = np.deg2rad(np.stack([np.zeros(count), rng.uniform(-40, 40, count), rng.uniform(-40, 40, count)], 1))
    joints = ctr.Joints(jnp.asarray(translation), jnp.asarray(rotation))
    forces = random_forces(rng, count, 0.3)
    moments = random_forces(rng, count, 0.005)
    loads = ctr.Loads(tip_force=jnp.asarray(forces), tip_moment=jnp.asarray(moments))
    eq = ctr.sweep(robot, joints, loads, solver=SOLVER, progress=False).equilibrium
    assert np.all(np.asarray(eq.stable))
    est = ctr.estimate_tip_force(robot, joints, eq.tip_position, measured_tip_rotation=eq.tip_rotation,
                                 position_std=NOISE, rotation_std=1e-3, solver=SOLVER)
    assert est.covariance.shape == (count, 6, 6)
    assert np.all(np.asarray(est.converged)) and np.all(np.asarray(est.observable))
    np.testing.assert_allclose(est.force, forces, atol=1e-5)
    np.testing.assert_allclose(est.moment, moments, atol=1e-6)
    # known loads are not estimated again: half of the wrench given as known, the other half found (the
    # same measurement and batch width as above: the same compiled program)
    half = ctr.Loads(tip_force=jnp.asarray(forces[:2] / 2), tip_moment=jnp.asarray(moments[:2] / 2))
    rest = ctr.estimate_tip_force(robot, ctr.Joints(joints.translation[:2], joints.rotation[:2]),
                                  eq.tip_position[:2], measured_tip_rotation=eq.tip_rotation[:2], loads=half,
                                  position_std=NOISE, rotation_std=1e-3, solver=SOLVER)
    assert np.all(np.asarray(rest.converged))
    np.testing.assert_allclose(rest.force, forces[:2] / 2, atol=1e-5)
    np.testing.assert_allclose(rest.moment, moments[:2] / 2, atol=1e-6)


def test_estimation_rejects_bad_input():
    robot = reference_robot()
    joints = ctr.Joints(jnp.zeros(2), jnp.zeros(2))
    tip = jnp.asarray([0.0, 0.0, 0.1])
    with pytest.raises(ValueError, match="measured_tip_position: must be finite"):
        ctr.estimate_tip_force(robot, joints, jnp.asarray([jnp.nan, 0.0, 0.1]))
    with pytest.raises(ValueError, match=r"measured_tip_position: expected shape \(\.\.\., 3\)"):
        ctr.estimate_tip_force(robot, joints, jnp.zeros(2))
    with pytest.raises(ValueError, match="position_std: expected a positive"):
        ctr.estimate_tip_force(robot, joints, tip, position_std=-1.0)
    with pytest.raises(ValueError, match="rotation_std: needed"):
        ctr.estimate_tip_force(robot, joints, tip, measured_tip_rotation=jnp.eye(3))
    with pytest.raises(ValueError, match="measured_tip_rotation: must be rotation matrices"):
        ctr.estimate_tip_force(robot, joints, tip, measured_tip_rotation=2 * jnp.eye(3), rotation_std=1e-3)
    with pytest.raises(ValueError, match="estimate_moment: a tip moment cannot be estimated"):
        ctr.estimate_tip_force(robot, joints, tip, estimate_moment=True)
    with pytest.raises(ValueError, match="prior: expected mean"):
        ctr.estimate_tip_force(robot, joints, tip, prior=(np.zeros(2), np.eye(2)))
    with pytest.raises(ValueError, match="prior: the covariance must be symmetric positive definite"):
        ctr.estimate_tip_force(robot, joints, tip, prior=(np.zeros(3), -np.eye(3)))


def test_pose_measured_force_only_fit_flags_a_stiffness_mismatch():
    """Pose measured (position and frame: 6 components), force estimated (3): 3 degrees of freedom left, so
    that chi-squared tests the model. With the true model chi-squared follows chi^2(3); with the bending
    stiffness 5% off (both tubes: the unloaded shape is the same, the response to the force is not) it
    flags the misfit."""
    from scipy.spatial.transform import Rotation

    robot = reference_robot()
    rng = np.random.default_rng(5)
    count = 8
    joints = ctr.Joints(jnp.zeros((count, 2)), jnp.asarray(rng.uniform(-1.0, 1.0, (count, 2))))
    forces = random_forces(rng, count, 1.0)
    tips, frames = true_tips(robot, joints, forces)
    rotation_std = 1e-3  # rad
    noisy_tips = tips + rng.normal(scale=NOISE, size=tips.shape)
    noisy_frames = np.einsum("kij,kjl->kil", frames, Rotation.from_rotvec(
        rng.normal(scale=rotation_std, size=(count, 3))).as_matrix())
    stiffer = ctr.Robot(tuple(ctr.Tube(length=t.length, curved_length=t.curved_length, curvature=t.curvature,
                                       bending_stiffness=1.05 * t.bending_stiffness,
                                       torsional_stiffness=t.torsional_stiffness) for t in robot.tubes))
    right, wrong = (ctr.estimate_tip_force(model, joints, noisy_tips, measured_tip_rotation=noisy_frames,
                                           position_std=NOISE, rotation_std=rotation_std, estimate_moment=False,
                                           solver=SOLVER, chunk_size=count) for model in (robot, stiffer))
    for fit in (right, wrong):
        assert np.all(np.asarray(fit.converged)) and np.all(np.asarray(fit.degrees_of_freedom) == 3)
    # the true model: chi^2(3), mean 3 (the mean of 8 has standard deviation 0.87)
    assert np.mean(np.asarray(right.chi_squared)) < 3 + 4 * 0.87, right.chi_squared
    assert np.mean(np.asarray(right.chi_squared) < CHI2_3_99) >= 0.75, right.chi_squared
    # the 5% stiffer model: rejected at the 1% level for most configurations
    assert np.mean(np.asarray(wrong.chi_squared) > CHI2_3_99) >= 0.75, wrong.chi_squared
