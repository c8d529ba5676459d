"""Snapping along a rotation path: none below the stability threshold, one fold above it."""

import jax.numpy as jnp
import numpy as np

import ctr_jax as ctr
from helpers import REFERENCE_EI, REFERENCE_GJ, REFERENCE_KAPPA

CRITICAL_LENGTH = np.pi / 2 / (REFERENCE_KAPPA * np.sqrt(REFERENCE_EI / REFERENCE_GJ))
ANGLES = np.linspace(0.0, 360.0, 121)


def trace(ratio):
    length = ratio * CRITICAL_LENGTH
    tube = ctr.Tube(length=length, curved_length=length, curvature=REFERENCE_KAPPA,
                    bending_stiffness=REFERENCE_EI, torsional_stiffness=REFERENCE_GJ)
    robot = ctr.Robot(tubes=(tube, tube))
    rotation = jnp.deg2rad(jnp.stack([jnp.zeros(ANGLES.size), jnp.asarray(ANGLES)], -1))
    return ctr.trace_path(robot, ctr.Joints(jnp.zeros_like(rotation), rotation), parameter=ANGLES,
                          solver=ctr.ShootingSolver(num_steps=24))


def fold_angle_deg(ratio):
    """Largest base angle alpha reached along the branch of tip angles psi_L from 0 (scipy, adaptive)."""
    from scipy.integrate import solve_ivp

    lam = REFERENCE_KAPPA * np.sqrt(REFERENCE_EI / REFERENCE_GJ)
    length = ratio * CRITICAL_LENGTH

    def base_angle(tip_angle):
        sol = solve_ivp(lambda s, y: [y[1], lam**2 * np.sin(y[0])], (length, 0.0), [tip_angle, 0.0],
                        rtol=1e-11, atol=1e-12)
        return sol.y[0, -1]

    tip_angles = np.linspace(0.0, np.pi, 2001)
    alphas = np.array([base_angle(p) for p in tip_angles])
    return np.rad2deg(alphas.max())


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
