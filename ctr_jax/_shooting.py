"""The shooting solve: Newton (optimistix) on the base moments so that the tip conditions hold.

Unknowns at s = 0 (scaled by a reference moment so that tolerances are dimensionless): the
backbone's bending moment (x, y) in the base frame and the N torsional moments. Residuals at the
tip: the bending moment minus the applied tip moment (Bishop x, y components), and for each tube
its torsional moment at its distal end (frozen beyond it), which must vanish, except the
innermost tube's, which must equal the axial component of the tip moment.
Derivatives of the solution come from the implicit function theorem (`optx.ImplicitAdjoint`).
"""

from __future__ import annotations

from typing import Literal

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import optimistix as optx

from ._equilibrium import Equilibrium
from ._integrate import RK4, integrate
from ._joints import Joints
from ._loads import Loads
from ._newton import ShootingBroyden, ShootingNewton
from ._robot import Robot
from ._rod import RodConstants, RodState, bending_curvature
from ._rotation import quaternion_to_matrix, rotation_z
from ._segments import StepGrid, distal_ends, step_grid
from ._validation import error_if, is_concrete

# Nesting checks allow this much rounding (m), so that tube ends meant to coincide may differ by an ulp.
NESTING_TOLERANCE = 1e-9
_DEFAULT_TOLERANCE = {jnp.dtype("float64"): 1e-8, jnp.dtype("float32"): 1e-4}
# `converged` also requires the returned boundary residual (scaled) below this multiple of atol.
_RESIDUAL_FACTOR = 100.0


class ShootingSolver(eqx.Module):
    """Settings of the shooting solve.

    - `num_steps`: integration steps over [0, tip], spread over the segments (static).
    - `integrator`: a diffrax explicit Runge-Kutta solver whose tableau is used (default: classic
      RK4, order 4; e.g. `diffrax.Tsit5()` for order 5 with 6 stages).
    - `rtol`, `atol`: Newton stops when its step on the scaled unknowns is below
      `atol + rtol |unknowns|` (dimensionless; the reference moment is sum(EI) / tip arc length).
      Newton converges quadratically, so the answer is then much more accurate than this.
      None: 1e-8 in float64, 1e-4 in float32. `converged` also requires the scaled boundary residual
      below 100 atol.
    - `max_newton_steps`: Newton iterations before giving up (then `converged` is False).
    - `max_step`: largest Newton step, relative to 1 + |unknowns| (max norms, scaled unknowns).
    - `method`: "newton" (exact forward-mode Jacobian every iteration, quadratic convergence) or
      "broyden" (exact Jacobian once, then Broyden's rank-one updates: one integration per
      iteration, several times cheaper per iteration, superlinear; along a sweep's continuation
      axis the neighbour's Jacobian is reused, so no exact Jacobian is formed at all).
    - `load_steps`: K > 1 ramps the loads: solve at 1/K, 2/K, ... of every load, each solve starting
      from the previous one (for large loads that do not converge from the default guess).
    """

    num_steps: int = eqx.field(static=True, default=32)
    integrator: diffrax.AbstractERK = RK4()
    rtol: float | None = eqx.field(static=True, default=None)
    atol: float | None = eqx.field(static=True, default=None)
    max_newton_steps: int = eqx.field(static=True, default=30)
    max_step: float = eqx.field(static=True, default=1.0)
    load_steps: int = eqx.field(static=True, default=1)
    method: Literal["newton", "broyden"] = eqx.field(static=True, default="newton")

    def __check_init__(self):
        if self.method not in ("newton", "broyden"):
            raise ValueError(f"ShootingSolver.method: expected 'newton' or 'broyden', got {self.method!r}")

    def root_finder(self, dtype) -> optx.AbstractRootFinder:
        rtol, atol = self.tolerances(dtype)
        kind = ShootingNewton if self.method == "newton" else ShootingBroyden
        return kind(rtol=rtol, atol=atol, max_step=self.max_step)

    def tolerances(self, dtype) -> tuple[float, float]:
        default = _DEFAULT_TOLERANCE.get(jnp.dtype(dtype), 1e-10)
        return (default if self.rtol is None else self.rtol,
                default if self.atol is None else self.atol)


