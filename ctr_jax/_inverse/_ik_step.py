"""Real-time steps: `ctr.ik_step`, one damped, constrained Newton step of inverse kinematics from the
current equilibrium (the warm solve of `ctr.solve_with_jacobian`), for 1 kHz control loops."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from .._equilibrium import Equilibrium
from .._joints import Joints
from .._loads import Loads
from .._robot import Robot
from .._shooting._settings import ShootingSolver
from .._shooting._warm_solve import control_solve
from ._inverse_kinematics import angle_between, constrained_step, pose_residual
from ._joint_limits import JointLimits, feasible_joints


class IKStep(eqx.Module):
    """Result of `ctr.ik_step`.

    - `joints`: the next joint command (within the limits and nesting rules).
    - `equilibrium`: the equilibrium at the *input* joints (tip samples): pass it as the next call's
      `guess`. Its `converged` and (unless the solver's stability is "off") `stable` flags hold.
    - `position_error` m and `orientation_error` rad (NaN without an orientation target): the
      distance of that equilibrium's tip from the target, before the step.
    """

    joints: Joints
    equilibrium: Equilibrium
    position_error: Float[Array, ""]
    orientation_error: Float[Array, ""]


def ik_step(
    robot: Robot,
    joints: Joints,
    target_position,
    loads: Loads | None = None,
    *,
    guess: Equilibrium | Array | None = None,
    target_orientation=None,
    limits: JointLimits | None = None,
    damping: float = 1e-4,
    gain: float = 1.0,
    max_step: float = 0.1,
    orientation_weight: float | None = None,
    solver: ShootingSolver = ShootingSolver(),
) -> IKStep:
    """One resolved-rate (damped least-squares) step towards a tip target under load, for control loops.

    Solves the equilibrium at `joints` warm from `guess` (the previous call's `equilibrium`, or its
    shooting unknowns), takes the tip Jacobian there (exact, implicit) and returns the joints of one
    damped least-squares step towards `target_position` (m, world; `target_orientation` optional),
    with every joint limit the step would cross held on its boundary (the other joints make up for
    it). `damping` is relative to the largest diagonal entry of J^T J (scaled joints: translations
    in units of the longest tube length, rotations in rad); `gain` scales the step; `max_step` caps
    its largest scaled component.

    Unbatched and jittable (`jax.jit(ctr.ik_step)` with static `solver`): no Python in the hot
    path, no recompilation between calls with the same shapes; batch with `jax.vmap`. In a control
    loop, pass the arrays that change (joints, target, tip force, the previous shooting unknowns) and
    build `Joints` and `Loads` inside the jitted function: the loads that stay zero are then constants
    that XLA removes (a `Loads` argument would add to the latency).
    """
    loads = Loads() if loads is None else loads
    n = robot.num_tubes
    dtype = jnp.result_type(float)
    feasible = feasible_joints(robot, limits)
    length = jnp.max(robot.lengths)
    scale = jnp.concatenate([jnp.full(n, length, dtype), jnp.ones(n, dtype)])
    weight = length if orientation_weight is None else jnp.asarray(orientation_weight, dtype)
    position = jnp.asarray(target_position, dtype)
    rotation = None if target_orientation is None else jnp.asarray(target_orientation, dtype)
    if position.shape != (3,) or (rotation is not None and rotation.shape != (3, 3)):
        raise ValueError("ik_step: target_position must have shape (3,) and target_orientation (3, 3) "
                         "(batch with jax.vmap)")
    eq, d_position, d_rotation = control_solve(robot, joints, loads, guess, solver)
    q = jnp.concatenate([joints.translation, joints.rotation])
    residual, jacobian = pose_residual(eq.tip_position, eq.tip_rotation, d_position, d_rotation, position, rotation,
                                   length, weight, scale)
    jacobian = jnp.where(jnp.isfinite(jacobian), jacobian, 0.0)
    lam = damping * jnp.maximum(jnp.max(jnp.sum(jacobian**2, axis=0)), jnp.finfo(dtype).tiny)
    d = constrained_step(jacobian, residual, lam, None, q, feasible, scale, hold_crossed=True)
    d = gain * d * jnp.minimum(1.0, max_step / jnp.maximum(jnp.max(jnp.abs(d)), jnp.finfo(dtype).tiny))
    ok = eq.converged & jnp.all(jnp.isfinite(d))
    q_new = jnp.where(ok, feasible.clamp(q + d * scale), q)
    if rotation is None:
        orientation_error = jnp.full((), jnp.nan, dtype)
    else:
        orientation_error = angle_between(eq.tip_rotation, rotation)
    return IKStep(joints=Joints(q_new[:n], q_new[n:]), equilibrium=eq,
                  position_error=jnp.linalg.norm(eq.tip_position - position), orientation_error=orientation_error)
