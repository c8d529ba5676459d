"""The solve of a control step (`ctr.ik_step`): Newton on the shooting unknowns whose passes also give
the tip Jacobian and, with the stability test, the Jacobi fields, for warm-started calls in control loops.

A control loop needs, per call, the equilibrium at the new joints (warm from the previous one), its
tip Jacobian and its stability verdict. Done as `ctr.solve` then the derivative pass, a warm call
integrates the backbone five times: two Newton passes (primal plus N + 2 tangents), the stability test
(N + 2 tangents, every sample kept), the output integration and the derivative pass (N + 2 + K
tangents). Here the first Newton pass carries the unknowns' directions only, and every later one is
the derivative pass (`_rod._problem.tip_partials`: the residual, its Jacobian, the tip pose's partial
derivatives with respect to the unknowns and the K parameters, and optionally the Jacobi fields along
the backbone, in one forward-mode integration); Newton stops at the iterate it has just evaluated once
the step it would take from it is below the tolerance, so that iterate, its tip pose, its tip Jacobian
(the implicit function theorem) and its conjugate-point test all come from the last pass. A warm call
is two passes. The price: the iterate returned is within the tolerance of the root (the step not
taken) instead of one quadratic step beyond it, as in `ctr.solve`.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import optimistix as optx

from .. import _small_linalg as small_linalg
from .._rod._problem import (
    ShootingProblem,
    TipPartials,
    residual_is_small,
    rigid_guess,
    shooting_residual,
    tip_partials,
)


class ControlRoot(eqx.Module):
    """A root of `problem_of(parameters)` found by `solve_with_tip_partials`.

    - `unknowns` (N + 2,) N m: the last iterate (the root where `converged`).
    - `partials`: the `TipPartials` at `unknowns` (residual, tip state and pose, partial derivatives).
    - `converged`: the Newton step from `unknowns` is below the tolerance and the scaled boundary
      residual below `residual_limit`; `num_steps`: passes made.
    - `problem`: `problem_of(parameters)`, without derivatives.
    """

    unknowns: jax.Array
    partials: TipPartials
    converged: jax.Array
    result: optx.RESULTS
    num_steps: jax.Array
    problem: ShootingProblem


def solve_with_tip_partials(problem_of, parameters, guess, solver, residual_limit, along=None) -> ControlRoot:
    """Newton from `guess` (N m, (N + 2,); None or non-finite: the torsionally rigid guess) on the
    residual of `problem_of(parameters)`, with `solver`'s tolerances, step limit and iteration limit
    (`ShootingSolver`: `rtol`, `atol`, `max_step`, `max_steps`; one Newton iteration per pass,
    whatever `root_finder` says; no load ramping). `along`: as in `tip_partials`, for every full pass. No
    derivatives flow through the iterations."""
    if solver.max_steps < 2:
        # the first pass only steps; a root is accepted on a later one (a full pass)
        raise ValueError("ShootingSolver.max_steps: ctr.ik_step and ctr.solve_with_jacobian need >= 2 "
                         f"(their first pass only takes a step, a later one accepts the root), got "
                         f"{solver.max_steps}")
    parameters = jax.lax.stop_gradient(parameters)
    problem = jax.lax.stop_gradient(problem_of(parameters))
    scale = problem.moment_scale
    default = rigid_guess(problem) * scale
    if guess is None:
        start = default
    else:
        guess = jax.lax.stop_gradient(jnp.asarray(guess, default.dtype))
        start = jnp.where(jnp.all(jnp.isfinite(guess)), guess, default)
    rtol, atol = solver.tolerances(start.dtype)
    m = start.shape[0]

    def evaluate(unknowns):
        return tip_partials(unknowns, parameters, problem_of, solver.integrator, along)

    def newton_step(unknowns, d_residual, residual):
        """The next iterate (N m), and whether the step to it is small (then it is not taken) and finite."""
        step = small_linalg.solve(d_residual[:, :m] * scale, residual)  # scaled
        scaled = unknowns / scale
        finite = jnp.all(jnp.isfinite(step))
        small = jnp.max(jnp.abs(step) / (atol + rtol * jnp.abs(scaled))) < 1
        limit = solver.max_step * (1.0 + jnp.max(jnp.abs(scaled)))
        step = step * jnp.minimum(1.0, limit / jnp.max(jnp.abs(step)))
        return jnp.where(small | jnp.logical_not(finite), unknowns, unknowns - step * scale), small, finite

    def body(carry):
        _, _, num_steps, _, _, unknowns = carry
        partials = evaluate(unknowns)
        new, small, finite = newton_step(unknowns, partials.d_residual, partials.residual)
        return unknowns, partials, num_steps + 1, small, finite, new

    # the first pass carries only the unknowns' directions (the parameters' cost as much again: the step
    # grid moves with the translations): from a warm start its step is rarely the last one
    first_jacobian, first_residual = jax.jacfwd(
        lambda u: (shooting_residual(u / scale, (problem, solver.integrator)),) * 2, has_aux=True)(start)
    start, _, finite = newton_step(start, first_jacobian, first_residual)

    def not_done(carry):
        _, _, num_steps, small, finite, _ = carry
        return jnp.logical_not(small) & finite & (num_steps < solver.max_steps)

    blank = jax.tree_util.tree_map(lambda x: jnp.full(x.shape, jnp.nan, x.dtype), jax.eval_shape(evaluate, start))
    # carry: the iterate evaluated last and its partials, passes, stop flags, the next iterate
    unknowns, partials, num_steps, small, finite, _ = jax.lax.while_loop(
        not_done, body, (start, blank, jnp.array(1), jnp.array(False), finite, start))
    converged = small & finite & residual_is_small(partials.residual, residual_limit)
    result = optx.RESULTS.where(
        small, optx.RESULTS.successful,
        optx.RESULTS.where(finite, optx.RESULTS.nonlinear_max_steps_reached, optx.RESULTS.nonlinear_divergence))
    return ControlRoot(unknowns=unknowns, partials=partials, converged=converged, result=result,
                       num_steps=num_steps, problem=problem)
