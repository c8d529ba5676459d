"""Integrator convergence order, and robots with transitions against an independent adaptive solve."""

import jax.numpy as jnp
import numpy as np
import pytest

import ctr_jax as ctr
from helpers import hessian_min_eigenvalue, joints_deg, reference_robot, solver, three_tube_robot, tube_specs
from scipy_reference import solve_equilibrium


def observed_orders(robot, joints, loads, steps):
    """Tip errors against 8x the finest grid, and the orders between successive grids. The order is
    the integrator's on one root, so the solves test that root (stability "check", asserted stable)
    instead of the default "ensure", whose energy descent a stable root never runs but every one of
    these step counts would compile."""
    solves = [ctr.solve(robot, joints, loads, solver=solver(m, stability="check")) for m in [*steps, steps[-1] * 8]]
    assert all(bool(eq.converged) and bool(eq.stable) for eq in solves)
    finest = solves[-1].tip_position
    errors = [np.linalg.norm(np.asarray(eq.tip_position - finest)) for eq in solves[:-1]]
    return errors, np.log2(np.array(errors[:-1]) / np.array(errors[1:]))


def test_rk4_tip_error_falls_at_fourth_order():
    loads = ctr.Loads(tip_force=jnp.array([2.0, 1.0, 0.0]))
    errors, orders = observed_orders(reference_robot(), joints_deg((0, 0), (-30, 30)), loads, [8, 16, 32, 64])
    assert np.all(np.abs(orders - 4.0) < 0.15), (errors, orders)


def test_fourth_order_holds_with_transitions():
    # breakpoints at tube ends and curvature starts fall on step boundaries, so the order survives; a
    # stable configuration (the (0, 120, -100) deg of THREE_TUBE_CASES[0] is an unstable root)
    joints = joints_deg((0.0, -0.02, -0.045), (0, 60, -50))
    loads = ctr.Loads(tip_force=jnp.array([0.2, -0.3, 0.1]))
    steps = [24, 48, 96, 192]
    errors, orders = observed_orders(three_tube_robot(), joints, loads, steps)
    # steps are rounded per segment, so single ratios scatter: fit the slope over the whole range
    slope = -np.polyfit(np.log(steps), np.log(errors), 1)[0]
    assert abs(slope - 4.0) < 0.3, (errors, orders, slope)


THREE_TUBE_CASES = [
    # translation (m), rotation (deg), tip force (N), tip moment (N m), point force at s (m). The root that
    # both solvers reach from their default guesses is unstable in the first, second and fourth cases (the
    # first is the unstable root the default descent replaces, see test_physical_equilibria): the test
    # establishes each verdict independently of the library's
    ((0.0, -0.02, -0.045), (0, 120, -100), (0.2, -0.3, 0.1), (0.0, 0.0, 0.0), None),
    ((-0.01, -0.03, -0.08), (30, -60, 170), (0.0, 0.5, -0.4), (0.005, -0.002, 0.003), None),
    ((0.0, -0.05, -0.07), (-45, 45, 90), (-0.3, 0.0, 0.0), (0.0, 0.0, 0.01), 0.09),
    ((-0.04, -0.04, -0.04), (10, 10, 200), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), None),
    # the two inner tubes end together at the tip; a point force exactly at a tube end
    ((-0.05, -0.1, -0.1), (0, 90, -90), (0.0, 0.2, 0.0), (0.0, 0.0, 0.0), 0.1),
]


