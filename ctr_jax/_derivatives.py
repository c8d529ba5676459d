"""Derivatives of the equilibrium's tip pose: joint Jacobian, compliance and stiffness.

All of them differentiate `ctr.solve` in forward mode; the shooting solve itself is differentiated
implicitly (the implicit function theorem at the root), so each column costs one linear solve with the shooting
Jacobian plus one tangent integration, not a pass through Newton's iterations.

Tip pose changes are (delta p, delta phi) in the world frame: delta p (m) is the tip displacement,
delta phi (rad) the small rotation vector of the tip frame, R_new = exp(hat(delta phi)) R.
Loads stay fixed in the world frame. Where the solve did not converge, results are NaN.
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from ._equilibrium import Equilibrium
from ._joints import Joints
from ._loads import Loads
from ._robot import Robot
from ._rotation import skew_vee
from ._shooting import ShootingSolver, solve
from ._validation import is_concrete


def _root_first(robot, joints, loads, solver, guess=None):
    """For concrete inputs with `stability="ensure"`: solve eagerly first (the energy descent is then
    compiled only where the root needs it) and differentiate at that equilibrium with the test only,
    warm-started from it, so that the derivative's program carries no descent (half the compile
    time); that first solve starts from `guess` (a warm start: an `Equilibrium`, unknowns or None).
    Returns (solver, guess), or (None, None) when that solve did not converge (result NaN); traced
    inputs: `solver` and `guess` unchanged (the descent is part of the traced program)."""
    if solver.stability != "ensure" or not is_concrete(robot, joints, loads, guess):
        return solver, guess
    root = solve(robot, joints, loads, solver=solver, samples="tip", guess=guess)
    if not bool(root.converged):
        return None, None
    return dataclasses.replace(solver, stability="check"), root.shooting_unknowns


def rotation_vector_rates(rotation, rotation_rates):
    """delta phi for each column of dR (3, 3, K): vee of the skew part of dR R^T."""
    return skew_vee(jnp.einsum("ijk,lj->ilk", rotation_rates, rotation))


def _tip_pose_jacobian(pose_fn, x) -> Float[Array, "6 K"]:
    def pose(z):
        eq = pose_fn(z)
        return (eq.tip_position, eq.tip_rotation), eq

    (dp, d_rotation), eq = jax.jacfwd(pose, has_aux=True)(x)
    dphi = rotation_vector_rates(eq.tip_rotation, d_rotation)
    derivative = jnp.concatenate([dp, dphi], axis=0)
    return jnp.where(eq.converged, derivative, jnp.nan)


def jacobian(
    robot: Robot, joints: Joints, loads: Loads | None = None, *, solver: ShootingSolver = ShootingSolver(),
    guess: Equilibrium | Array | None = None,
) -> Float[Array, "6 2N"]:
    """Tip Jacobian (6, 2N): columns (delta beta_1..N, delta alpha_1..N) (m, rad) to rows
    (delta p (m), delta phi (rad)) in the world frame, with the loads fixed in the world frame.

    `guess`: warm start of the solve, as in `ctr.solve` (in a control loop: the previous
    equilibrium; with `solver.stability="off"` the cheapest warm Jacobian). Batch with `jax.vmap`.
    NaN where the solve did not converge.
    """
    loads = Loads() if loads is None else loads
    n = robot.num_tubes
    q = jnp.concatenate([joints.translation, joints.rotation])
    solver, guess = _root_first(robot, joints, loads, solver, guess)
    if solver is None:
        return jnp.full((6, 2 * n), jnp.nan, q.dtype)

    def pose(q):
        return solve(robot, Joints(q[:n], q[n:]), loads, solver=solver, samples="tip", guess=guess)

    return _tip_pose_jacobian(pose, q)


def compliance(
    robot: Robot, joints: Joints, loads: Loads | None = None, *, solver: ShootingSolver = ShootingSolver(),
    guess: Equilibrium | Array | None = None,
) -> Float[Array, "6 6"]:
    """Tip compliance (6, 6): a change of the tip wrench (delta F (N), delta M (N m)), world frame,
    to the tip pose change (delta p (m), delta phi (rad)), world frame, at the equilibrium under
    `loads`. With zero tip moment the matrix is symmetric (Maxwell-Betti reciprocity); the axial
    translational compliance of a straight robot is zero (inextensible rods).

    `guess`: warm start of the solve, as in `ctr.solve`. Batch with `jax.vmap`. NaN where the solve
    did not converge.
    """
    loads = Loads() if loads is None else loads
    solver, guess = _root_first(robot, joints, loads, solver, guess)
    if solver is None:
        return jnp.full((6, 6), jnp.nan, loads.tip_force.dtype)

    def pose(wrench):
        changed = eqx.tree_at(lambda x: (x.tip_force, x.tip_moment), loads,
                              (loads.tip_force + wrench[:3], loads.tip_moment + wrench[3:]))
        return solve(robot, joints, changed, solver=solver, samples="tip", guess=guess)

    return _tip_pose_jacobian(pose, jnp.zeros(6, loads.tip_force.dtype))


def stiffness(
    robot: Robot, joints: Joints, loads: Loads | None = None, *, solver: ShootingSolver = ShootingSolver(),
    guess: Equilibrium | Array | None = None, max_condition: float = 1e12,
) -> Float[Array, "6 6"]:
    """Tip stiffness (6, 6): the inverse of `compliance` (wrench change per pose change, world frame).

    `guess`: warm start of the solve, as in `ctr.solve`. Where the compliance is singular (condition
    number above `max_condition`, e.g. the axial direction of a straight robot), or the solve did not
    converge, the result is NaN.
    """
    matrix = compliance(robot, joints, loads, solver=solver, guess=guess)
    safe = jnp.where(jnp.all(jnp.isfinite(matrix)), matrix, jnp.eye(6, dtype=matrix.dtype))
    invertible = jnp.linalg.cond(safe) < max_condition
    return jnp.where(invertible & jnp.all(jnp.isfinite(matrix)), jnp.linalg.inv(safe), jnp.nan)
