"""Snapping along a rotation path: none below the stability threshold, one fold above it."""

import jax.numpy as jnp
import numpy as np

import ctr_jax as ctr
from helpers import fold_angle_deg, twin_tube_robot

ANGLES = np.linspace(0.0, 360.0, 121)


def trace(ratio, stability="ensure"):
    robot = twin_tube_robot(ratio)
    rotation = jnp.deg2rad(jnp.stack([jnp.zeros(ANGLES.size), jnp.asarray(ANGLES)], -1))
    return ctr.trace_path(robot, ctr.Joints(jnp.zeros_like(rotation), rotation), parameter=ANGLES,
                          solver=ctr.ShootingSolver(num_steps=24, stability=stability))


def test_no_snap_below_the_threshold_and_one_fold_above():
    below = trace(0.8)
    assert bool(np.all(below.equilibrium.converged)) and np.all(below.stable)
    assert below.snaps == ()
    # smooth: the tip never moves much more than its median step
    steps = np.linalg.norm(np.diff(np.asarray(below.equilibrium.tip_position), axis=0), axis=1)
    assert steps.max() < 4 * np.median(steps)

    above = trace(1.3)
    assert bool(np.all(above.equilibrium.converged))
    assert len(above.snaps) == 1
    snap = above.snaps[0]
    # the fold of the tracked branch, independently: the relative twist psi of two identical tubes obeys
    # psi'' = lambda^2 sin(psi) (lambda = kappa sqrt(EI/GJ)), psi(0) = alpha, psi'(L) = 0; the branch from
    # alpha = 0 ends where alpha(psi_L) is largest
    np.testing.assert_allclose(snap.parameter, fold_angle_deg(1.3), atol=1.5)  # samples 3 deg apart
    # the robot lands on a stable branch after the snap, not on any root
    assert above.stable[snap.index] and np.all(above.stable)
    assert np.linalg.norm(snap.jump) > 0.01  # a jump of centimetres across the robot
    # the tracked branch is stable up to the fold, its margin falling toward zero, and the new one stable
    assert np.all(above.stable[: snap.index]) and above.stable[snap.index]
    assert above.margin[snap.index - 1] < 0.4 * above.margin[0]
    assert np.all(np.diff(above.margin[snap.index - 4: snap.index]) < 0)
    # a full turn brings the robot back to its starting shape
    np.testing.assert_allclose(above.equilibrium.tip_position[-1], above.equilibrium.tip_position[0], atol=1e-9)


def test_a_snap_across_solves_that_failed_is_reported_once_at_the_fold():
    """With stability="check" (no descent) the solves just past the fold fail, from the neighbour and from
    the default guess: they are stepped over (no shape, NaN margin), and the snap is reported once, from
    the last converged sample of the tracked branch to the first of the new one, at the fold."""
    above = trace(1.3, stability="check")
    converged = np.asarray(above.equilibrium.converged)
    assert not converged.all()  # the case of this test
    assert len(above.snaps) == 1, above.snaps
    snap = above.snaps[0]
    assert converged[snap.index] and not converged[snap.index - 1]
    np.testing.assert_allclose(snap.parameter, fold_angle_deg(1.3), atol=1.5)
    before = np.flatnonzero(converged[: snap.index])[-1]
    np.testing.assert_allclose(snap.jump, above.equilibrium.tip_position[snap.index]
                               - above.equilibrium.tip_position[before], rtol=0, atol=1e-15)
    assert np.linalg.norm(snap.jump) > 0.01
