"""ShootingSolver(root_finder=ctr.Broyden()): the same equilibria and derivatives as Newton's method.

`NEWTON` iterates with Newton's method from the default guess too (`cold_root_finder=ctr.Newton()`), so that
these tests compare the two iterations; by default a search from the default guess is Broyden's, whatever
`root_finder` is (tested last)."""

import jax.numpy as jnp
import numpy as np
import pytest

import ctr_jax as ctr
from helpers import REFERENCE, joints_deg, reference_robot, three_tube_robot

NEWTON = ctr.ShootingSolver(num_steps=32, cold_root_finder=ctr.Newton())
BROYDEN = ctr.ShootingSolver(num_steps=32, root_finder=ctr.Broyden(), cold_root_finder=ctr.Broyden())


def test_root_finder_is_validated():
    with pytest.raises(TypeError, match=r"ShootingSolver\.root_finder"):
        ctr.ShootingSolver(root_finder="secant")
    with pytest.raises(TypeError, match=r"ShootingSolver\.cold_root_finder"):
        ctr.ShootingSolver(root_finder=ctr.Broyden(), cold_root_finder="chord")


def test_reference_table_with_broyden():
    """Tip within 1e-3 mm of the reference values, and equal to Newton's solution of the same
    discretised problem (both stop on a step below tol 1e-8; Broyden converges superlinearly, so
    its answer is within a few tolerances, not at round-off)."""
    robot = reference_robot()
    for force, alpha_deg, tip_mm, _ in REFERENCE:
        joints, loads = joints_deg((0, 0), alpha_deg), ctr.Loads(tip_force=jnp.asarray(force, float))
        broyden = ctr.solve(robot, joints, loads, solver=BROYDEN, samples="tip")
        newton = ctr.solve(robot, joints, loads, solver=NEWTON, samples="tip")
        assert bool(broyden.converged)
        np.testing.assert_allclose(np.asarray(broyden.tip_position) * 1e3, tip_mm, rtol=0, atol=1e-3)
        np.testing.assert_allclose(broyden.tip_position, newton.tip_position, rtol=0, atol=1e-10)


def test_broyden_three_tubes_and_implicit_derivative():
    robot = three_tube_robot()
    joints = ctr.Joints(jnp.array([-0.01, -0.03, -0.05]), jnp.array([0.3, -1.0, 2.0]))
    loads = ctr.Loads(tip_force=jnp.array([0.3, -0.5, 0.2]))
    broyden = ctr.solve(robot, joints, loads, solver=BROYDEN, samples="tip")
    newton = ctr.solve(robot, joints, loads, solver=NEWTON, samples="tip")
    assert bool(broyden.converged) and bool(newton.converged)
    np.testing.assert_allclose(broyden.tip_position, newton.tip_position, rtol=0, atol=1e-10)
    # implicit differentiation uses the exact Jacobian at the solution, whatever the iteration
    jac_b = ctr.jacobian(robot, joints, loads, solver=BROYDEN)
    jac_n = ctr.jacobian(robot, joints, loads, solver=NEWTON)
    np.testing.assert_allclose(jac_b, jac_n, rtol=0, atol=1e-7 * np.max(np.abs(jac_n)))


def test_broyden_continuation_reuses_the_neighbours_jacobian_and_agrees():
    robot = reference_robot()
    angle = jnp.deg2rad(jnp.linspace(-120.0, 120.0, 61))
    rotation = jnp.stack([jnp.zeros((61, 2)), jnp.broadcast_to(angle[:, None], (61, 2))], -1)
    joints = ctr.Joints(jnp.zeros_like(rotation), rotation)  # (61, 2 lines, 2 tubes)
    loads = ctr.Loads(tip_force=jnp.array([[0.0, 0.0, 0.0], [1.0, -1.5, 0.5]]))
    no_retry = {"retry_with_load_steps": 0, "retry_from_zero_guess": False, "progress": False}
    # the search is tested here (stability="check": no energy descent compiled into the line)
    broyden, newton = (ctr.ShootingSolver(num_steps=32, root_finder=m, cold_root_finder=m, stability="check")
                       for m in (ctr.Broyden(), ctr.Newton()))
    warm = ctr.sweep(robot, joints, loads, solver=broyden, continuation_axis=0, **no_retry)
    cold = ctr.sweep(robot, joints, loads, solver=newton, **no_retry)
    assert bool(np.all(warm.converged)) and np.all(warm.start[1:] == ctr.Start.NEIGHBOUR)
    np.testing.assert_allclose(warm.equilibrium.tip_position, cold.equilibrium.tip_position, rtol=0, atol=1e-10)
    # without a continuation axis every search starts from the default guess: with the default
    # cold_root_finder both settings iterate Broyden's, the same equilibria and iterations
    default_newton, default_broyden = (ctr.ShootingSolver(num_steps=32, root_finder=m, stability="check")
                                       for m in (ctr.Newton(), ctr.Broyden()))
    cold_default = ctr.sweep(robot, joints, loads, solver=default_newton, **no_retry)
    cold_broyden = ctr.sweep(robot, joints, loads, solver=default_broyden, **no_retry)
    np.testing.assert_array_equal(cold_default.equilibrium.tip_position, cold_broyden.equilibrium.tip_position)
    np.testing.assert_array_equal(cold_default.equilibrium.num_newton_steps,
                                  cold_broyden.equilibrium.num_newton_steps)
    # the neighbour's solution and Jacobian save iterations over a cold Broyden start (4.7 against 6.0
    # measured), besides the exact Jacobian that the cold start forms first
    warm_steps = np.mean(warm.equilibrium.num_newton_steps[1:])
    assert warm_steps < np.mean(cold_broyden.equilibrium.num_newton_steps[1:]) - 0.75, warm_steps


