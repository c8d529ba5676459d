"""Physical equilibria: stability verdicts against the energy Hessian and analytic thresholds, the
descent from unstable roots to stable ones, saddle escape, and the multiplicity of equilibria."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ctr_jax as ctr
from helpers import (
    CRITICAL_LENGTH,
    REFERENCE_EI,
    REFERENCE_GJ,
    REFERENCE_KAPPA,
    fold_angle_deg,
    hessian_min_eigenvalue,
    joints_deg,
    reference_robot,
    solver,
    twin_tube_robot,
)

BENT_TIP_X_MM = 6.4068  # shared/reference/huang2017-table1.md, outer 0 / inner 180 deg
HALF_TURN = joints_deg((0, 0), (0, 180))


def test_solve_energy_escapes_the_straight_saddle_at_half_turn():
    """From its default (straight, symmetric) start the minimiser reaches the saddle; it must step off
    it along the negative-curvature direction and return one of the two bent minima."""
    minimum = ctr.solve_energy(reference_robot(), HALF_TURN)
    assert bool(minimum.converged) and bool(minimum.stable) and float(minimum.min_hessian_eigenvalue) > 0
    # second order in the element size: 64 elements leave ~0.01 mm
    np.testing.assert_allclose(abs(float(minimum.equilibrium.tip_position[0])) * 1e3, BENT_TIP_X_MM, atol=0.03)


def test_default_solve_replaces_the_straight_saddle_by_a_bent_minimum():
    check = ctr.solve(reference_robot(), HALF_TURN, solver=solver(64, stability="check"))
    assert bool(check.converged) and not bool(check.stable) and float(check.margin) < 0
    np.testing.assert_allclose(check.tip_position[0], 0.0, atol=1e-12)
    eq = ctr.solve(reference_robot(), HALF_TURN, solver=solver(64))
    assert bool(eq.converged) and bool(eq.stable) and bool(eq.stabilised) and float(eq.margin) > 0
    np.testing.assert_allclose(abs(float(eq.tip_position[0])) * 1e3, BENT_TIP_X_MM, atol=1e-3)
    np.testing.assert_allclose(float(eq.tip_position[2]) * 1e3, 83.5793, atol=1e-3)
    # a stable root is returned as it is
    plain = ctr.solve(reference_robot(), joints_deg((0, 0), (-30, 30)), solver=solver(64))
    assert bool(plain.stable) and not bool(plain.stabilised)


def test_unstable_mode_is_the_eigenvector_that_crossed_zero_at_the_first_conjugate_point():
    """At the straight saddle of the half turn: `unstable_mode` (inverse iteration) is, against NumPy's
    eigendecomposition, the eigenvector of S(s) = Q^T J at the first sample where the test fails whose
    eigenvalue is nearest zero, and that sample is where S(s) first has a negative eigenvalue."""
    from ctr_jax._rod._problem import shooting_problem
    from ctr_jax._shooting._conjugate_point import jacobi_fields, unstable_mode

    settings = solver(64, stability="check")
    eq = ctr.solve(reference_robot(), HALF_TURN, solver=settings)
    problem = shooting_problem(reference_robot(), HALF_TURN, ctr.Loads(), settings.num_steps)
    moments, angles = jacobi_fields(eq.shooting_unknowns / problem.moment_scale, problem, settings.integrator)
    mode = np.asarray(unstable_mode(moments, angles))
    crossing = np.einsum("pki,pkj->pij", np.asarray(angles), np.asarray(moments))
    symmetric = 0.5 * (crossing + np.swapaxes(crossing, 1, 2))
    eigenvalues, vectors = np.linalg.eigh(symmetric)
    fails = (eigenvalues[:, 0] <= 0) | (np.linalg.det(np.asarray(moments)) <= 0)
    fails[0] = False
    first = int(np.argmax(fails))
    assert fails.any() and first > 0
    nearest = np.argmin(np.abs(eigenvalues[first]))
    expected = vectors[first][:, nearest]
    cosine = abs(float(mode @ expected)) / np.linalg.norm(mode)
    assert cosine > 1 - 1e-8, cosine


def test_switching_the_check_off_never_reads_as_stable():
    eq = ctr.solve(reference_robot(), joints_deg((0, 0), (-30, 30)), solver=solver(64, stability="off"))
    assert bool(eq.converged) and not bool(eq.stable) and np.isnan(float(eq.margin))


@pytest.mark.parametrize("ratio", [0.9, 1.1])
def test_stability_flags_agree_with_the_energy_hessian_on_both_sides_of_the_threshold(ratio):
    """Two identical tubes at 180 deg, straight: stable below L kappa sqrt(EI/GJ) = pi/2, not above.
    The conjugate-point verdict and the sign of the energy Hessian must agree on both sides."""
    length = ratio * CRITICAL_LENGTH
    tube = ctr.Tube(length=length, curved_length=length, curvature=REFERENCE_KAPPA,
                    bending_stiffness=REFERENCE_EI, torsional_stiffness=REFERENCE_GJ)
    robot = ctr.Robot(tubes=(tube, tube))
    eq = ctr.solve(robot, HALF_TURN, solver=solver(32, stability="check"))
    np.testing.assert_allclose(eq.tip_position[:2], 0.0, atol=1e-12)
    eigenvalue = hessian_min_eigenvalue(robot, HALF_TURN, ctr.Loads(), eq)
    assert bool(eq.stable) == (ratio < 1) == (eigenvalue > 0)


@pytest.mark.parametrize("ratio", [0.95, 1.05])
def test_straight_cantilever_buckles_at_the_euler_load(ratio):
    """A straight round tube under a compressive dead tip load P: stable iff P < pi^2 EI / (4 L^2).
    Both bending directions buckle at once (a double conjugate point, where det J does not change
    sign): the margin must change sign anyway, and so must the energy Hessian."""
    ei, gj, length = 0.02, 0.015, 0.1
    tube = ctr.Tube(length=length, curved_length=length, curvature=0.0, bending_stiffness=ei, torsional_stiffness=gj)
    robot = ctr.Robot(tubes=(tube,))
    joints = ctr.Joints(jnp.zeros(1), jnp.zeros(1))
    load = ctr.Loads(tip_force=jnp.array([0.0, 0.0, -ratio * np.pi**2 * ei / (4 * length**2)]))
    eq = ctr.solve(robot, joints, load, solver=solver(32, stability="check"))
    assert bool(eq.converged)
    np.testing.assert_allclose(eq.tip_position, [0.0, 0.0, length], atol=1e-12)
    assert bool(eq.stable) == (ratio < 1) == (float(eq.margin) > 0)
    assert (hessian_min_eigenvalue(robot, joints, load, eq, num_nodes=65) > 0) == (ratio < 1)


def test_transmission_lengths_move_the_half_turn_threshold():
    """With a straight transmission of length T behind the base (beta = -T), the straight half-turn
    state of two identical tubes with an exposed curved length L loses stability where
    lambda T tan(lambda L) = 1 (lambda = kappa sqrt(EI/GJ); linearised relative twist), i.e. at
    T = 0.258 L for L = 0.8 L_crit. The verdict must follow that threshold and the energy Hessian."""
    length = 0.8 * CRITICAL_LENGTH  # stable without a transmission
    lam = REFERENCE_KAPPA * np.sqrt(REFERENCE_EI / REFERENCE_GJ)
    threshold = 1 / (lam * np.tan(lam * length))
    for transmission in (0.7 * threshold, 1.3 * threshold):
        tube = ctr.Tube(length=length + transmission, curved_length=length, curvature=REFERENCE_KAPPA,
                        bending_stiffness=REFERENCE_EI, torsional_stiffness=REFERENCE_GJ)
        robot = ctr.Robot(tubes=(tube, tube))
        joints = joints_deg((-transmission, -transmission), (0, 180))
        eq = ctr.solve(robot, joints, solver=solver(32, stability="check"))
        assert bool(eq.converged)
        np.testing.assert_allclose(eq.tip_position[:2], 0.0, atol=1e-12)
        eigenvalue = hessian_min_eigenvalue(robot, joints, ctr.Loads(), eq)
        expected = transmission < threshold
        assert bool(eq.stable) == expected == (eigenvalue > 0), (transmission, float(eq.margin), eigenvalue)


def test_equilibria_finds_both_bent_minima_and_the_straight_saddle():
    found = ctr.equilibria(reference_robot(), HALF_TURN, num_starts=16, solver=ctr.ShootingSolver(num_steps=64))
    assert found.count == 3 and found.num_stable == 2
    bent = found.tip_position[found.stable]
    np.testing.assert_allclose(np.sort(bent[:, 0]) * 1e3, [-BENT_TIP_X_MM, BENT_TIP_X_MM], atol=1e-3)
    straight = found.tip_position[~found.stable][0]
    np.testing.assert_allclose(straight * 1e3, [0.0, 0.0, 84.0], atol=1e-9)
    # lowest energy first: the two minima share the lowest energy, the saddle is above them
    assert found.energy[0] == pytest.approx(found.energy[1], rel=1e-9) and found.energy[2] > found.energy[1]
    assert np.all(found.margin[found.stable] > 0) and np.all(found.margin[~found.stable] < 0)


SNAP_RISK_ROTATIONS = (90.0, 150.0, 165.0, 180.0, 195.0, 210.0)  # relative rotations, deg


def test_snap_risk_map_counts_two_stable_shapes_only_inside_the_fold_band(tmp_path):
    """Twin tubes 1.3 times the critical length: two stable shapes exactly where the relative rotation
    lies within the fold band (180 +- (fold - 180) deg, the fold from the independent scalar problem
    of `helpers.fold_angle_deg`: 200.2 deg), one elsewhere."""
    robot = twin_tube_robot(1.3)
    half_band = fold_angle_deg(1.3) - 180.0
    expected = [2 if abs(r - 180.0) < half_band else 1 for r in SNAP_RISK_ROTATIONS]
    assert expected == [1, 1, 2, 2, 2, 1]  # the points straddle both edges of the band
    settings = ctr.ShootingSolver(num_steps=32)
    risk = ctr.snap_risk_map(robot, {"rotation_deg[1]": np.asarray(SNAP_RISK_ROTATIONS)}, num_starts=16,
                             solver=settings)
    assert risk["num_stable"].dims == ("rotation_deg_1",)
    np.testing.assert_array_equal(risk["num_stable"].values, expected)
    # the same map from the command line (same settings: the compiled solves are reused), with a figure
    import xarray as xr
    from typer.testing import CliRunner

    from ctr_jax._cli._app import app

    path, figure, data = tmp_path / "twin.toml", tmp_path / "risk.png", tmp_path / "risk.nc"
    ctr.save_robot(robot, path)
    grid = "rotation_deg[1]=" + ",".join(str(r) for r in SNAP_RISK_ROTATIONS)
    result = CliRunner().invoke(app, ["snap-risk", str(path), "--grid", grid, "--out", str(figure), "--data",
                                      str(data), "--no-progress"])
    assert result.exit_code == 0, result.output
    assert "6 points, 3 with 2 or more stable equilibria, 3 with one" in result.stdout
    assert figure.stat().st_size > 10_000
    with xr.open_dataset(data) as opened:
        np.testing.assert_array_equal(opened["num_stable"].values, expected)
    # joints that break the nesting rules are marked not valid, not solved (-1 in the map)
    # (the map's points after one such: the same chunk of 6 solved, the same compiled program)
    rotation = np.deg2rad(np.stack([np.zeros(7), np.r_[0.0, SNAP_RISK_ROTATIONS]], -1))
    translation = np.zeros((7, 2))
    translation[0, 1] = -0.01  # the inner tube behind the outer one
    counts = ctr.count_stable_equilibria(robot, ctr.Joints(jnp.asarray(translation), jnp.asarray(rotation)),
                                         num_starts=16, solver=settings)
    assert isinstance(counts, ctr.StableCounts) and counts.num_starts == 16
    np.testing.assert_array_equal(counts.valid, [False] + [True] * 6)
    np.testing.assert_array_equal(counts.num_stable, [0, *expected])


def element(tree, k):
    return jax.tree_util.tree_map(lambda x: jnp.asarray(x)[k], tree)


def test_soft_robot_sweep_finds_unstable_roots_and_ends_on_stable_equilibria():
    """`comet_nylon` (soft nylon tubes, long transmissions) at random joints over the full circle: many
    roots from the default guess are unstable; the default sweep replaces them (start STABILISED) by
    equilibria of lower energy, and the verdicts agree with the independent test, the sign of the
    smallest eigenvalue of the discretised energy's Hessian: positive at every element called stable,
    negative at every root called unstable. (Here the margins are 1 or below -7: verdicts close to the
    threshold are tested against analytic thresholds, the Euler load and the half-turn lengths.)"""
    robot = ctr.load_robot("comet_nylon")
    rng = np.random.default_rng(3)
    n = 16
    middle = rng.uniform(-0.080, -0.060, n)
    inner = np.maximum(rng.uniform(-0.160, -0.110, n), middle - 0.080)
    joints = ctr.Joints(jnp.asarray(np.stack([np.zeros(n), middle, inner], 1)),
                        jnp.asarray(rng.uniform(-np.pi, np.pi, (n, 3))))
    settings = ctr.ShootingSolver(num_steps=24)
    plain = ctr.sweep(robot, joints, solver=ctr.ShootingSolver(num_steps=24, stability="check"), progress=False,
                      samples="backbone")

    def joints_of(k):
        return ctr.Joints(joints.translation[k], joints.rotation[k])

    def lowest_eigenvalue(sweep, k):
        return hessian_min_eigenvalue(robot, joints_of(k), ctr.Loads(), element(sweep.equilibrium, k))

    unstable_roots = np.flatnonzero(np.asarray(plain.converged) & ~np.asarray(plain.stable))
    # preconditions, not results: the checks below need unstable roots and stabilised elements in this
    # sample (3 is a floor; the Hessian checks, not these counts, are the test)
    assert unstable_roots.size >= 3
    # every root of the search called unstable has a negative Hessian eigenvalue, every one called stable none
    assert all((lowest_eigenvalue(plain, k) > 0) == bool(plain.stable[k]) for k in np.flatnonzero(plain.converged))
    result = ctr.sweep(robot, joints, solver=settings, progress=False, samples="backbone")
    stable = np.asarray(result.stable)
    assert stable.mean() >= 0.9 and np.sum(result.start == ctr.Start.STABILISED) >= 3
    assert np.all(np.asarray(result.margin)[stable] > 0)

    # the verdicts against the Hessian's sign, element by element: every element the default sweep calls stable
    assert all(lowest_eigenvalue(result, k) > 0 for k in np.flatnonzero(stable))
    # the stabilised equilibrium lies lower in energy than the unstable root it replaced
    energy = jax.jit(lambda j, eq: ctr.potential_energy(robot, j, equilibrium=eq))
    replaced = np.intersect1d(np.flatnonzero(np.asarray(result.start) == ctr.Start.STABILISED), unstable_roots)
    assert replaced.size >= 3
    for k in replaced:
        assert float(energy(joints_of(k), element(result.equilibrium, k))) < float(
            energy(joints_of(k), element(plain.equilibrium, k))), k
    eqs = element(result.equilibrium, stable)
    picked = ctr.Joints(joints.translation[stable], joints.rotation[stable])
    minima = jax.jit(jax.vmap(lambda j, eq: ctr.solve_energy(robot, j, num_nodes=33, guess=eq)))(picked, eqs)
    moved = np.linalg.norm(np.asarray(minima.equilibrium.tip_position - eqs.tip_position), axis=1)
    assert np.all(np.asarray(minima.converged & minima.stable)) and np.all(moved < 5e-4)
    # the sweep stabilises in passes of its own (the searches near the roots in its refilling slots,
    # then the descent for what is left); a single ctr.solve runs both stages in one program: the same
    # equilibrium, after as many iterations, at every stabilised element whose root the cold search found
    # (ctr.solve does not retry, so a root found by a retry is another start)
    same_start = np.flatnonzero((result.start == ctr.Start.STABILISED) & (plain.start == ctr.Start.COLD))
    assert same_start.size >= 3
    for k in same_start:
        single = ctr.solve(robot, ctr.Joints(joints.translation[k], joints.rotation[k]), solver=settings)
        assert bool(single.stable) and bool(single.stabilised)
        np.testing.assert_allclose(single.tip_position, result.equilibrium.tip_position[k], rtol=0, atol=1e-9)
        assert int(single.num_newton_steps) == int(result.equilibrium.num_newton_steps[k]), k
