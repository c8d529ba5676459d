"""The shooting problem of one configuration: the segmented, scaled boundary-value problem.

Unknowns at s = 0 (scaled by a reference moment so that tolerances are dimensionless): the
backbone's bending moment (x, y) in the base frame and the N torsional moments. Residuals at the
tip: the bending moment minus the applied tip moment (Bishop x, y components), and for each tube
its torsional moment at its distal end (frozen beyond it), which must vanish, except the
innermost tube's, which must equal the axial component of the tip moment.

This module is the solver core's shared vocabulary: `ctr.solve`, the stability test, the
stabilisation and the sweeps all build a `ShootingProblem` here and evaluate it through these
functions.
"""

from __future__ import annotations

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp

from .. import _small_linalg as small_linalg
from .._equilibrium import Equilibrium
from .._joints import Joints
from .._loads import Loads
from .._robot import Robot
from .._rotation import quaternion_to_matrix, rotation_z
from .._segments import StepGrid, distal_ends, step_grid
from ._integrate import integrate, with_flat_state
from ._vector_field import RodConstants, RodState, bending_curvature


class ShootingProblem(eqx.Module):
    """Everything the residual needs for one configuration (a PyTree of arrays)."""

    constants: RodConstants
    grid: StepGrid
    base_rotation: jax.Array  # (N,) alpha_i
    base_translation: jax.Array  # (N,) beta_i
    tip_moment: jax.Array  # (3,)
    moment_scale: jax.Array  # () N m: sum(EI) / tip arc length


def shooting_problem(robot: Robot, joints: Joints, loads: Loads, num_steps: int) -> ShootingProblem:
    """The segmented, scaled boundary-value problem of one configuration on `num_steps` steps."""
    grid = step_grid(robot, joints, loads, num_steps)
    return ShootingProblem(
        constants=RodConstants(robot.bending_stiffness, robot.torsional_stiffness, loads.distributed_moment),
        grid=grid,
        base_rotation=joints.rotation,
        base_translation=joints.translation,
        tip_moment=loads.tip_moment,
        moment_scale=jnp.sum(robot.bending_stiffness) / distal_ends(robot, joints)[-1],
    )


def initial_state(unknowns, problem: ShootingProblem) -> RodState:
    """The rod state at s = 0 for the scaled shooting unknowns (the transmission's twist included)."""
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


def tip_residual(tip: RodState, problem: ShootingProblem):
    """Scaled boundary residual (N + 2,) of the state `tip` at the robot tip."""
    rotation = quaternion_to_matrix(tip.quaternion)
    bending = rotation.T @ (tip.moment - problem.tip_moment)
    axial_tip_moment = jnp.dot(rotation[:, 2], problem.tip_moment)
    num_tubes = tip.torsional_moments.shape[0]
    target = jnp.zeros(num_tubes, tip.moment.dtype).at[-1].set(axial_tip_moment)
    residual = jnp.concatenate([bending[:2], tip.torsional_moments - target])
    return residual / problem.moment_scale


def residual_is_small(residual, limit) -> jax.Array:
    """Whether the scaled boundary `residual` is finite with no component above `limit` (a converged root's
    last test)."""
    return jnp.all(jnp.isfinite(residual)) & (jnp.max(jnp.abs(residual)) <= limit)


def is_stable(converged, margin, xp=jnp) -> jax.Array:
    """The stability verdict of a root: converged, with a finite, positive conjugate-point margin
    (`xp=numpy` for host arrays: no JAX program)."""
    return converged & xp.isfinite(margin) & (margin > 0)


def shooting_residual(unknowns, args):
    """The residual as optimistix wants it: `args = (ShootingProblem, integrator)`."""
    problem, integrator = args
    tip = integrate(integrator, initial_state(unknowns, problem), problem.constants, problem.grid,
                    save_all=False)
    return tip_residual(tip, problem)


def integrate_backbone(unknowns, problem: ShootingProblem, integrator: diffrax.AbstractERK) -> RodState:
    """The states at s = 0 and after every step (leading axis M + 1) for the scaled unknowns."""
    return integrate(integrator, initial_state(unknowns, problem), problem.constants, problem.grid,
                     save_all=True)