class _Problem(eqx.Module):
    """Everything the residual needs for one configuration (a PyTree of arrays)."""

    constants: RodConstants
    grid: StepGrid
    base_rotation: jax.Array  # (N,) alpha_i
    base_translation: jax.Array  # (N,) beta_i
    tip_moment: jax.Array  # (3,)
    moment_scale: jax.Array  # ()


def shooting_problem(robot: Robot, joints: Joints, loads: Loads, solver: ShootingSolver) -> _Problem:
    """The segmented, scaled boundary-value problem of one configuration."""
    grid = step_grid(robot, joints, loads, solver.num_steps)
    return _Problem(
        constants=RodConstants(robot.bending_stiffness, robot.torsional_stiffness, loads.distributed_moment),
        grid=grid,
        base_rotation=joints.rotation,
        base_translation=joints.translation,
        tip_moment=loads.tip_moment,
        moment_scale=jnp.sum(robot.bending_stiffness) / distal_ends(robot, joints)[-1],
    )


def _initial_state(unknowns, problem: _Problem) -> RodState:
    scale = problem.moment_scale
    bending = unknowns[:2] * scale
    torsion = unknowns[2:] * scale
    twist_behind_base = -problem.base_translation * torsion / problem.constants.torsional_stiffness
    dtype = unknowns.dtype
    angles = problem.base_rotation + twist_behind_base
    return RodState(
        quaternion=jnp.array([1.0, 0.0, 0.0, 0.0], dtype),
        position=jnp.zeros(3, dtype),
        moment=jnp.concatenate([bending, jnp.sum(torsion)[None]]),
        tube_angles=angles,
        tube_phasors=jnp.stack([jnp.cos(angles), jnp.sin(angles)], axis=1),
        torsional_moments=torsion,
    )


def _tip_residual(tip: RodState, problem: _Problem):
    rotation = quaternion_to_matrix(tip.quaternion)
    bending = rotation.T @ (tip.moment - problem.tip_moment)
    axial_tip_moment = jnp.dot(rotation[:, 2], problem.tip_moment)
    num_tubes = tip.torsional_moments.shape[0]
    target = jnp.zeros(num_tubes, tip.moment.dtype).at[-1].set(axial_tip_moment)
    residual = jnp.concatenate([bending[:2], tip.torsional_moments - target])
    return residual / problem.moment_scale


def _shooting_residual(unknowns, args):
    problem, integrator = args
    tip = integrate(integrator, _initial_state(unknowns, problem), problem.constants, problem.grid,
                    save_all=False)
    return _tip_residual(tip, problem)


def _scale_loads(problem: _Problem, fraction) -> _Problem:
    """The same problem with every load multiplied by `fraction`."""
    grid = problem.grid
    grid = eqx.tree_at(lambda g: (g.force_rate, g.force_at_segment_end), grid,
                       (fraction * grid.force_rate, fraction * grid.force_at_segment_end))
    constants = eqx.tree_at(lambda c: c.distributed_moment, problem.constants,
                            fraction * problem.constants.distributed_moment)
    return eqx.tree_at(lambda p: (p.grid, p.constants, p.tip_moment), problem,
                       (grid, constants, fraction * problem.tip_moment))


def _ramp_loads(problem: _Problem, solver: ShootingSolver, newton, unknowns0):
    """Warm start for the full loads: solve at loads k / K of the full ones, k = 1..K-1, in turn.

    Only the starting point of the final solve comes from here, so no derivative flows through it.
    """
    problem = jax.lax.stop_gradient(problem)
    fractions = jnp.arange(1, solver.load_steps, dtype=unknowns0.dtype) / solver.load_steps

    def stage(unknowns, fraction):
        solution = optx.root_find(_shooting_residual, newton, unknowns,
                                  args=(_scale_loads(problem, fraction), solver.integrator),
                                  max_steps=solver.max_newton_steps, throw=False)
        return solution.value, None

    return jax.lax.scan(stage, unknowns0, fractions)[0]