@pytest.mark.parametrize("translation, rotation_deg, force, moment, point_at", THREE_TUBE_CASES)
def test_three_tubes_with_transitions_match_independent_adaptive_solve(translation, rotation_deg, force,
                                                                        moment, point_at):
    """The same root as an independent SciPy solve (stability test only: no root is replaced here), and
    the stability verdict checked independently. Dead forces have an energy: stable iff the smallest
    eigenvalue of the discrete energy's Hessian at the root (projected onto its grid) is positive. A
    moment load has none: there the SciPy solver's Jacobi fields (central differences of its own
    integrations around its own root, sampled where the library samples) must give the library's margin
    (min det J(s) over s > 0, to the library's RK4 error) and verdict (det J(s) > 0 and sym(Q(s)^T J(s))
    positive definite on every sample); they are compared for every case."""
    robot = three_tube_robot()
    point = dict(point_force_positions=(), point_forces=())
    if point_at is not None:
        point = dict(point_force_positions=(point_at,), point_forces=((0.1, 0.2, -0.1),))
    loads = ctr.Loads(tip_force=jnp.asarray(force, float), tip_moment=jnp.asarray(moment, float),
                      distributed_force=jnp.array([0.0, -0.5, 0.0]),
                      point_force_positions=jnp.asarray(point["point_force_positions"], float).reshape(-1),
                      point_forces=jnp.asarray(point["point_forces"], float).reshape(-1, 3))
    joints = joints_deg(translation, rotation_deg)
    eq = ctr.solve(robot, joints, loads, solver=solver(128, stability="check"))
    assert bool(eq.converged)
    reference = solve_equilibrium(
        tubes=tube_specs(robot), translation=translation, rotation=np.deg2rad(rotation_deg),
        tip_force=force, tip_moment=moment, distributed_force=(0.0, -0.5, 0.0), **point,
        jacobi_samples=np.asarray(eq.arc_length[1:]))
    assert reference.success
    np.testing.assert_allclose(eq.tip_position, reference.tip_position, rtol=0, atol=1e-9)
    np.testing.assert_allclose(eq.tip_rotation, reference.tip_rotation, rtol=0, atol=1e-8)
    np.testing.assert_allclose(eq.tube_twist, reference.twist, rtol=0, atol=1e-8)
    np.testing.assert_allclose(eq.shooting_unknowns, reference.base_unknowns, rtol=0, atol=1e-9)
    fields = reference.jacobi
    positive = bool(np.all(fields.crossing_positive))
    smallest = float(np.min(fields.determinant))
    np.testing.assert_allclose(eq.margin, smallest if positive else -abs(smallest), rtol=0, atol=2e-6)
    if not any(moment):
        lowest = hessian_min_eigenvalue(robot, joints, loads, eq)
        assert bool(eq.stable) == (lowest > 0), lowest
    assert bool(eq.stable) == (positive and smallest > 0)


def test_distributed_moment_and_per_tube_forces_match_independent_solve():
    robot = three_tube_robot()
    translation, rotation_deg = (0.0, -0.03, -0.06), (20, -70, 140)
    tube_force = np.array([[0.0, -1.0, 0.0], [0.0, -0.6, 0.0], [0.0, -0.3, 0.0]])
    loads = ctr.Loads(tip_force=jnp.array([0.1, 0.0, 0.0]), distributed_moment=jnp.array([0.01, -0.02, 0.03]),
                      tube_distributed_force=jnp.asarray(tube_force))
    eq = ctr.solve(robot, joints_deg(translation, rotation_deg), loads, solver=solver(128))
    reference = solve_equilibrium(
        tubes=tube_specs(robot), translation=translation, rotation=np.deg2rad(rotation_deg),
        tip_force=(0.1, 0.0, 0.0), distributed_moment=(0.01, -0.02, 0.03), tube_distributed_force=tube_force)
    assert bool(eq.converged) and reference.success
    np.testing.assert_allclose(eq.tip_position, reference.tip_position, rtol=0, atol=1e-9)
    np.testing.assert_allclose(eq.tube_twist, reference.twist, rtol=0, atol=1e-8)


def test_default_solver_accuracy_on_three_tubes():
    """The default ShootingSolver (32 steps) is within 1e-3 mm of the converged answer here (a stable
    configuration: no root is replaced)."""
    robot = three_tube_robot()
    joints = joints_deg((0.0, -0.02, -0.045), (0, 60, -50))
    loads = ctr.Loads(tip_force=jnp.array([0.2, -0.3, 0.1]))
    fine = ctr.solve(robot, joints, loads, solver=solver(256)).tip_position
    default = ctr.solve(robot, joints, loads)
    assert bool(default.stable) and not bool(default.stabilised)
    default = default.tip_position
    assert np.linalg.norm(np.asarray(default - fine)) < 1e-6


