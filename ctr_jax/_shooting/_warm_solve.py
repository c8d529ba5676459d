"""`ctr.solve_with_jacobian`: a warm solve with its tip Jacobian from Newton passes that carry the joints'
directions (`_control.py`), for control loops with their own control law; `ctr.ik_step` takes its step
from the same solve (`control_solve`)."""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import equinox.internal as eqxi
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from .._configuration import apply_checks, configuration_checks
from .._equilibrium import Equilibrium
from .._joints import Joints
from .._loads import Loads
from .._robot import Robot
from .._rod._problem import (
    equilibrium_from_states,
    implicit_tip_derivatives,
    initial_state,
    is_stable,
    shooting_problem,
    tip_partials,
)
from ._conjugate_point import jacobi_samples, margin_of_jacobi_fields
from ._control import ControlRoot, solve_with_tip_partials
from ._derivatives import pose_rows
from ._settings import ShootingSolver
from ._solve import boundary_residual_limit, search_from_guess


class EquilibriumWithJacobian(NamedTuple):
    """Result of `ctr.solve_with_jacobian` (unpacks as `eq, jacobian = ...`).

    - `equilibrium`: the `Equilibrium` (tip samples).
    - `jacobian` (6, 2N): the tip Jacobian, as `ctr.jacobian` defines it.
    """

    equilibrium: Equilibrium
    jacobian: Float[Array, "6 2N"]


def solve_with_jacobian(
    robot: Robot,
    joints: Joints,
    loads: Loads | None = None,
    *,
    guess: Equilibrium | Array | None = None,
    solver: ShootingSolver = ShootingSolver(),
) -> EquilibriumWithJacobian:
    """The equilibrium at `joints` and its tip Jacobian, warm from `guess`, for control loops with their
    own control law: the solve of `ctr.ik_step` without its step.

    **Returns:** an `EquilibriumWithJacobian` `(equilibrium, jacobian)`: the `Equilibrium` (tip samples; pass it, or its
    `shooting_unknowns`, as the next call's `guess`; `converged` and, unless the solver's stability is
    "off", `stable` hold as in `ctr.solve`, "ensure" included) and the tip Jacobian (6, 2N) as
    `ctr.jacobian` defines it (columns delta beta_1..N (m), delta alpha_1..N (rad); rows delta p (m),
    delta phi (rad), world frame; loads fixed in the world frame; NaN where not converged).

    Newton passes that carry the joints' directions (`ctr.ik_step`'s solve): a warm call integrates
    the backbone twice, where `ctr.solve` followed by `ctr.jacobian` solves twice. The price: the root
    is within the solver's tolerance (the last Newton step is not taken), and no derivatives flow
    through it (differentiate `ctr.solve` or `ctr.jacobian` instead). Unbatched and jittable
    (`jax.jit` with static `solver`; in a control loop build `Loads` inside the jitted function, as for
    `ctr.ik_step`); batch with `jax.vmap`.
    """
    loads = Loads() if loads is None else loads
    eq, d_position, d_rotation = control_solve(robot, joints, loads, guess, solver)
    return EquilibriumWithJacobian(eq, pose_rows(eq, (eq.tip_position, eq.tip_rotation, d_position, d_rotation)))


def control_solve(robot: Robot, joints: Joints, loads: Loads, guess, solver: ShootingSolver):
    """The equilibrium at `joints` (checked here; tip samples; warm from `guess`, an `Equilibrium` or its
    shooting unknowns, N m) and its tip position and
    rotation derivatives (3, 2N), (3, 3, 2N) with respect to q = (translations, rotations): Newton
    passes that carry the joint directions (`_control.py`), the conjugate-point test unless stability
    is "off"; with "ensure", where that root is not a stable equilibrium, `ctr.solve`'s search and
    descent from it, and the derivative pass at the result. Not differentiable."""
    n = robot.num_tubes
    if isinstance(guess, Equilibrium):
        guess = guess.shooting_unknowns
    joints = apply_checks(configuration_checks(robot, joints, loads), joints)
    robot, joints, loads = eqxi.nondifferentiable(
        (robot, joints, loads), msg="ctr.ik_step is not differentiable with respect to the robot, joints or "
                                    "loads (differentiate ctr.solve or ctr.jacobian instead)")

    def problem_of(x):
        return shooting_problem(robot, Joints(x[:n], x[n:]), loads, solver.num_steps)

    q = jnp.concatenate([joints.translation, joints.rotation])
    # the conjugate-point test from the Jacobi fields that the accepted iterate's pass carries anyway
    along = None if solver.stability == "off" else jacobi_samples
    root = solve_with_tip_partials(problem_of, q, guess, solver, boundary_residual_limit(solver, q.dtype), along)
    problem = root.problem
    if along is None:
        margin = jnp.full((), jnp.nan, q.dtype)
    else:
        m = root.unknowns.shape[0]
        moments, angles = (d[..., :m] * problem.moment_scale for d in root.partials.d_along)  # scaled unknowns
        margin = jnp.where(root.converged, margin_of_jacobi_fields(moments, angles)[1], jnp.nan)
    stabilised = jnp.array(False)
    if solver.stability == "ensure":
        def stabilise(carry):
            root, _, _, q, loads, _ = carry
            # XLA hoists what depends only on values the loop does not change (the robot, the joints, the
            # loads: the descent's setup, ~100 kernels in an XLA profile) out of the loop, where it runs on
            # every call, also when the loop does not; the barrier ties them to the iterate, which changes
            arrays, static = eqx.partition(robot, eqx.is_array)
            root, arrays, q, loads = jax.lax.optimization_barrier((root, arrays, q, loads))
            joints = Joints(q[:n], q[n:])
            found = search_from_guess(eqx.combine(arrays, static), joints, loads, solver, root.unknowns, "tip",
                                      stabilise=True, checked=True)
            unknowns = jnp.where(jnp.all(jnp.isfinite(found.shooting_unknowns)), found.shooting_unknowns, 0.0)
            partials = tip_partials(unknowns, q, problem_of, solver.integrator, along)
            new = ControlRoot(unknowns=unknowns, partials=partials, converged=found.converged, result=found.result,
                              num_steps=root.num_steps + found.num_newton_steps.astype(root.num_steps.dtype),
                              problem=root.problem)
            return new, found.margin, found.stabilised, q, loads, jnp.array(True)

        def needed(carry):
            root, margin, _, _, _, tried = carry
            return jnp.logical_not(tried) & jnp.logical_not(is_stable(root.converged, margin))

        root, margin, stabilised, *_ = jax.lax.while_loop(
            needed, stabilise, (root, margin, stabilised, q, loads, jnp.array(False)))
    _, _, d_position, d_rotation = implicit_tip_derivatives(root.partials)
    scaled = root.unknowns / problem.moment_scale
    base = initial_state(scaled, problem)
    states = jax.tree_util.tree_map(lambda a, b: jnp.stack([a, b]), base, root.partials.tip)
    eq = equilibrium_from_states(states, problem, scaled, root.partials.residual, converged=root.converged,
                                 result=root.result, num_steps=root.num_steps, stable=is_stable(root.converged, margin),
                                 margin=margin, stabilised=stabilised, samples="tip")
    return eq, d_position, d_rotation