def _rigid_guess(problem: _Problem):
    """Scaled base moments of the torsionally rigid, straight-line estimate of the equilibrium.

    Bending: the loads' moment about the base with the backbone taken straight along z. Torsion:
    tubes held at their base angles, the unloaded backbone curvature on each step (moment balance
    with m = 0), and the torque rate EI_i (omega x Rz(alpha_i) u*_i)_z integrated back from each
    tube's end. A zero guess lets Newton diverge at large relative rotations; this one converges
    in a few iterations over the whole joint space of the reference robot.
    """
    grid = problem.grid
    stiffness = problem.constants.bending_stiffness[None, :] * grid.present  # (M, N)
    c, s = jnp.cos(problem.base_rotation), jnp.sin(problem.base_rotation)
    kx, ky = grid.precurvature[..., 0], grid.precurvature[..., 1]
    bishop_kx, bishop_ky = c * kx - s * ky, s * kx + c * ky
    total = jnp.sum(stiffness, axis=1)
    omega_x = jnp.sum(stiffness * bishop_kx, axis=1) / total
    omega_y = jnp.sum(stiffness * bishop_ky, axis=1) / total
    torque_rate = stiffness * (omega_x[:, None] * bishop_ky - omega_y[:, None] * bishop_kx)
    torsion = -jnp.sum(torque_rate * grid.size[:, None], axis=0)
    middle = grid.start + 0.5 * grid.size
    force = grid.force_at_segment_end + grid.force_rate * (grid.segment_end - middle)[:, None]
    axis = jnp.array([0.0, 0.0, 1.0], force.dtype)
    bending = problem.tip_moment + jnp.sum(
        jnp.cross(axis[None, :], force) * grid.size[:, None], axis=0)
    return jnp.concatenate([bending[:2], torsion]) / problem.moment_scale


def _configuration_flags(robot: Robot, joints: Joints, loads: Loads) -> jax.Array:
    """The conditions of `_configuration_checks` stacked into a bool array (one per rule, same order)."""
    return jnp.stack([jnp.asarray(condition) for condition, _ in _configuration_checks(robot, joints, loads)])


def _first_broken_rule(robot: Robot, joints: Joints, loads: Loads) -> str | None:
    """The message of the first rule of `_configuration_checks` that concrete (unbatched) joints and
    loads break, or None."""
    return next((message for condition, message in _configuration_checks(robot, joints, loads)
                 if not bool(condition)), None)


def _configuration_checks(robot: Robot, joints: Joints, loads: Loads):
    """(condition that must hold, message) pairs that involve joint and load values."""
    beta = joints.translation
    ends = distal_ends(robot, joints)
    slack = NESTING_TOLERANCE
    checks = [
        (jnp.all(jnp.isfinite(beta)), "Joints.translation: must be finite (no NaN or infinity)"),
        (jnp.all(jnp.isfinite(joints.rotation)), "Joints.rotation: must be finite (no NaN or infinity)"),
        (jnp.all(beta <= 0), "Joints.translation: every beta_i must be <= 0"),
        (jnp.all(beta[:-1] >= beta[1:] - slack),
         "Joints.translation: nesting order broken, need beta_outer >= beta_inner (an inner "
         "tube's base cannot be in front of its outer tube's base)"),
        (jnp.all(ends > 0),
         "Joints.translation: a tube's distal end beta_i + L_i lies at or behind s = 0"),
        (jnp.all(ends[:-1] <= ends[1:] + slack),
         "Joints.translation: nesting order broken, every inner tube's distal end beta_i + L_i "
         "must be at or beyond its outer tube's (1 nm rounding allowed)"),
        (jnp.all(loads.point_force_positions <= ends[-1]),
         "Loads.point_force_positions: must be <= the robot tip arc length beta_N + L_N"),
    ]
    for name in ("tip_force", "tip_moment", "point_forces", "point_force_positions",
                 "distributed_force", "distributed_moment"):
        checks.append((jnp.all(jnp.isfinite(getattr(loads, name))),
                       f"Loads.{name}: must be finite (no NaN or infinity)"))
    if loads.tube_distributed_force is not None:
        checks.append((jnp.all(jnp.isfinite(loads.tube_distributed_force)),
                       "Loads.tube_distributed_force: must be finite (no NaN or infinity)"))
    return checks