def test_broyden_and_newton_end_on_the_same_stable_equilibrium_with_stability_ensure():
    """Broyden's own iteration from the default guess: 16 random staggered 3-tube configurations (the
    benchmark's 3-tube workload: staggered
    translations, outer rotation random and the others within +/-120 deg of it, tip forces up to
    2 N), default stability="ensure": wherever both methods converge they end on the same
    equilibrium (tips within 1e-9 m) and both call it stable. Measured on this batch (float64): all 16
    converge with both, tips apart at most 6e-11 m; for 2 of them (#0 and #12) Newton's own result
    is `stabilised` (its search, without `max_step`, did not end on a stable root) and the
    stabilising pass lands on the stable root that Broyden's search found."""
    robot = three_tube_robot()
    rng = np.random.default_rng(3)
    n = 16
    beta1 = rng.uniform(-0.03, 0.0, n)
    beta2 = beta1 - rng.uniform(0.0, 0.04, n)
    beta3 = beta2 - rng.uniform(0.0, 0.04, n)
    outer = rng.uniform(-np.pi, np.pi, (n, 1))
    rotation = np.concatenate([outer, outer + rng.uniform(-1, 1, (n, 2)) * np.deg2rad(120)], 1)
    direction = rng.normal(size=(n, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    force = direction * rng.uniform(0, 2.0, (n, 1))
    both = 0
    for i in range(n):  # single solves: the programs of test_broyden_three_tubes_and_implicit_derivative
        joints = ctr.Joints(jnp.asarray([beta1[i], beta2[i], beta3[i]]), jnp.asarray(rotation[i]))
        loads = ctr.Loads(tip_force=jnp.asarray(force[i]))
        broyden = ctr.solve(robot, joints, loads, solver=BROYDEN, samples="tip")
        newton = ctr.solve(robot, joints, loads, solver=NEWTON, samples="tip")
        if not (bool(broyden.converged) and bool(newton.converged)):
            continue
        both += 1
        assert bool(broyden.stable) and bool(newton.stable), i
        distance = float(np.linalg.norm(np.asarray(broyden.tip_position - newton.tip_position)))
        assert distance <= 1e-9, (i, distance)
    # a regression pin, not a derived value: all 16 converged with both methods when measured; one
    # failure is allowed for, more is a change of the searches on this batch to explain
    assert both >= 15, both


def test_a_search_from_the_default_guess_does_not_depend_on_the_method():
    """Configurations of the benchmark's 3-tube workload (`experiments/broyden_vs_newton.py`, elements 5,
    262 and 612 of its 4,000) with several stable equilibria: Broyden's iteration from the default guess
    (`cold_root_finder=ctr.Broyden()`) and Newton's end on different stable ones (measured: tips 32, 18 and
    43 mm apart); with the default `cold_root_finder` a Newton solver's search from the default guess is Broyden's,
    so both settings return the same equilibrium (the same compiled program), stable."""
    robot = three_tube_robot()
    cases = [  # translations (m), rotations (rad), tip force (N)
        ([-0.00145967268540102, -0.01943921931200328, -0.05358117374948206],
         [-2.8133589157406003, -4.032444942493693, -0.757450721243492],
         [-0.5141736020922484, -0.6776025151857604, -0.28700543378604576]),
        ([-0.00613672173874719, -0.04577294800203184, -0.08372030063660685],
         [-1.4854194039887951, 0.3267310274937345, -3.459415601448362],
         [0.5599459535662825, -0.5857673985096873, 0.44336104014251515]),
        ([-0.00919357382943756, -0.01419460161443395, -0.04420091273198915],
         [1.2291240909297763, -0.4660618192291961, 2.687335109465705],
         [-0.25386008907852803, 0.2860087735247766, -0.0144419681402967]),
    ]
    default_newton = ctr.ShootingSolver(num_steps=32)  # root_finder Newton, cold_root_finder Broyden
    apart = []
    for translation, rotation, force in cases:
        joints = ctr.Joints(jnp.asarray(translation), jnp.asarray(rotation))
        loads = ctr.Loads(tip_force=jnp.asarray(force))
        newton = ctr.solve(robot, joints, loads, solver=default_newton, samples="tip")
        broyden = ctr.solve(robot, joints, loads, solver=BROYDEN, samples="tip")
        raw = ctr.solve(robot, joints, loads, solver=NEWTON, samples="tip")  # Newton's iteration from cold
        assert bool(broyden.converged) and bool(broyden.stable) and bool(raw.converged) and bool(raw.stable)
        np.testing.assert_array_equal(newton.tip_position, broyden.tip_position)
        assert bool(newton.stable) and int(newton.num_newton_steps) == int(broyden.num_newton_steps)
        apart.append(float(np.linalg.norm(np.asarray(raw.tip_position - broyden.tip_position))))
    assert max(apart) > 1e-3, apart  # the cases are multistable: the rule matters