def scale_loads(problem: ShootingProblem, fraction) -> ShootingProblem:
    """The same problem with every load multiplied by `fraction`."""
    grid = problem.grid
    grid = eqx.tree_at(lambda g: (g.force_rate, g.force_at_segment_end), grid,
                       (fraction * grid.force_rate, fraction * grid.force_at_segment_end))
    constants = eqx.tree_at(lambda c: c.distributed_moment, problem.constants,
                            fraction * problem.constants.distributed_moment)
    return eqx.tree_at(lambda p: (p.grid, p.constants, p.tip_moment), problem,
                       (grid, constants, fraction * problem.tip_moment))


def wound_unknowns(unknowns, robot: Robot, joints: Joints, problem: ShootingProblem):
    """The scaled `unknowns` with one tube wound by +-90 and +-180 deg more over its length (base torque
    +-GJ_i angle / l_i), (4 N, N + 2): other branches of the twist differ from a root mainly there."""
    torque = jax.lax.stop_gradient(robot.torsional_stiffness / distal_ends(robot, joints)) / problem.moment_scale
    return jnp.stack([unknowns.at[2 + i].add(sign * angle * torque[i])
                      for angle in (jnp.pi / 2, jnp.pi) for i in range(robot.num_tubes) for sign in (1.0, -1.0)])