def _check_shapes(robot: Robot, joints: Joints, loads: Loads) -> None:
    n = robot.num_tubes
    if joints.translation.shape != (n,):
        raise ValueError(
            f"Joints.translation: expected shape ({n},) for a robot of {n} tubes, got "
            f"{joints.translation.shape} (batch with jax.vmap)"
        )
    if joints.rotation.shape != (n,):
        raise ValueError(f"Joints.rotation: expected shape ({n},), got {joints.rotation.shape}")
    for name in ("tip_force", "tip_moment", "distributed_force", "distributed_moment"):
        if getattr(loads, name).shape != (3,):
            raise ValueError(f"Loads.{name}: expected shape (3,), got {getattr(loads, name).shape}"
                             " (batch with jax.vmap)")
    k = loads.point_force_positions.shape
    if len(k) != 1 or loads.point_forces.shape != (k[0], 3):
        raise ValueError(f"Loads.point_forces: expected shapes (K,) and (K, 3), got {k} and "
                         f"{loads.point_forces.shape}")
    if loads.tube_distributed_force is not None and loads.tube_distributed_force.shape != (n, 3):
        raise ValueError(f"Loads.tube_distributed_force: expected shape ({n}, 3), got "
                         f"{loads.tube_distributed_force.shape}")


def solve(
    robot: Robot,
    joints: Joints,
    loads: Loads | None = None,
    *,
    solver: ShootingSolver = ShootingSolver(),
    guess: Equilibrium | jax.Array | None = None,
    samples: Literal["backbone", "tip"] = "backbone",
    throw: bool = False,
) -> Equilibrium:
    """Equilibrium of `robot` at `joints` under `loads` (world frame, SI units).

    **Arguments:**
    - `robot`, `joints` (arrays of shape (N,)), `loads` (None: unloaded).
    - `solver`: a `ShootingSolver` (steps, integrator, tolerances).
    - `guess`: a previous `Equilibrium` (warm start from its shooting unknowns) or an (N + 2,)
      array of base moments in N m; None, or a guess with a NaN, starts from the default guess
      (a torsionally rigid, straight-backbone estimate).
    - `samples`: "backbone" (every step) or "tip" (only the tip: cheaper for large sweeps).
    - `throw`: raise if the Newton solve did not converge (else see `converged`).

    Works under `jax.jit`, `jax.vmap` (batch joints and/or loads) and forward/reverse autodiff
    (implicit differentiation; no derivatives through Newton's iterations).

    **Returns:** an `Equilibrium`.
    """
    if loads is None:
        loads = Loads()
    if not isinstance(robot, Robot):
        raise TypeError(f"robot: expected a ctr.Robot, got {type(robot).__name__}")
    if not isinstance(joints, Joints):
        raise TypeError(f"joints: expected a ctr.Joints, got {type(joints).__name__}")
    if not isinstance(loads, Loads):
        raise TypeError(f"loads: expected a ctr.Loads, got {type(loads).__name__}")
    if samples not in ("backbone", "tip"):
        raise ValueError(f"samples: expected 'backbone' or 'tip', got {samples!r}")
    _check_shapes(robot, joints, loads)
    checks = _configuration_checks(robot, joints, loads)
    if is_concrete(robot, joints, loads):
        for condition, message in checks:
            if not bool(condition):
                raise ValueError(message)
    if isinstance(guess, Equilibrium):
        guess = guess.shooting_unknowns
    return _solve(robot, joints, loads, solver, guess, samples, throw)


@eqx.filter_jit
def _solve(robot, joints, loads, solver, guess, samples, throw) -> Equilibrium:
    return _solve_traced(robot, joints, loads, solver, guess, samples, throw)[0]


