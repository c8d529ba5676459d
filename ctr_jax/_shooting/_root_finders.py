"""Newton's and Broyden's methods for the shooting residual, as optimistix root finders, and the objects
that choose between them in `ShootingSolver` (`Newton()`, `Broyden()`).

`optx.Newton` forms its Jacobian through `jax.linearize` and a lineax operator; for our small dense
systems (N + 2 unknowns) a forward-mode `jax.jacfwd` (one primal pass plus N + 2 tangents, batched)
and an LU solve are cheaper under `jax.vmap`. Being an `optx.AbstractRootFinder`,
it runs inside `optx.root_find`, so result codes and step statistics work as for optimistix's own
solvers; derivatives come from `attach_implicit_derivative` at the root found.

Globalisation: steps are limited to `max_step * (1 + |y|)` (max norms of the scaled unknowns), so
that a far-off iterate cannot throw the integration into a meaningless region. (A backtracking line
search on |f| was tried and dropped: it did not rescue the large-deflection elastica cases, which
need load ramping, and it added a residual evaluation per iteration and a fifth of the compile
time.)

The solve terminates when the full Newton step is below `atol + rtol |y|`: Newton converges
quadratically near a regular root, so the accepted iterate is then far more accurate than the
tolerance; `ctr.solve` also checks the residual it returns.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import optimistix as optx
from jaxtyping import Array, Bool, Int, PyTree, Scalar

from .. import _small_linalg as small_linalg


class _NewtonState(eqx.Module):
    diff: Array
    finite: Bool[Array, ""]
    step: Int[Array, ""]


class ShootingNewton(optx.AbstractRootFinder):
    """Newton's method with a dense forward-mode Jacobian and a step limit (y: a 1-D array)."""

    rtol: float
    atol: float
    norm: Callable[[PyTree], Scalar] = optx.max_norm
    max_step: float = 1.0

    def init(self, fn, y, args, options, f_struct, aux_struct, tags) -> _NewtonState:
        del fn, args, options, f_struct, aux_struct, tags
        return _NewtonState(diff=jnp.full_like(y, jnp.inf), finite=jnp.array(True),
                            step=jnp.array(0))

    def step(self, fn, y, args, options, state: _NewtonState, tags):
        del options, tags

        def residual_and_aux(z):
            out, aux = fn(z, args)
            return out, (out, aux)

        jacobian, (residual, aux) = jax.jacfwd(residual_and_aux, has_aux=True)(y)
        newton_step = small_linalg.solve(jacobian, residual)
        limit = self.max_step * (1.0 + self.norm(y))
        diff = newton_step * jnp.minimum(1.0, limit / self.norm(newton_step))
        finite = jnp.all(jnp.isfinite(newton_step))
        new_state = _NewtonState(diff=newton_step, finite=finite, step=state.step + 1)
        # on divergence keep the last finite iterate: the solve stops and reports failure, and implicit
        # differentiation downstream sees finite values
        return jnp.where(finite, y - diff, y), new_state, aux

    def terminate(self, fn, y, args, options, state: _NewtonState, tags):
        del fn, args, tags
        return _terminate(self, y, options, state)

    def postprocess(self, fn, y, aux, args, options, state, tags, result) -> tuple[Any, Any, dict]:
        del fn, args, options, state, tags, result
        return y, aux, {}


class _BroydenState(eqx.Module):
    jacobian: Array  # (n, n) current approximation of d residual / d y
    residual: Array  # (n,) the residual at the current iterate
    diff: Array
    finite: Bool[Array, ""]
    step: Int[Array, ""]


def _terminate(solver, y, options, state):
    """Stop on a small step (success) or a non-finite iterate (divergence); also after
    `options["step_cap"]` iterations of this call (a traced integer: `ctr.sweep` runs long solves
    over several calls, continuing from the iterate), reported as `nonlinear_max_steps_reached`."""
    scale = solver.atol + solver.rtol * jnp.abs(y)
    small = solver.norm(state.diff / scale) < 1
    result = optx.RESULTS.where(state.finite, optx.RESULTS.successful, optx.RESULTS.nonlinear_divergence)
    done = small | jnp.logical_not(state.finite)
    cap = None if options is None else options.get("step_cap")
    if cap is not None:
        capped = jnp.logical_not(done) & (state.step >= cap)
        result = optx.RESULTS.where(capped, optx.RESULTS.nonlinear_max_steps_reached, result)
        done = done | capped
    return done, result