def rigid_guess(problem: ShootingProblem):
    """Scaled base moments of the torsionally rigid, straight-line estimate of the equilibrium.

    Bending: the loads' moment about the base with the backbone taken straight along z. Torsion:
    tubes held at their base angles, the unloaded backbone curvature on each step (moment balance
    with m = 0), and the torque rate EI_i (omega x Rz(alpha_i) u*_i)_z integrated back from each
    tube's end. A zero guess lets Newton diverge at large relative rotations of stiff robots; this
    one converges in a few iterations over the whole joint space of the reference robot.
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
    force = grid.internal_force(middle)
    axis = jnp.array([0.0, 0.0, 1.0], force.dtype)
    bending = problem.tip_moment + jnp.sum(
        jnp.cross(axis[None, :], force) * grid.size[:, None], axis=0)
    return jnp.concatenate([bending[:2], torsion]) / problem.moment_scale


def _material_frame(bishop_rotation, tube_angles):
    """The innermost tube's material frame (`Equilibrium.tip_rotation` at the tip) from the Bishop frame
    and the tube angles (N,) at one arc length."""
    return bishop_rotation @ rotation_z(tube_angles[-1])


def equilibrium_from_states(states: RodState, problem: ShootingProblem, unknowns, residual, *, converged, result,
                            num_steps, stable, margin, stabilised, samples) -> Equilibrium:
    """The `Equilibrium` of the integrated `states` (s = 0 and after every step) at the scaled
    `unknowns`, with its `residual` (scaled) and verdicts; `samples`: "backbone" or "tip"."""
    grid = problem.grid
    arc_length = jnp.concatenate([grid.start[:1], grid.start + grid.size])
    # the step each sample belongs to: s = 0 opens step 0, every other sample closes a step
    step_of_sample = jnp.concatenate([jnp.zeros(1, jnp.int32),
                                      jnp.arange(grid.start.shape[0], dtype=jnp.int32)])
    base_force = grid.internal_force(arc_length[0], 0)
    base_moment = states.moment[0]
    if samples == "tip":
        states = jax.tree_util.tree_map(lambda x: x[-1:], states)
        arc_length, step_of_sample = arc_length[-1:], step_of_sample[-1:]
    present = grid.present[step_of_sample]
    force = grid.internal_force(arc_length, step_of_sample)
    rotations = jax.vmap(quaternion_to_matrix)(states.quaternion)
    tip_rotation = _material_frame(rotations[-1], states.tube_angles[-1])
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
        result=result,
        num_newton_steps=num_steps,
        stable=stable,
        margin=margin,
        stabilised=stabilised,
    )


class TipPartials(eqx.Module):
    """What one forward-mode tip integration at (unknowns u (N m), parameters x (K,)) gives: the
    scaled boundary residual (N + 2,), the tip state, position (3,) m and rotation (3, 3), and their
    partial derivatives with respect to z = (u, x): `d_residual` (N + 2, N + 2 + K), `d_position`
    (3, N + 2 + K), `d_rotation` (3, 3, N + 2 + K)."""

    residual: jax.Array
    tip: RodState
    position: jax.Array
    rotation: jax.Array
    d_residual: jax.Array
    d_position: jax.Array
    d_rotation: jax.Array
    d_along: object = None


def tip_partials(shooting_unknowns, parameters, problem_of, integrator: diffrax.AbstractERK,
                 along=None) -> TipPartials:
    """`TipPartials` at the unknowns `shooting_unknowns` (N m) of the problem `problem_of(parameters)`:
    forward mode carries the N + 2 directions of the unknowns and the K of the parameters through one
    tip integration. `along(states, problem)`: outputs at every sample of the backbone (the states at
    s = 0 and after every step) whose partial derivatives are wanted too (`d_along`)."""
    m = shooting_unknowns.shape[0]

    def residual_and_pose(z):
        problem = problem_of(z[m:])
        # the flat state: faster under these directions (see `_integrate`)
        states = integrate(with_flat_state(integrator), initial_state(z[:m] / problem.moment_scale, problem),
                           problem.constants, problem.grid, save_all=along is not None)
        tip = states if along is None else jax.tree_util.tree_map(lambda x: x[-1], states)
        pose = (tip.position, _material_frame(quaternion_to_matrix(tip.quaternion), tip.tube_angles))
        extra = None if along is None else along(states, problem)
        residual = tip_residual(tip, problem)
        return (residual, pose, extra), (residual, tip, pose)

    z = jnp.concatenate([shooting_unknowns, jnp.asarray(parameters, shooting_unknowns.dtype)])
    (d_residual, (d_position, d_rotation), d_along), (residual, tip, (position, rotation)) = jax.jacfwd(
        residual_and_pose, has_aux=True)(z)
    return TipPartials(residual=residual, tip=tip, position=position, rotation=rotation, d_residual=d_residual,
                       d_position=d_position, d_rotation=d_rotation, d_along=d_along)


def implicit_tip_derivatives(partials: TipPartials):
    """Tip position, rotation and their derivatives (3, K), (3, 3, K) with respect to the parameters
    along the roots (the implicit function theorem: d unknowns = -R_u^-1 R_x), from `partials` taken
    at a root. Where R_u is singular they are not finite."""
    m = partials.residual.shape[0]
    d_residual = partials.d_residual
    d_unknowns = -jax.vmap(small_linalg.solve, in_axes=(None, 1), out_axes=1)(d_residual[:, :m], d_residual[:, m:])
    return (partials.position, partials.rotation,
            partials.d_position[:, m:] + partials.d_position[:, :m] @ d_unknowns,
            partials.d_rotation[..., m:] + partials.d_rotation[..., :m] @ d_unknowns)


def tip_pose_derivatives(shooting_unknowns, parameters, problem_of, integrator: diffrax.AbstractERK):
    """Tip position (3,) m, tip rotation (3, 3) (`Equilibrium.tip_rotation`) and their derivatives
    (3, K) and (3, 3, K) with respect to `parameters` (K,), at the root `shooting_unknowns` (N m, as
    `Equilibrium.shooting_unknowns`) of the problem `problem_of(parameters)`.

    The implicit function theorem with one integration (`tip_partials`): forward mode carries the
    N + 2 directions of the unknowns and the K of the parameters through the same tip integration,
    which gives the residual's and the tip pose's partial derivatives together; then
    d unknowns = -R_u^-1 R_x. (Solving with the root attached by `attach_implicit_derivative` and
    `jax.jacfwd` over the parameters costs four integrations: the tangent problem, the residual's
    Jacobian, its parameter derivative and the tip's.) Where R_u is singular the derivatives are not
    finite. The unknowns are differentiated in N m (the tip's derivative along the roots does not
    depend on how they are parametrised). To differentiate the results again, pass a root that
    carries its own derivative (`ctr.solve`'s)."""
    return implicit_tip_derivatives(tip_partials(shooting_unknowns, parameters, problem_of, integrator))
