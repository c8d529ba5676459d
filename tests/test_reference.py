"""The independently computed equilibria of shared/reference/huang2017-table1.md."""

import jax.numpy as jnp
import numpy as np
import pytest

import ctr_jax as ctr
from helpers import REFERENCE, joints_deg, reference_robot, solver


@pytest.mark.parametrize("default_solver", [False, True], ids=["64-steps", "default"])
@pytest.mark.parametrize("force, alpha_deg, tip_mm, twist_deg", REFERENCE)
def test_reference_table(force, alpha_deg, tip_mm, twist_deg, default_solver):
    kwargs = {} if default_solver else {"solver": solver(64)}
    eq = ctr.solve(reference_robot(), joints_deg((0, 0), alpha_deg),
                   ctr.Loads(tip_force=jnp.asarray(force, float)), **kwargs)
    assert bool(eq.converged)
    np.testing.assert_allclose(np.asarray(eq.tip_position) * 1e3, tip_mm, rtol=0, atol=1e-3)
    # the table gives twists to 3 decimals
    np.testing.assert_allclose(np.rad2deg(np.asarray(eq.tube_twist)), twist_deg, rtol=0, atol=6e-4)


def test_unloaded_and_y_loaded_shapes_stay_in_the_yz_plane():
    robot = reference_robot()
    for force in ((0, 0, 0), (0, 5, 0), (0, -5, 0)):
        eq = ctr.solve(robot, joints_deg((0, 0), (-30, 30)), ctr.Loads(tip_force=jnp.asarray(force, float)))
        assert np.max(np.abs(np.asarray(eq.positions[:, 0]))) < 1e-12


def test_outputs_are_consistent():
    """Frames orthonormal, tip fields equal the last samples, boundary conditions met."""
    robot = reference_robot()
    loads = ctr.Loads(tip_force=jnp.array([1.0, -2.0, 0.5]), tip_moment=jnp.array([0.01, 0.02, -0.03]))
    eq = ctr.solve(robot, joints_deg((0, 0), (-30, 30)), loads, solver=solver(64))
    rotations = np.asarray(eq.rotations)
    eye = np.broadcast_to(np.eye(3), rotations.shape)
    np.testing.assert_allclose(np.swapaxes(rotations, -1, -2) @ rotations, eye, atol=1e-13)
    np.testing.assert_allclose(np.linalg.det(rotations), 1.0, atol=1e-13)
    np.testing.assert_allclose(eq.tip_position, eq.positions[-1], atol=0)
    np.testing.assert_allclose(np.asarray(eq.arc_length)[[0, -1]], [0.0, 0.084], atol=1e-15)
    # internal wrench at the tip equals the applied one
    np.testing.assert_allclose(eq.internal_moment[-1], loads.tip_moment, atol=1e-11)
    np.testing.assert_allclose(eq.internal_force[-1], loads.tip_force, atol=1e-14)
    # base wrench: moment balance of the whole robot about the base
    expected_base_moment = loads.tip_moment + np.cross(np.asarray(eq.tip_position), loads.tip_force)
    np.testing.assert_allclose(eq.internal_moment[0], expected_base_moment, atol=1e-11)
    # the tangent is the derivative of the position (central differences of the samples)
    ds = np.diff(np.asarray(eq.arc_length))
    chord = np.diff(np.asarray(eq.positions), axis=0) / ds[:, None]
    mid_tangent = 0.5 * (rotations[1:, :, 2] + rotations[:-1, :, 2])
    np.testing.assert_allclose(chord, mid_tangent, atol=2e-3)
    # innermost tube's material frame at the tip
    tip_tangent = np.asarray(eq.tip_rotation)[:, 2]
    np.testing.assert_allclose(tip_tangent, rotations[-1, :, 2], atol=1e-14)
    # the torsion integrates to the twist
    torsion = np.asarray(eq.tube_torsion)
    integral = np.sum(0.5 * (torsion[1:] + torsion[:-1]) * ds[:, None], axis=0)
    np.testing.assert_allclose(integral, eq.tube_twist, atol=1e-4)
