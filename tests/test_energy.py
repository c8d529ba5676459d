"""The minimum-energy formulation: potential energy of conformations, and the energy solver against shooting.

Solutions are shared between tests through module-scoped fixtures, so that every grid size compiles once.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest

import ctr_jax as ctr
from ctr_jax._energy._minimise import _discrete_energy, _discretisation, _project, _rigid_guess, solve_energy
from ctr_jax._energy._potential import potential_energy
from helpers import (
    REFERENCE_EI,
    REFERENCE_KAPPA,
    REFERENCE_LENGTH,
    hessian_min_eigenvalue,
    joints_deg,
    reference_robot,
    solver,
    three_tube_robot,
)

# the converged reference (RK4 error ~1e-10 m here); roots kept as found (no descent to a stable one)
SHOOTING = solver(128, stability="check")
ZERO_GUESS = jnp.zeros(4)  # reference-robot shooting always gets an array guess: one compilation
REFERENCE_GRIDS = (32, 64)  # elements (each grid size compiles once: keep them few)
THREE_TUBE_GRIDS = (32, 64)
REFERENCE_JOINTS = joints_deg((0, 0), (-30, 30))
REFERENCE_LOADS = ctr.Loads(tip_force=jnp.array([2.0, 1.0, 0.0]))
THREE_TUBE_JOINTS = joints_deg((0.0, -0.02, -0.045), (-20, 40, 150))
THREE_TUBE_LOADS = ctr.Loads(
    tip_force=jnp.array([0.2, -0.3, 0.1]), distributed_force=jnp.array([0.0, -0.5, 0.0]),
    point_force_positions=jnp.array([0.09]), point_forces=jnp.array([[0.1, 0.2, -0.1]]),
    tube_distributed_force=jnp.array([[0.0, -1.0, 0.0], [0.0, -0.6, 0.0], [0.0, -0.3, 0.0]]))
BIFURCATION_JOINTS = joints_deg((0, 0), (0, 180))


def fitted_order(num_elements, errors):
    return -np.polyfit(np.log(num_elements), np.log(errors), 1)[0]


@pytest.fixture(scope="module")
def reference():
    robot = reference_robot()
    shooting = ctr.solve(robot, REFERENCE_JOINTS, REFERENCE_LOADS, solver=SHOOTING, guess=ZERO_GUESS)
    assert bool(shooting.converged)
    energy = {m: solve_energy(robot, REFERENCE_JOINTS, REFERENCE_LOADS, num_nodes=m + 1) for m in REFERENCE_GRIDS}
    return robot, shooting, energy


@pytest.fixture(scope="module")
def three_tubes():
    robot = three_tube_robot()
    shooting = ctr.solve(robot, THREE_TUBE_JOINTS, THREE_TUBE_LOADS, solver=SHOOTING)
    assert bool(shooting.converged)
    energy = {m: solve_energy(robot, THREE_TUBE_JOINTS, THREE_TUBE_LOADS, num_nodes=m + 1)
              for m in THREE_TUBE_GRIDS}
    return robot, shooting, energy


# -------------------------------------------------------------------------------------------------
# potential_energy


def sampled_conformation(arc_length, curvature, angles, torsion, positions):
    """An Equilibrium carrying only the fields potential_energy reads (the rest are placeholders)."""
    p, n = angles.shape
    zeros = jnp.zeros
    return ctr.Equilibrium(
        arc_length=arc_length, positions=positions, rotations=jnp.broadcast_to(jnp.eye(3), (p, 3, 3)),
        tube_angles=angles, bending_curvature=curvature, tube_torsion=torsion,
        tube_present=jnp.ones((p, n), bool), internal_moment=zeros((p, 3)), internal_force=zeros((p, 3)),
        base_force=zeros(3), base_moment=zeros(3), tip_position=positions[-1], tip_rotation=jnp.eye(3),
        tube_twist=zeros(n), shooting_unknowns=zeros(n + 2), boundary_residual=zeros(n + 2),
        converged=jnp.array(True), result=optx.RESULTS.successful, num_newton_steps=jnp.array(0),
        stable=jnp.array(False), margin=jnp.array(jnp.nan), stabilised=jnp.array(False))


def test_potential_energy_of_an_analytic_conformation_is_fourth_order_accurate():
    """Every term against closed-form integrals, for a smooth conformation with a curvature jump.

    One tube, translated back by 3 cm: a precurved (5 1/m) first section behind s = 0, then a straight
    and a curved section (curvature jump at s = 0.02), its end at 0.07, a point force at 0.05. The
    conformation: a smooth bending moment m(s) (so the curvature jumps with the precurvature), a
    twisting angle, and an arbitrary smooth backbone (the function evaluates, it does not solve).
    """
    ei, gj, kappa, beta, alpha = 0.03, 0.02, 12.0, -0.03, 0.3
    tube = ctr.Tube.from_sections(length=0.1, section_starts=(0.0, 0.02, 0.05),
                                  section_curvatures=((5.0, 0.0), (0.0, 0.0), (kappa, 0.0)),
                                  bending_stiffness=ei, torsional_stiffness=gj)
    robot = ctr.Robot(tubes=(tube,))
    joints = ctr.Joints(jnp.array([beta]), jnp.array([alpha]))
    tip_force, point_force, rate, tube_rate = (np.array([0.3, -0.2, 0.5]), np.array([0.1, 0.4, -0.2]),
                                              np.array([0.0, -0.5, 0.2]), np.array([0.3, 0.0, -0.1]))
    loads = ctr.Loads(tip_force=jnp.asarray(tip_force), point_force_positions=jnp.array([0.05]),
                      point_forces=jnp.asarray(point_force[None]), distributed_force=jnp.asarray(rate),
                      tube_distributed_force=jnp.asarray(tube_rate[None]))
    tip, k, q, m0, m1, c0, c1 = 0.07, 30.0, 20.0, 0.02, -0.01, 0.15, 0.4

    def fields(s, left_of_break):
        m = np.stack([m0 * np.cos(k * s), m1 * np.sin(k * s)], 1)
        theta = alpha + c0 + c1 * np.sin(q * s)
        curved = (s > 0.02) | ((s == 0.02) & ~left_of_break)
        preferred = kappa * curved[:, None] * np.stack([np.cos(theta), np.sin(theta)], 1)
        positions = np.stack([0.01 * np.sin(s / tip), 0.002 * s**2 / tip, s], 1)
        return m / ei + preferred, theta[:, None], (c1 * q * np.cos(q * s))[:, None], positions

    def integral_cos2(w):
        return tip / 2 + np.sin(2 * w * tip) / (4 * w)

    exact = (m0**2 * integral_cos2(k) + m1**2 * (tip - integral_cos2(k))) / (2 * ei)
    exact += gj / 2 * (c1 * q) ** 2 * integral_cos2(q)
    exact += gj * c0**2 / (2 * -beta) + ei / 2 * 5.0**2 * 0.02  # transmission; precurved part behind s = 0
    exact -= tip_force @ np.array([0.01 * np.sin(1.0), 0.002 * tip, tip])
    exact -= point_force @ np.array([0.01 * np.sin(0.05 / tip), 0.002 * 0.05**2 / tip, 0.05])
    exact -= (rate + tube_rate) @ np.array([0.01 * tip * (1 - np.cos(1.0)), 0.002 * tip**2 / 3, tip**2 / 2])

    errors, refinements = [], (2, 4)
    for r in refinements:  # segments of 2, 3 and 2 cm with 2r, 3r, 2r equal intervals
        s = np.concatenate([np.linspace(0, 0.02, 2 * r + 1), np.linspace(0.02, 0.05, 3 * r + 1)[1:],
                            np.linspace(0.05, 0.07, 2 * r + 1)[1:]])
        curvature, angles, torsion, positions = fields(s, left_of_break=np.ones_like(s, bool))
        eq = sampled_conformation(*(jnp.asarray(x) for x in (s, curvature, angles, torsion, positions)))
        errors.append(abs(float(potential_energy(robot, joints, loads, equilibrium=eq)) - exact))
    orders = np.log2(np.array(errors[:-1]) / np.array(errors[1:]))
    assert errors[-1] < 3e-7 * abs(exact), (errors, exact)
    assert np.all(np.abs(orders - 4) < 0.3), (errors, orders)


def test_potential_energy_of_the_straight_paper_robot_at_0_180():
    robot = reference_robot()
    eq = ctr.solve(robot, BIFURCATION_JOINTS, ctr.Loads(), solver=SHOOTING, guess=ZERO_GUESS)
    assert np.max(np.abs(np.asarray(eq.positions[:, :2]))) < 1e-12  # the straight equilibrium
    expected = 2 * 0.5 * REFERENCE_EI * REFERENCE_KAPPA**2 * REFERENCE_LENGTH  # two tubes, EI/2 kappa^2 L
    energy = float(potential_energy(robot, BIFURCATION_JOINTS, None, equilibrium=eq))
    np.testing.assert_allclose(energy, expected, rtol=1e-13)
    np.testing.assert_allclose(energy, 0.471333, atol=5e-7)  # shared/reference/huang2017-table1.md


def test_tubes_held_straight_behind_the_base_store_their_precurvature_energy():
    """Aligned, fully precurved tubes pulled back by 2 cm: the exposed part is stress free, the part
    inside the actuation unit is straight and stores EI/2 kappa^2 per unit length."""
    robot = reference_robot()
    joints = joints_deg((-0.02, -0.02), (0, 0))
    expected = 2 * 0.5 * REFERENCE_EI * REFERENCE_KAPPA**2 * 0.02
    eq = ctr.solve(robot, joints, None, solver=SHOOTING, guess=ZERO_GUESS)
    np.testing.assert_allclose(float(potential_energy(robot, joints, None, equilibrium=eq)), expected, rtol=1e-12)
    discrete = solve_energy(robot, joints, None, num_nodes=REFERENCE_GRIDS[1] + 1)
    assert bool(discrete.converged) and bool(discrete.stable)
    np.testing.assert_allclose(float(discrete.energy), expected, rtol=1e-12)  # the arc is representable
    np.testing.assert_allclose(discrete.equilibrium.tip_position, eq.tip_position, atol=1e-12)


def test_shooting_equilibrium_is_a_minimum_among_nearby_conformations(reference):
    """Conformations of the same robot under other tip loads satisfy the kinematic constraints but not
    the natural (tip) boundary conditions of the loads at hand: their energy must be higher, and by
    an amount quadratic in the distance (the equilibrium is stationary)."""
    robot, shooting, _ = reference
    energy0 = float(potential_energy(robot, REFERENCE_JOINTS, REFERENCE_LOADS, equilibrium=shooting))
    directions = [dict(tip_force=jnp.array([0.2, 0.0, 0.0])), dict(tip_force=jnp.array([0.0, -0.2, 0.1])),
                  dict(tip_moment=jnp.array([0.004, 0.0, 0.0])), dict(tip_moment=jnp.array([0.0, 0.0, 0.004]))]
    for direction in directions:
        increase = []
        for scale in (1.0, 2.0):
            loads = ctr.Loads(tip_force=REFERENCE_LOADS.tip_force + scale * direction.get("tip_force", 0.0),
                              tip_moment=scale * direction.get("tip_moment", jnp.zeros(3)))
            other = ctr.solve(robot, REFERENCE_JOINTS, loads, solver=SHOOTING, guess=shooting)
            assert bool(other.converged)
            energy = potential_energy(robot, REFERENCE_JOINTS, REFERENCE_LOADS, equilibrium=other)
            increase.append(float(energy) - energy0)
        assert increase[0] > 1e-7, (direction, increase)
        assert abs(increase[1] / increase[0] - 4.0) < 0.3, (direction, increase)


def test_moments_have_no_potential_and_are_rejected():
    robot = reference_robot()
    eq = ctr.solve(robot, REFERENCE_JOINTS, None, solver=SHOOTING, guess=ZERO_GUESS)
    for loads in (ctr.Loads(tip_moment=jnp.array([0.0, 0.0, 1e-3])),
                  ctr.Loads(distributed_moment=jnp.array([1e-3, 0.0, 0.0]))):
        with pytest.raises(ValueError, match="no work potential"):
            potential_energy(robot, REFERENCE_JOINTS, loads, equilibrium=eq)
        with pytest.raises(ValueError, match="no work potential"):
            solve_energy(robot, REFERENCE_JOINTS, loads)


# -------------------------------------------------------------------------------------------------
# solve_energy against shooting


@pytest.mark.parametrize("case", ["reference", "three_tubes"])
def test_energy_method_converges_to_shooting_at_second_order(case, request):
    robot, shooting, energy = request.getfixturevalue(case)
    grids = sorted(energy)
    joints, loads = ((REFERENCE_JOINTS, REFERENCE_LOADS) if case == "reference"
                     else (THREE_TUBE_JOINTS, THREE_TUBE_LOADS))
    for m in grids:
        assert bool(energy[m].converged) and bool(energy[m].stable), m
    tip_errors = [np.linalg.norm(np.asarray(energy[m].equilibrium.tip_position - shooting.tip_position))
                  for m in grids]
    twist_errors = [np.max(np.abs(np.asarray(energy[m].equilibrium.tube_twist - shooting.tube_twist)))
                    for m in grids]
    # piecewise-constant curvature and torsion: second order (the reference robot has one segment and
    # uniform elements; with transitions the rounding of elements per segment scatters single ratios)
    tolerance = 0.1 if case == "reference" else 0.25
    assert abs(fitted_order(grids, tip_errors) - 2.0) < tolerance, tip_errors
    assert abs(fitted_order(grids, twist_errors) - 2.0) < 2 * tolerance, twist_errors
    assert tip_errors[-1] < 1e-6, tip_errors  # 1e-3 mm, the bar of the reference table
    # Ritz: the discrete energy is the energy of an admissible conformation, so it bounds the
    # minimum from above, and it falls with refinement
    exact = float(potential_energy(robot, joints, loads, equilibrium=shooting))
    discrete = np.array([float(energy[m].energy) for m in grids])
    assert np.all(discrete > exact - 1e-12) and np.all(np.diff(discrete) < 0), (discrete, exact)
    assert abs(fitted_order(grids, discrete - exact) - 2.0) < 0.25, (discrete, exact)


@eqx.filter_jit
def gradient_norms(robot, joints, loads, num_nodes, eq):
    """|grad J_h| (J) at the projection of `eq` onto the grid, and at the rigid initial guess."""
    problem = _discretisation(robot, joints, loads, num_nodes)
    points = jnp.stack([_project(eq, problem), _rigid_guess(problem)])
    gradients = jax.vmap(jax.grad(_discrete_energy), in_axes=(0, None))(points, problem)
    return jnp.linalg.norm(gradients, axis=1)


def test_shooting_solution_is_a_stationary_point_of_the_discrete_energy(reference):
    robot, shooting, _ = reference
    norms = np.array([gradient_norms(robot, REFERENCE_JOINTS, REFERENCE_LOADS, m + 1, shooting)
                      for m in REFERENCE_GRIDS])
    at_shooting, at_rigid_guess = norms[:, 0], norms[:, 1]
    assert np.all(at_shooting < 1e-2 * at_rigid_guess), norms
    # the residual of the discrete equations at the exact solution: second order
    assert abs(fitted_order(REFERENCE_GRIDS, at_shooting) - 2.0) < 0.3, norms


def test_energy_solution_fields_are_consistent_and_warm_start_shooting(reference):
    robot, shooting, energy = reference
    m = REFERENCE_GRIDS[-1]
    eq = energy[m].equilibrium
    h = REFERENCE_LENGTH / m
    rotations = np.asarray(eq.rotations)
    np.testing.assert_allclose(np.swapaxes(rotations, -1, -2) @ rotations,
                               np.broadcast_to(np.eye(3), rotations.shape), atol=1e-13)
    chord = np.diff(np.asarray(eq.positions), axis=0) / np.diff(np.asarray(eq.arc_length))[:, None]
    np.testing.assert_allclose(chord, 0.5 * (rotations[1:, :, 2] + rotations[:-1, :, 2]), atol=(h * 20) ** 2)
    # second-order node values against the shooting samples (same arc lengths: 128 = 2 x 64)
    np.testing.assert_allclose(eq.bending_curvature, shooting.bending_curvature[::2], atol=0.05)
    np.testing.assert_allclose(eq.tube_torsion, shooting.tube_torsion[::2], atol=0.05)
    # the wrench on the actuation unit balances the tip force, to discretisation accuracy
    np.testing.assert_allclose(eq.base_force, REFERENCE_LOADS.tip_force, atol=1e-14)
    # (constitutive moments from second-order node values: 0.1% of the base moment at 64 elements)
    np.testing.assert_allclose(eq.base_moment, np.cross(np.asarray(eq.tip_position), REFERENCE_LOADS.tip_force),
                               atol=1e-4)
    np.testing.assert_allclose(eq.boundary_residual, 0.0, atol=1e-4)
    warm = ctr.solve(robot, REFERENCE_JOINTS, REFERENCE_LOADS, solver=SHOOTING, guess=eq)
    assert bool(warm.converged) and int(warm.num_newton_steps) <= int(shooting.num_newton_steps)
    np.testing.assert_allclose(warm.tip_position, shooting.tip_position, atol=1e-12)


def test_straight_paper_robot_at_0_180_is_unstable_and_the_energy_method_finds_the_bent_minima(reference):
    """shared/reference/huang2017-table1.md: three equilibria; shooting from a zero guess returns the
    straight one, a saddle of the energy; the two bent mirror images are the minima."""
    robot = reference_robot()
    coarse, fine = REFERENCE_GRIDS[-2], REFERENCE_GRIDS[-1]
    straight = ctr.solve(robot, BIFURCATION_JOINTS, None, solver=SHOOTING, guess=ZERO_GUESS)
    assert not bool(straight.stable)
    # the straight conformation is a saddle of the discrete energy ...
    assert hessian_min_eigenvalue(robot, BIFURCATION_JOINTS, ctr.Loads(), straight, fine + 1) < -1e-3
    # ... which the minimiser does not stop at: started exactly on it, it escapes to a bent minimum
    escaped = solve_energy(robot, BIFURCATION_JOINTS, None, num_nodes=fine + 1, guess=straight)
    assert bool(escaped.converged) and bool(escaped.stable)
    np.testing.assert_allclose(abs(float(escaped.equilibrium.tip_position[0])) * 1e3, 6.4068, atol=0.02)

    for sign in (1.0, -1.0):
        # bend the straight conformation slightly toward +-x (omega_y), the unstable direction
        nudged = eqx.tree_at(lambda e: e.bending_curvature, straight,
                             straight.bending_curvature + jnp.array([0.0, 0.5 * sign]))
        bent = {m: solve_energy(robot, BIFURCATION_JOINTS, None, num_nodes=m + 1, guess=nudged)
                for m in (coarse, fine)}
        for solution in bent.values():
            assert bool(solution.converged) and bool(solution.stable)
            assert float(solution.min_hessian_eigenvalue) > 1e-3
        tip = {m: np.asarray(b.equilibrium.tip_position) * 1e3 for m, b in bent.items()}
        energy = {m: float(b.energy) for m, b in bent.items()}
        np.testing.assert_allclose(tip[fine], [sign * 6.4068, 0, 83.5793], atol=0.02)  # O(h^2) at 64
        extrapolated = (4 * tip[fine] - tip[coarse]) / 3  # Richardson, second order
        np.testing.assert_allclose(extrapolated, [sign * 6.4068, 0, 83.5793], atol=1e-3)
        assert 0.471150 - 5e-7 < energy[fine] < 0.471150 + 3e-6  # an upper bound, O(h^2)
        np.testing.assert_allclose((4 * energy[fine] - energy[coarse]) / 3, 0.471150, atol=5e-7)
        relative = np.rad2deg(np.asarray(bent[fine].equilibrium.tube_twist[1] - bent[fine].equilibrium.tube_twist[0]))
        np.testing.assert_allclose(180 + relative, 180 - sign * 27.13, atol=0.1)
        # shooting, warm-started from the minimum, converges to the bent equilibrium
        shooting = ctr.solve(robot, BIFURCATION_JOINTS, None, solver=SHOOTING, guess=bent[fine].equilibrium)
        assert bool(shooting.converged)
        np.testing.assert_allclose(np.asarray(shooting.tip_position) * 1e3, [sign * 6.4068, 0, 83.5793],
                                   atol=1e-4)
        np.testing.assert_allclose(float(potential_energy(robot, BIFURCATION_JOINTS, None, equilibrium=shooting)),
                                   0.471150,
                                   atol=5e-7)