class ShootingBroyden(optx.AbstractRootFinder):
    """Broyden's ("good") quasi-Newton method, started from an exact forward-mode Jacobian.

    Each iteration costs one residual evaluation (an integration) instead of Newton's integration
    with N + 2 tangents (several residuals' worth under `jax.vmap`), at the price of superlinear
    instead of quadratic convergence. `options={"jacobian": J}` starts from a given Jacobian (the
    neighbour's, along a continuation) and skips even the first exact one. Same step limit and
    stopping rule as `ShootingNewton`; the final approximation is `state.jacobian`.
    """

    rtol: float
    atol: float
    norm: Callable[[PyTree], Scalar] = optx.max_norm
    max_step: float = 1.0

    def init(self, fn, y, args, options, f_struct, aux_struct, tags) -> _BroydenState:
        del f_struct, aux_struct, tags
        options = {} if options is None else options
        given = options.get("jacobian")
        # the exact Jacobian, with the residual as a by-product of the same pass
        exact_jacobian = jax.jacfwd(lambda z: (fn(z, args)[0],) * 2, has_aux=True)
        if given is None:
            jacobian, residual = exact_jacobian(y)
        elif options.get("exact_where_missing", False):  # a NaN in `given`: form the exact one
            exact, residual = exact_jacobian(y)
            given = jnp.asarray(given, y.dtype)
            jacobian = jnp.where(jnp.all(jnp.isfinite(given)), given, exact)
        else:
            residual = fn(y, args)[0]
            jacobian = jnp.asarray(given, y.dtype)
        return _BroydenState(jacobian=jacobian, residual=residual, diff=jnp.full_like(y, jnp.inf),
                             finite=jnp.all(jnp.isfinite(residual)), step=jnp.array(0))

    def step(self, fn, y, args, options, state: _BroydenState, tags):
        del options, tags
        newton_step = small_linalg.solve(state.jacobian, state.residual)
        limit = self.max_step * (1.0 + self.norm(y))
        change = -newton_step * jnp.minimum(1.0, limit / self.norm(newton_step))
        y_new = y + change
        residual, aux = fn(y_new, args)
        # rank-one update so that J_new change = residual change (the secant condition)
        secant_error = residual - state.residual - state.jacobian @ change
        length_squared = jnp.dot(change, change)
        jacobian = state.jacobian + jnp.outer(secant_error, change) / jnp.where(length_squared > 0, length_squared, 1.0)
        finite = jnp.all(jnp.isfinite(residual)) & jnp.all(jnp.isfinite(jacobian))
        new_state = _BroydenState(
            jacobian=jnp.where(finite, jacobian, state.jacobian),
            residual=jnp.where(finite, residual, state.residual),
            diff=newton_step, finite=finite, step=state.step + 1)
        return jnp.where(finite, y_new, y), new_state, aux

    def terminate(self, fn, y, args, options, state: _BroydenState, tags):
        del fn, args, tags
        return _terminate(self, y, options, state)

    def postprocess(self, fn, y, aux, args, options, state, tags, result) -> tuple[Any, Any, dict]:
        del fn, args, options, state, tags, result
        return y, aux, {}


class Newton(eqx.Module):
    """The root finder of `ShootingSolver(root_finder=ctr.Newton())`: Newton's iteration, an exact
    forward-mode Jacobian (N + 2 tangents of one integration) every iteration, quadratic convergence.
    Its tolerances and step limit are the solver's (`rtol`, `atol`, `max_step`)."""

    def optimistix_root_finder(self, rtol: float, atol: float, max_step: float) -> ShootingNewton:
        """The optimistix root finder of this iteration with these tolerances and step limit."""
        return ShootingNewton(rtol=rtol, atol=atol, max_step=max_step)


class Broyden(eqx.Module):
    """The root finder of `ShootingSolver(root_finder=ctr.Broyden())`: an exact forward-mode Jacobian
    once, then Broyden's rank-one updates, one integration per iteration, superlinear convergence.
    A search that resumes (a sweep's refilling slots, a continuation line) starts from the Jacobian
    approximation handed on to it. Its tolerances and step limit are the solver's."""

    def optimistix_root_finder(self, rtol: float, atol: float, max_step: float) -> ShootingBroyden:
        """The optimistix root finder of this iteration with these tolerances and step limit."""
        return ShootingBroyden(rtol=rtol, atol=atol, max_step=max_step)


ROOT_FINDERS = (Newton, Broyden)


def _is_none(x) -> bool:
    return x is None


@eqx.filter_custom_jvp
def attach_implicit_derivative(root, args, fn):
    """`root` (a root of `fn(y, args)`, found by any method: Newton, Broyden, energy descent,
    continuation; its own tangent is ignored) with the implicit-function-theorem derivative attached:
    d root = -(dfn/dy)^-1 (dfn/dargs) d args, so that how a root was found never affects its
    derivatives. `fn` returns a 1-D array of root's size.

    This is `optx.ImplicitAdjoint` for a known root, with the linear solve by the unrolled LU of
    `_small_linalg` (no LAPACK, which can deadlock batched on CPU) and without lineax's run-time
    check of the solve: that check is a host callback, which keeps every differentiated program out
    of JAX's persistent compilation cache. A singular Jacobian (a failed or bifurcating element) gives
    a non-finite derivative instead of an error; its `converged` / `stable` flags already say so."""
    del args, fn
    return root


@attach_implicit_derivative.def_jvp
def _attach_implicit_derivative_jvp(primals, tangents):
    root, args, fn = primals
    _, t_args, _ = tangents
    if t_args is None or all(t is None for t in jax.tree_util.tree_leaves(t_args, is_leaf=_is_none)):
        return root, jnp.zeros_like(root)
    no_tangent = jax.tree_util.tree_map(_is_none, t_args, is_leaf=_is_none)
    fixed, moving = eqx.partition(args, no_tangent, is_leaf=_is_none)
    _, d_residual = jax.jvp(lambda m: fn(root, eqx.combine(m, fixed)), (moving,), (t_args,))
    jacobian = jax.jacfwd(lambda y: fn(y, args))(root)
    return root, -small_linalg.solve(jacobian, d_residual)