def _solve_traced(robot, joints, loads, solver, guess, samples, throw, jacobian=None, step_cap=None):
    """`solve` without its eager checks, plus the final Jacobian approximation of the scaled
    shooting map (`method="broyden"`; None for Newton). `jacobian` starts Broyden from it (where it
    is finite; else from the exact one); `step_cap` (traced int) stops this call's iterations early
    (`converged` False, `num_newton_steps` == `step_cap`: continue from `shooting_unknowns`)."""
    translation = joints.translation
    for condition, message in _configuration_checks(robot, joints, loads):
        translation = error_if(translation, jnp.logical_not(condition), message)
    joints = Joints(translation, joints.rotation)

    problem = shooting_problem(robot, joints, loads, solver)
    grid = problem.grid
    dtype = grid.start.dtype
    num_unknowns = robot.num_tubes + 2
    if guess is None:
        unknowns0 = jax.lax.stop_gradient(_rigid_guess(problem))
    else:
        guess = jnp.asarray(guess, dtype)
        if guess.shape != (num_unknowns,):
            raise ValueError(f"guess: expected shape ({num_unknowns},), got {guess.shape}")
        guess = jax.lax.stop_gradient(guess) / problem.moment_scale
        unknowns0 = jnp.where(jnp.all(jnp.isfinite(guess)), guess, jax.lax.stop_gradient(_rigid_guess(problem)))
    rtol, atol = solver.tolerances(dtype)
    newton = solver.root_finder(dtype)
    if solver.load_steps > 1:
        unknowns0 = _ramp_loads(problem, solver, newton, unknowns0)
    solution = optx.root_find(
        _shooting_residual,
        newton,
        unknowns0,
        args=(problem, solver.integrator),
        max_steps=solver.max_newton_steps,
        adjoint=optx.ImplicitAdjoint(),
        throw=False,
        options=_root_options(jacobian, step_cap),
    )
    unknowns = solution.value
    states = integrate(solver.integrator, _initial_state(unknowns, problem), problem.constants,
                       grid, save_all=True)
    residual = _tip_residual(jax.tree_util.tree_map(lambda x: x[-1], states), problem)
    converged = ((solution.result == optx.RESULTS.successful) & jnp.all(jnp.isfinite(residual))
                 & (jnp.max(jnp.abs(residual)) <= _RESIDUAL_FACTOR * atol))
    equilibrium = _equilibrium_from_states(states, grid, problem, unknowns, residual, converged,
                                           solution, samples)
    if throw:
        equilibrium = error_if(
            equilibrium, jnp.logical_not(converged),
            "ctr.solve: the shooting (Newton) solve did not converge; try a warm start (guess=), "
            "load ramping, more ShootingSolver.max_newton_steps, or check the loads",
        )
    final_jacobian = getattr(solution.state, "jacobian", None)
    return equilibrium, final_jacobian


def _root_options(jacobian, step_cap) -> dict | None:
    options = {}
    if jacobian is not None:
        options.update(jacobian=jax.lax.stop_gradient(jacobian), exact_where_missing=step_cap is not None)
    if step_cap is not None:
        options.update(step_cap=step_cap)
    return options or None


def _equilibrium_from_states(states: RodState, grid: StepGrid, problem: _Problem, unknowns,
                             residual, converged, solution, samples) -> Equilibrium:
    arc_length = jnp.concatenate([grid.start[:1], grid.start + grid.size])
    # the step each sample belongs to: s = 0 opens step 0, every other sample closes a step
    step_of_sample = jnp.concatenate([jnp.zeros(1, jnp.int32),
                                      jnp.arange(grid.start.shape[0], dtype=jnp.int32)])
    base_force = grid.force_at_segment_end[0] + grid.force_rate[0] * (grid.segment_end[0] - arc_length[0])
    base_moment = states.moment[0]
    if samples == "tip":
        states = jax.tree_util.tree_map(lambda x: x[-1:], states)
        arc_length, step_of_sample = arc_length[-1:], step_of_sample[-1:]
    present = grid.present[step_of_sample]
    force = (grid.force_at_segment_end[step_of_sample]
             + grid.force_rate[step_of_sample]
             * (grid.segment_end[step_of_sample] - arc_length)[:, None])
    rotations = jax.vmap(quaternion_to_matrix)(states.quaternion)
    tip_rotation = rotations[-1] @ rotation_z(states.tube_angles[-1, -1])
    gj = problem.constants.torsional_stiffness
    moment_bishop = jnp.einsum("pji,pj->pi", rotations, states.moment)
    stiffness = problem.constants.bending_stiffness[None, :] * present
    omega_x, omega_y, _, _ = jax.vmap(bending_curvature)(
        moment_bishop[:, :2], states.tube_phasors, grid.precurvature[step_of_sample], stiffness)
    return Equilibrium(
        arc_length=arc_length,
        positions=states.position,
        rotations=rotations,
        tube_angles=states.tube_angles,
        bending_curvature=jnp.stack([omega_x, omega_y], axis=-1),
        tube_torsion=present * states.torsional_moments / gj[None, :],
        tube_present=present > 0,
        internal_moment=states.moment,
        internal_force=force,
        base_force=base_force,
        base_moment=base_moment,
        tip_position=states.position[-1],
        tip_rotation=tip_rotation,
        tube_twist=states.tube_angles[-1] - problem.base_rotation,
        shooting_unknowns=unknowns * problem.moment_scale,
        boundary_residual=residual * problem.moment_scale,
        converged=converged,
        result=solution.result,
        num_newton_steps=solution.stats["num_steps"],
    )
