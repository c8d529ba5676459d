"""One evaluation of a design: the loaded equilibrium at every target and at every snap sample, with
the exact derivatives of what the design's constraints are made of.

At a root u*(z) of the shooting map R(u, z) = 0 (z: the design parameters x and the joints q), the
implicit function theorem gives du*/dz = -R_u^-1 R_z from one forward-mode integration
(`tip_partials`). The tip position and tangent, the backbone samples (keep-out regions) and the
conjugate-point margin m(u, z) = min_s det J(s) are then differentiated along the roots:
dm/dz = m_z + m_u du*/dz, where m's partials nest forward mode over the Jacobi fields' own.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from .. import _small_linalg as small_linalg
from .._joints import Joints
from .._loads import Loads
from .._robot import Robot
from .._rod._problem import integrate_backbone, shooting_problem, tip_partials
from .._shooting._conjugate_point import jacobi_samples, margin_of_jacobi_fields
from .._shooting._settings import ShootingSolver
from .._shooting._solve import search_from_guess
from ._space import ParameterMap


class TargetRows(eqx.Module):
    """What the design needs of one target's equilibrium, and the derivatives with respect to
    z = (x (P,), q (2N,)) along its roots (leading axis K over the targets)."""

    unknowns: jax.Array  # (N + 2,) N m: the equilibrium's shooting unknowns (the next warm start)
    converged: jax.Array
    stable: jax.Array
    position: jax.Array  # (3,) m
    d_position: jax.Array  # (3, Z)
    tangent: jax.Array  # (3,) the tip tangent
    d_tangent: jax.Array  # (3, Z)
    margin: jax.Array  # ()
    d_margin: jax.Array  # (Z,)
    keep_out: jax.Array  # (C,) m: radius minus the backbone's least distance to each region (<= 0: outside)
    d_keep_out: jax.Array  # (C, Z)


class SnapRows(eqx.Module):
    """The margin of the root that the cold search finds at one snap sample, and its derivative with
    respect to the design parameters x (P,)."""

    converged: jax.Array
    margin: jax.Array
    d_margin: jax.Array  # (P,)


def margin_at(unknowns, z, problem_of, integrator):
    """The conjugate-point margin (`Equilibrium.margin`) at the shooting unknowns `unknowns` (N m) of the
    problem `problem_of(z)`, differentiable in both."""
    problem = problem_of(z)
    scaled = unknowns / problem.moment_scale
    moments, angles = jax.jacfwd(lambda v: jacobi_samples(integrate_backbone(v, problem, integrator), problem))(scaled)
    return margin_of_jacobi_fields(moments, angles)[1]


def _margin_and_derivative(unknowns, z, problem_of, integrator, d_unknowns):
    margin, (m_u, m_z) = _value_and_jacfwd(lambda u, zz: margin_at(u, zz, problem_of, integrator), unknowns, z)
    return margin, m_z + m_u @ d_unknowns


def _value_and_jacfwd(fn, u, z):
    """fn(u, z) and its gradients with respect to u and z, by forward mode (one pass over u and z)."""
    m = u.shape[0]

    def joined(w):
        value = fn(w[:m], w[m:])
        return value, value

    gradient, value = jax.jacfwd(joined, has_aux=True)(jnp.concatenate([u, z]))
    return value, (gradient[:m], gradient[m:])


def _implicit(partials):
    """du*/dz (N + 2, Z) from the residual's partials at a root."""
    m = partials.residual.shape[0]
    d = partials.d_residual
    return -jax.vmap(small_linalg.solve, in_axes=(None, 1), out_axes=1)(d[:, :m], d[:, m:])


def _capsule_gap(positions, start, end, radius):
    """radius minus the least distance (m) from the points `positions` (M, 3) to the segment start-end."""
    axis = end - start
    length2 = jnp.dot(axis, axis)
    t = jnp.where(length2 > 0, jnp.clip((positions - start) @ axis / jnp.where(length2 > 0, length2, 1.0), 0, 1), 0)
    distance = jnp.linalg.norm(positions - (start + t[:, None] * axis), axis=1)
    return radius - jnp.min(distance)


def _problem_of(space: ParameterMap, base: Robot, loads: Loads, num_steps: int, num_parameters: int, n: int):
    def problem_of(z):
        joints = Joints(z[num_parameters:num_parameters + n], z[num_parameters + n:])
        return shooting_problem(space.robot(z[:num_parameters], base), joints, loads, num_steps)

    return problem_of


