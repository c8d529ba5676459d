"""Inverse kinematics under a tip force on a 3-tube robot: hidden-truth targets within joint limits,
the secondary objective of a redundant robot, and that the load matters. (A file of its own, so that
the test runner can put it beside the other IK tests.)"""

import jax
import jax.numpy as jnp
import numpy as np

import ctr_jax as ctr
from ctr_jax._joint_limits import feasible_joints
from helpers import as_joints, random_feasible, three_tube_robot

SOLVER = ctr.ShootingSolver(num_steps=32)
TOLERANCE = 1e-6  # m: the IK's default position tolerance


def test_ik_under_a_tip_force_on_a_three_tube_robot():
    robot = three_tube_robot()
    loads = ctr.Loads(tip_force=jnp.array([0.0, 0.5, 0.0]))
    limits = ctr.JointLimits(translation_min=-0.2)
    _, q = random_feasible(robot, 64, 3, limits)
    truth = ctr.sweep(robot, as_joints(q, 3), loads, solver=SOLVER, progress=False).equilibrium
    targets = np.asarray(truth.tip_position)[np.asarray(truth.stable)][:16]
    # the seed table has the truth sweep's size: the same compiled sweep
    table = ctr.ik_seed_table(robot, loads, limits=limits, count=64, solver=SOLVER, seed=7)
    ik = ctr.inverse_kinematics(robot, targets, loads, limits=limits, solver=SOLVER, table=table)
    assert np.all(np.asarray(ik.converged)), ik.position_error
    assert np.all(np.asarray(ik.position_error) <= TOLERANCE)
    q_ik = np.concatenate([ik.joints.translation, ik.joints.rotation], -1)
    assert np.all(np.asarray(feasible_joints(robot, limits).contains(jnp.asarray(q_ik))))
    # redundancy (6 joints, 3 conditions): secondary="start" moves along the solutions towards the
    # start joints; from the same starts it ends closer to them than plain Levenberg-Marquardt
    scale = np.array([0.25] * 3 + [1.0] * 3)  # m, rad: the joints' units in the distance
    start = np.asarray(jax.vmap(feasible_joints(robot, limits).clamp)(jnp.asarray(
        q_ik + np.random.default_rng(4).normal(size=q_ik.shape) * np.array([0.005] * 3 + [0.3] * 3))))
    guess = as_joints(jnp.asarray(start), 3)
    near, plain = (ctr.inverse_kinematics(robot, targets, loads, guess=guess, limits=limits, solver=SOLVER,
                                          table=table, secondary=mode) for mode in ("start", "none"))
    assert np.all(np.asarray(near.converged)) and np.all(np.asarray(plain.converged))

    def distance(result):
        q_found = jnp.concatenate([result.joints.translation, result.joints.rotation], -1)
        return np.linalg.norm((np.asarray(q_found) - start) / scale, axis=-1)

    # where both searches end on the same branch of solutions (distances within 0.1 of each other),
    # the pulled one ends closer in total, and closer more often than farther; an element or two can
    # end on different branches (measured 2026-12-21: 3 or 4 of 16, which way depends on rounding, so a
    # mean over all 16 is decided by them). The pull acts until the tip is within tolerance, so it biases
    # the answer, it does not find the nearest solution: one element can end a little farther (measured
    # 2026-12-21 with XLA's optimisation level 0: one by 0.0045 while the total fell 2.55 -> 2.48).
    near_distance, plain_distance = distance(near), distance(plain)
    same = np.abs(near_distance - plain_distance) < 0.1
    assert np.count_nonzero(same) >= 10, (near_distance, plain_distance)
    assert np.sum(near_distance[same]) < np.sum(plain_distance[same]) - 0.01, (near_distance, plain_distance)
    closer = np.count_nonzero(near_distance[same] < plain_distance[same] - 1e-4)
    farther = np.count_nonzero(near_distance[same] > plain_distance[same] + 1e-4)
    assert closer > farther, (near_distance, plain_distance)
    # the load matters: the same joints without the force put the tip elsewhere (mm, not um)
    unloaded = ctr.sweep(robot, ik.joints, solver=SOLVER, progress=False).equilibrium
    assert np.min(np.linalg.norm(np.asarray(unloaded.tip_position) - targets, axis=-1)) > 1e-3
