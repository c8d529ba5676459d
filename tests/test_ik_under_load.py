"""Inverse kinematics under a tip force on a 3-tube robot: hidden-truth targets within joint limits,
the secondary objective of a redundant robot, and that the load matters. (A file of its own, so that
the test runner can put it beside the other IK tests.)"""

import jax
import jax.numpy as jnp
import numpy as np

import ctr_jax as ctr
from ctr_jax._inverse._joint_limits import feasible_joints
from helpers import as_joints, random_feasible, three_tube_robot

SOLVER = ctr.ShootingSolver(num_steps=16)
TOLERANCE = 1e-6  # m: the IK's default position tolerance


def test_ik_under_a_tip_force_on_a_three_tube_robot():
    robot = three_tube_robot()
    loads = ctr.Loads(tip_force=jnp.array([0.0, 0.5, 0.0]))
    limits = ctr.JointLimits(translation_min=-0.2)
    _, q = random_feasible(robot, 64, 3, limits)
    truth = ctr.sweep(robot, as_joints(q, 3), loads, solver=SOLVER, progress=False).equilibrium
    stable = np.asarray(truth.stable)
    targets = np.asarray(truth.tip_position)[stable][:16]
    # the seed table has the truth sweep's size: the same compiled sweep
    table = ctr.ik_seed_table(robot, loads, limits=limits, count=64, solver=SOLVER, seed=7)
    ik = ctr.inverse_kinematics(robot, targets, loads, limits=limits, solver=SOLVER, table=table)
    assert np.all(np.asarray(ik.converged)), ik.position_error
    assert np.all(np.asarray(ik.position_error) <= TOLERANCE)
    q_ik = np.concatenate([ik.joints.translation, ik.joints.rotation], -1)
    assert np.all(np.asarray(feasible_joints(robot, limits).contains(jnp.asarray(q_ik))))
    # redundancy (6 joints, 3 conditions): secondary="start" returns the solution nearest the guess (scaled
    # joints: translations in units of the longest tube, rotations in rad), "none" the first one reached.
    # The guesses: the hidden truth plus noise (not the answers above, whose last digits depend on the path)
    scale = np.array([0.25] * 3 + [1.0] * 3)
    q_truth = np.asarray(q)[stable][:16]
    start = np.asarray(jax.vmap(feasible_joints(robot, limits).clamp)(jnp.asarray(
        q_truth + np.random.default_rng(4).normal(size=q_truth.shape) * np.array([0.005] * 3 + [0.3] * 3))))
    guess = as_joints(jnp.asarray(start), 3)
    near, plain = (ctr.inverse_kinematics(robot, targets, loads, guess=guess, limits=limits, solver=SOLVER,
                                          table=table, secondary=mode) for mode in ("start", "none"))
    assert np.all(np.asarray(near.converged)) and np.all(np.asarray(plain.converged))
    assert np.all(np.asarray(near.position_error) <= TOLERANCE)

    def joints_of(result):
        return np.asarray(jnp.concatenate([result.joints.translation, result.joints.rotation], -1))

    near_distance, plain_distance = (np.linalg.norm((joints_of(r) - start) / scale, axis=-1) for r in (near, plain))
    # from the guess the two iterations agree until the tip is within tolerance, where "none" stops and
    # "start" goes on towards the guess and answers with the nearest point within tolerance: never farther
    from_guess = (np.asarray(near.attempt) == 0) & (np.asarray(plain.attempt) == 0)
    assert np.count_nonzero(from_guess) >= 12, (near.attempt, plain.attempt)
    assert np.all(near_distance[from_guess] <= plain_distance[from_guess] + 1e-12), (near_distance, plain_distance)
    assert np.sum(near_distance[from_guess]) < np.sum(plain_distance[from_guess]) - 1e-3
    # and it is the nearest solution where it settles: (q - guess) has no part left in the null space of the
    # tip Jacobian (measured: 4 of 16 below 1e-4, none of "none"'s; the others stop at a joint limit, at
    # max_steps, or where two transition points of the tubes meet: the tip's derivative has a kink there)

    def null_part(result, i):
        q = joints_of(result)[i]
        jac = np.asarray(ctr.jacobian(robot, as_joints(jnp.asarray(q), 3), loads, solver=SOLVER))[:3] * scale
        v = (q - start[i]) / scale
        return np.linalg.norm(v - np.linalg.pinv(jac) @ (jac @ v))

    near_null, plain_null = (np.array([null_part(r, i) for i in np.flatnonzero(from_guess)]) for r in (near, plain))
    assert np.count_nonzero(near_null < 1e-4) >= 3 + np.count_nonzero(plain_null < 1e-4), (near_null, plain_null)
    # the load matters: the same joints without the force put the tip elsewhere (mm, not um)
    unloaded = ctr.sweep(robot, ik.joints, solver=SOLVER, progress=False).equilibrium
    assert np.min(np.linalg.norm(np.asarray(unloaded.tip_position) - targets, axis=-1)) > 1e-3
