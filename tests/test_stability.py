"""Stability (conjugate-point test) against the analytic two-tube threshold and the paper's robot."""

import jax.numpy as jnp
import numpy as np
import pytest

import ctr_jax as ctr
from helpers import (
    REFERENCE_EI,
    REFERENCE_GJ,
    REFERENCE_KAPPA,
    hessian_min_eigenvalue,
    joints_deg,
    reference_robot,
    solver,
    tube_specs,
)
from scipy_reference import solve_equilibrium

CRITICAL_LENGTH = np.pi / 2 / (REFERENCE_KAPPA * np.sqrt(REFERENCE_EI / REFERENCE_GJ))


def identical_pair(length):
    tube = ctr.Tube(length=length, curved_length=length, curvature=REFERENCE_KAPPA,
                    bending_stiffness=REFERENCE_EI, torsional_stiffness=REFERENCE_GJ)
    return ctr.Robot(tubes=(tube, tube))


@pytest.mark.parametrize("ratio", [0.5, 0.9, 0.99, 1.01, 1.1])
def test_straight_pair_at_half_turn_loses_stability_at_the_analytic_length(ratio):
    """Two identical tubes at 180 deg: stable iff L kappa sqrt(EI/GJ) < pi/2; the margin is
    cos(pi/2 L / L_crit) there (the relative-twist Jacobi field), so it changes sign within 1%."""
    st = ctr.stability(identical_pair(ratio * CRITICAL_LENGTH), joints_deg((0, 0), (0, 180)),
                       solver=solver(64, stability="check"))
    np.testing.assert_allclose(st.equilibrium.tip_position[:2], 0.0, atol=1e-14)
    assert bool(st.stable) == (ratio < 1)
    np.testing.assert_allclose(st.margin, np.cos(np.pi / 2 * ratio), atol=1e-6)


def test_paper_robot_straight_equilibrium_is_unstable_and_bent_ones_are_stable():
    robot = reference_robot()
    straight = ctr.stability(robot, joints_deg((0, 0), (0, 180)), solver=solver(64, stability="check"))
    assert not bool(straight.stable) and float(straight.margin) < 0
    # continuation from 170 deg lands on a bent branch at 180 deg (shared/reference: tip x = +/-6.4068 mm)
    near = ctr.solve(robot, joints_deg((0, 0), (0, 170)), solver=solver(64))
    bent = ctr.solve(robot, joints_deg((0, 0), (0, 180)), solver=solver(64), guess=near)
    assert bool(bent.converged)
    np.testing.assert_allclose(np.abs(bent.tip_position[0]) * 1e3, 6.4068, atol=1e-3)
    np.testing.assert_allclose(bent.tip_position[2] * 1e3, 83.5793, atol=1e-3)
    st = ctr.stability(robot, joints_deg((0, 0), (0, 180)), solver=solver(64), equilibrium=bent)
    assert bool(st.stable) and float(st.margin) > 0


def test_reference_configuration_is_stable_under_load():
    """det J(s) along the robot and the margin against an independent computation: central finite
    differences (step 1e-4 on the scaled base unknowns) of the bending moment in the Bishop frame and the
    torsional moments, from the SciPy solver's adaptive DOP853 integrations (rtol 1e-12) around its own
    root, sampled where the library samples det J. The two differ by the library's RK4 error (32 steps,
    4e-8 here) plus the differences' error (1e-8 or less)."""
    robot = reference_robot()
    st = ctr.stability(robot, joints_deg((0, 0), (-30, 30)), ctr.Loads(tip_force=jnp.array([0, 1.0, 0])))
    reference = solve_equilibrium(tubes=tube_specs(robot), translation=(0, 0), rotation=np.deg2rad((-30, 30)),
                                  tip_force=(0, 1.0, 0), jacobi_samples=np.asarray(st.arc_length[1:]))
    assert reference.success and np.all(reference.jacobi.crossing_positive)
    np.testing.assert_allclose(st.determinant[1:], reference.jacobi.determinant, rtol=0, atol=2e-7)
    np.testing.assert_allclose(st.margin, np.min(reference.jacobi.determinant), rtol=0, atol=2e-7)
    assert bool(st.stable)
    # not a trivial profile: det J grows from 1 at the base to about 2 at the tip
    np.testing.assert_allclose(reference.jacobi.determinant[-1], 1.9563, atol=1e-4)


def test_conjugate_point_test_agrees_with_the_energy_hessian():
    """Two independent criteria: shooting from the default guess finds an unstable equilibrium of this
    3-tube robot (negative margin); the minimum-energy method finds a stable one (positive definite
    Hessian), and the conjugate-point test classifies that one as stable too. The energy Hessian, an
    independent criterion, confirms both verdicts: at the unstable root (projected onto the energy grid)
    its smallest eigenvalue is negative, at the stable one positive."""
    from helpers import three_tube_robot

    robot = three_tube_robot()
    joints = joints_deg((0.0, -0.02, -0.045), (0, 120, -100))
    loads = ctr.Loads(tip_force=jnp.array([0.2, -0.3, 0.1]))
    settings = solver(64, stability="check")
    unstable = ctr.stability(robot, joints, loads, solver=settings)
    lowest = hessian_min_eigenvalue(robot, joints, loads, unstable.equilibrium)
    assert lowest < 0 and bool(unstable.stable) == (lowest > 0), lowest
    assert bool(unstable.equilibrium.converged) and not bool(unstable.stable)
    minimum = ctr.solve_energy(robot, joints, loads, num_nodes=65)
    assert bool(minimum.stable) and float(minimum.min_hessian_eigenvalue) > 0
    polished = ctr.solve(robot, joints, loads, solver=settings, guess=minimum.equilibrium)
    stable = ctr.stability(robot, joints, loads, solver=settings, equilibrium=polished)
    lowest = hessian_min_eigenvalue(robot, joints, loads, polished)
    assert lowest > 0 and bool(stable.stable) == (lowest > 0), lowest
    assert bool(stable.stable)
    np.testing.assert_allclose(polished.tip_position, minimum.equilibrium.tip_position, atol=2e-6)