def test_tube_ends_flush_up_to_rounding_solve_like_exactly_flush_ones():
    # beta_i = rho + e - L_i leaves the two distal ends a few 1e-17 m apart for some rho: that sliver
    # is a segment of its own, and it used to have no tube in it (midpoint test), which made the
    # solve NaN. The tip must be continuous with the exactly flush solve.
    tubes = [ctr.Tube.from_geometry(length, 0.05, kappa, od, id_, 1935e6, shear_modulus=1935e6 / 4)
             for length, kappa, od, id_ in ((0.14, 12.0, 3.30e-3, 2.792e-3), (0.22, 18.0, 2.64e-3, 2.132e-3))]
    robot = ctr.Robot(tubes)
    lengths = np.asarray(robot.lengths)
    rho = np.linspace(0.0125, 0.0130, 11)
    beta = rho[:, None] + 0.05 - lengths[None, :]
    ends = beta + lengths[None, :]
    # the failing case occurs in this set: inner end a rounding error beyond the outer one, with the
    # midpoint of the sliver rounded onto the inner end
    assert np.any((ends[:, 1] > ends[:, 0]) & (0.5 * (ends[:, 0] + ends[:, 1]) >= ends[:, 1]))
    exact = np.stack([beta[:, 0], beta[:, 0] + lengths[0] - lengths[1]], axis=1)  # ends as equal as possible
    rotation = jnp.asarray([0.3, -0.2])
    zero = jnp.zeros(4)  # (the default, torsionally rigid guess does not converge for these soft tubes)
    tip = lambda b: ctr.solve(robot, ctr.Joints(jnp.asarray(b), rotation), solver=solver(32), samples="tip",  # noqa: E731
                              guess=zero)
    for b, e in zip(beta, exact):
        eq = tip(b)
        assert bool(eq.converged)
        np.testing.assert_allclose(eq.tip_position, tip(e).tip_position, atol=1e-12)
        full = ctr.solve(robot, ctr.Joints(jnp.asarray(b), rotation), solver=solver(32), guess=zero)
        joints = ctr.Joints(jnp.asarray(b), rotation)
        assert np.isfinite(float(ctr.potential_energy(robot, joints, None, equilibrium=full)))


def test_flat_and_leaf_state_layouts_integrate_the_same_backbone():
    # the derivative pass integrates the state as one vector, everything else as its leaves (a speed
    # choice, `_integrate`'s docstring): both must give the same states and the same forward derivatives
    import jax

    from ctr_jax._rod._integrate import FlatState, integrate
    from ctr_jax._rod._problem import initial_state, shooting_problem

    robot = three_tube_robot()
    joints = joints_deg((0.0, -0.02, -0.045), (0, 60, -50))
    loads = ctr.Loads(tip_force=jnp.array([0.2, -0.3, 0.1]))
    unknowns = jnp.array([0.01, -0.02, 0.003, -0.001, 0.002])

    def states(translation, flat_state):
        problem = shooting_problem(robot, ctr.Joints(translation, joints.rotation), loads, 24)
        integrator = FlatState(ctr.RK4()) if flat_state else ctr.RK4()
        return integrate(integrator, initial_state(unknowns, problem), problem.constants, problem.grid,
                         save_all=True)

    leaf, flat = states(joints.translation, False), states(joints.translation, True)
    for a, b in zip(jax.tree_util.tree_leaves(leaf), jax.tree_util.tree_leaves(flat)):
        np.testing.assert_allclose(b, a, rtol=0, atol=1e-15)
    assert float(jnp.max(jnp.abs(leaf.position[-1]))) > 1e-2  # a bent backbone, not a trivial one
    d_leaf = jax.jacfwd(lambda t: states(t, False).position[-1])(joints.translation)
    d_flat = jax.jacfwd(lambda t: states(t, True).position[-1])(joints.translation)
    np.testing.assert_allclose(d_flat, d_leaf, rtol=1e-12, atol=1e-14)
    assert float(jnp.max(jnp.abs(d_leaf))) > 0.1
