"""Derivatives of the equilibrium's tip pose: joint Jacobian, compliance and stiffness.

All of them solve first (`ctr.solve`, stability as the solver says) and then differentiate at the
root found: the implicit function theorem, with the residual's and the tip's partial derivatives from
one forward-mode integration (`_rod._problem.tip_pose_derivatives`), never a pass through Newton's
iterations.

Tip pose changes are (delta p, delta phi) in the world frame: delta p (m) is the tip displacement,
delta phi (rad) the small rotation vector of the tip frame, R_new = exp(hat(delta phi)) R.
Loads stay fixed in the world frame. Where the solve did not converge, results are NaN.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from .._equilibrium import Equilibrium
from .._joints import Joints
from .._loads import Loads, with_tip_wrench
from .._robot import Robot
from .._rod._problem import shooting_problem, tip_pose_derivatives
from .._rotation import skew_vee
from ._settings import ShootingSolver
from ._solve import solve


def rotation_vector_rates(rotation, rotation_rates):
    """delta phi for each column of dR (3, 3, K): vee of the skew part of dR R^T."""
    return skew_vee(jnp.einsum("ijk,lj->ilk", rotation_rates, rotation))


def pose_rows(eq: Equilibrium, derivatives) -> Float[Array, "6 K"]:
    """(delta p, delta phi) rows (6, K) from a (position, rotation, d_position, d_rotation) tuple such as
    `tip_pose_derivatives`' output; NaN where `eq` did not converge."""
    _, rotation, d_position, d_rotation = derivatives
    rows = jnp.concatenate([d_position, rotation_vector_rates(rotation, d_rotation)], axis=0)
    return jnp.where(eq.converged, rows, jnp.nan)


def joint_derivatives(robot: Robot, q, loads: Loads, unknowns, solver: ShootingSolver):
    """`tip_pose_derivatives` with respect to the joints q = (translations, rotations) (2N,) at the root
    `unknowns` (N m): tip position, rotation, (3, 2N), (3, 3, 2N)."""
    n = robot.num_tubes
    return tip_pose_derivatives(
        unknowns, q, lambda q: shooting_problem(robot, Joints(q[:n], q[n:]), loads, solver.num_steps),
        solver.integrator)


def wrench_derivatives(robot: Robot, joints: Joints, loads: Loads, unknowns, wrench, solver: ShootingSolver):
    """`tip_pose_derivatives` with respect to a tip wrench (3,) or (6,) added to `loads`, at the root
    `unknowns` (N m) under loads + wrench: tip position, rotation, (3, K), (3, 3, K)."""
    return tip_pose_derivatives(
        unknowns, wrench, lambda w: shooting_problem(robot, joints, with_tip_wrench(loads, w), solver.num_steps),
        solver.integrator)


@eqx.filter_jit
def _joint_jacobian(robot: Robot, joints: Joints, loads: Loads, eq: Equilibrium, solver: ShootingSolver):
    q = jnp.concatenate([joints.translation, joints.rotation])
    return pose_rows(eq, joint_derivatives(robot, q, loads, eq.shooting_unknowns, solver))


@eqx.filter_jit
def _wrench_jacobian(robot: Robot, joints: Joints, loads: Loads, eq: Equilibrium, solver: ShootingSolver):
    wrench = jnp.zeros(6, loads.tip_force.dtype)
    return pose_rows(eq, wrench_derivatives(robot, joints, loads, eq.shooting_unknowns, wrench, solver))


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
    eq = solve(robot, joints, loads, solver=solver, samples="tip", guess=guess)
    return _joint_jacobian(robot, joints, loads, eq, solver)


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
    eq = solve(robot, joints, loads, solver=solver, samples="tip", guess=guess)
    return _wrench_jacobian(robot, joints, loads, eq, solver)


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