def target_rows(x, q, guess, force, keep_out, space: ParameterMap, base: Robot, solver: ShootingSolver) -> TargetRows:
    """`TargetRows` of one target: joints q (2N,), warm start `guess` (N + 2,) N m (NaN: the default
    guess), tip force `force` (3,) N, keep-out capsules `keep_out` = (starts (C, 3), ends (C, 3), radii (C,)).
    The root is tested, not stabilised: the design's margin constraint keeps it stable."""
    n = base.num_tubes
    robot = space.robot(x, base)
    loads = Loads(tip_force=force)
    eq = search_from_guess(robot, Joints(q[:n], q[n:]), loads, solver, guess, "tip", stabilise=False,
                           checked=True)
    unknowns = jax.lax.stop_gradient(eq.shooting_unknowns)
    problem_of = _problem_of(space, base, loads, solver.num_steps, x.shape[0], n)
    z = jnp.concatenate([x, q])
    partials = tip_partials(unknowns, z, problem_of, solver.integrator, along=lambda states, _: states.position)
    d_unknowns = _implicit(partials)
    m = unknowns.shape[0]
    d_position = partials.d_position[:, m:] + partials.d_position[:, :m] @ d_unknowns
    d_tangent = partials.d_rotation[:, 2, m:] + partials.d_rotation[:, 2, :m] @ d_unknowns
    positions = partials.d_along  # (M + 1, 3, m + Z): the samples' partials
    d_samples = positions[..., m:] + jnp.einsum("pim,mz->piz", positions[..., :m], d_unknowns)
    starts, ends, radii = keep_out
    samples = integrate_backbone(unknowns / problem_of(z).moment_scale, problem_of(z), solver.integrator).position

    def gaps(points):
        return jax.vmap(lambda a, b, r: _capsule_gap(points, a, b, r))(starts, ends, radii)

    gap = gaps(samples)
    d_gap = jnp.einsum("cpi,piz->cz", jax.jacfwd(gaps)(samples), d_samples)
    margin, d_margin = _margin_and_derivative(unknowns, z, problem_of, solver.integrator, d_unknowns)
    return TargetRows(unknowns=unknowns, converged=eq.converged, stable=eq.stable, position=partials.position,
                      d_position=d_position, tangent=partials.rotation[:, 2], d_tangent=d_tangent, margin=margin,
                      d_margin=d_margin, keep_out=gap, d_keep_out=d_gap)


def snap_rows(x, q, loads: Loads, space: ParameterMap, base: Robot, solver: ShootingSolver) -> SnapRows:
    """`SnapRows` at joints q (2N,): the root the cold search finds (no stabilisation) and its margin."""
    n = base.num_tubes
    robot = space.robot(x, base)
    joints = Joints(q[:n], q[n:])
    eq = search_from_guess(robot, joints, loads, solver, None, "tip", stabilise=False, checked=True)
    unknowns = jax.lax.stop_gradient(eq.shooting_unknowns)

    def problem_of(params):
        return shooting_problem(space.robot(params, base), joints, loads, solver.num_steps)

    d_unknowns = _implicit(tip_partials(unknowns, x, problem_of, solver.integrator))
    margin, d_margin = _margin_and_derivative(unknowns, x, problem_of, solver.integrator, d_unknowns)
    return SnapRows(converged=eq.converged, margin=margin, d_margin=d_margin)


@eqx.filter_jit
def evaluate(x, joints, guesses, forces, keep_out, snap_joints, snap_loads, space: ParameterMap, base, solver):
    """Every target's `TargetRows` (vmapped over joints (K, 2N), guesses, forces) and every snap
    sample's `SnapRows` (over snap_joints (S, 2N)), the manufacturing constraints and their Jacobian.
    Roots are tested, never stabilised (`solver.for_search()`)."""
    solver = solver.for_search()
    targets = jax.vmap(lambda q, u, f: target_rows(x, q, u, f, keep_out, space, base, solver))(
        joints, guesses, forces)
    snaps = jax.vmap(lambda q: snap_rows(x, q, snap_loads, space, base, solver))(snap_joints)

    def manufacturing(params):
        return space.constraints(space.robot(params, base))

    return targets, snaps, manufacturing(x), jax.jacfwd(manufacturing)(x)
