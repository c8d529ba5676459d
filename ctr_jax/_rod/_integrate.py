"""Fixed-grid integration of the rod equations: an explicit Runge-Kutta tableau inside `lax.scan`.

The tableau comes from a diffrax solver (default: classic RK4, defined here as a diffrax solver;
any `diffrax.AbstractERK` such as `diffrax.Tsit5()` or `diffrax.Bosh3()` works). We do not call
`diffrax.diffeqsolve` or the solver's own `step`: `diffeqsolve` runs a `while_loop` (costly under
`jax.vmap`), and the generic `step` loops over stages with buffers, which is slower than unrolled
stages under forward-mode autodiff in a batch. Our grid has a static number of steps with every
segment breakpoint on a step boundary, so each step starts with a fresh evaluation of the vector
field (no FSAL reuse across a jump).

An integrator wrapped in `FlatState` carries the state as one vector (`RodState.flat`) instead of its
six leaves: the same numbers, and different XLA programs. On the CPU, where the integration is bound by
the number of kernels XLA launches, the flat state is faster under forward mode with directions of the
joints or loads (the step grid then carries tangents) and in vmapped batches, but slower in a single
solve's Newton Jacobian, whose only directions are the unknowns' (`experiments/state_layout.py` measures
both). So it is chosen per use: the derivative pass and the batched programs carry the flat state
(`with_flat_state`), a single `ctr.solve` the leaves.
"""

from __future__ import annotations

import functools
from typing import ClassVar

import diffrax
import equinox as eqx
import jax
import numpy as np
from jaxtyping import Array, Float

from .._segments import StepGrid
from ._vector_field import RodConstants, RodState, rod_vector_field

_rk4_tableau = diffrax.ButcherTableau(
    c=np.array([0.5, 0.5, 1.0]),
    b_sol=np.array([1 / 6, 1 / 3, 1 / 3, 1 / 6]),
    b_error=np.zeros(4),
    a_lower=(np.array([0.5]), np.array([0.0, 0.5]), np.array([0.0, 0.0, 1.0])),
)


class RK4(diffrax.AbstractERK):
    """The classic fourth-order Runge-Kutta method (4 stages), as a diffrax solver.

    It has no embedded error estimate, so use it with a fixed step grid only.
    """

    tableau: ClassVar[diffrax.ButcherTableau] = _rk4_tableau
    interpolation_cls: ClassVar = diffrax.ThirdOrderHermitePolynomialInterpolation.from_k

    def order(self, terms):
        del terms
        return 4


def _combine(y, h, weights, rates):
    """y + h * sum_j weights[j] * rates[j] leaf by leaf (a `RodState` or its flat vector), skipping zero
    weights (weights are static numbers)."""
    terms = [(float(w), k) for w, k in zip(weights, rates) if w != 0]

    def leaf(y_leaf, *k_leaves):
        increment = sum(w * k for (w, _), k in zip(terms, k_leaves))
        return y_leaf + h * increment

    return jax.tree_util.tree_map(leaf, y, *[k for _, k in terms])


def flat_vector_field(s, y: Float[Array, " 10+4N"], args) -> Float[Array, " 10+4N"]:
    """`rod_vector_field` on the state as one vector (`RodState.flat`)."""
    return rod_vector_field(s, RodState.from_flat(y), args).flat()


def runge_kutta_step(tableau: diffrax.ButcherTableau, field, s, h, y, args):
    """One explicit Runge-Kutta step of size h from arc length s, stages unrolled, of `field`
    (`rod_vector_field` on a `RodState`, or `flat_vector_field` on its flat vector)."""
    rates = [field(s, y, args)]
    for stage, (c, a) in enumerate(zip(tableau.c, tableau.a_lower), start=1):
        y_stage = _combine(y, h, a, rates[:stage])
        rates.append(field(s + float(c) * h, y_stage, args))
    return _combine(y, h, tableau.b_sol, rates)


@functools.cache
def _jitted_step(integrator_type, field):
    """`runge_kutta_step` of the tableau of `integrator_type` and the `field` of a state layout, as one
    `jax.jit` function per tableau and layout. The solvers trace the integration many times over
    (Newton, its Jacobian, the stability test, vmap); JAX reuses a jitted function's traced program,
    and its jvp and vmap transforms, between traces with the same shapes instead of tracing the vector
    field again: shorter first calls, the compiled program and its results unchanged (XLA inlines
    the call).
    """
    return jax.jit(functools.partial(runge_kutta_step, integrator_type.tableau, field))


class FlatState(eqx.Module):
    """`integrator`, with every integration carrying the state as one vector: what the derivative pass
    (`_problem.tip_partials`) and the vmapped programs of `ctr.sweep`, `ctr.inverse_kinematics` and
    `ctr.estimate_tip_force` (`ShootingSolver.for_batches`) use."""

    integrator: diffrax.AbstractERK

    @property
    def tableau(self):
        return self.integrator.tableau


def with_flat_state(integrator) -> FlatState:
    """`integrator` wrapped in `FlatState` (once)."""
    return integrator if isinstance(integrator, FlatState) else FlatState(integrator)


def integrate(
    integrator: diffrax.AbstractERK,
    y0: RodState,
    constants: RodConstants,
    grid: StepGrid,
    *,
    save_all: bool,
):
    """Integrate from s = 0 over every step of `grid` with the tableau of `integrator`.

    Returns the state at the tip, or, with `save_all=True`, the states at s = 0 and after every step
    (a `RodState` whose leaves have a leading axis of length M + 1). An `integrator` wrapped in
    `FlatState` carries the state as one vector (see the module's docstring for when that is faster);
    the results are the same.
    """
    flat_state = isinstance(integrator, FlatState)
    if flat_state:
        integrator = integrator.integrator
    tableau = integrator.tableau
    if not isinstance(tableau, diffrax.ButcherTableau):
        raise TypeError("ShootingSolver.integrator: expected an explicit Runge-Kutta diffrax solver "
                        f"with a single Butcher tableau (e.g. ctr.RK4(), diffrax.Tsit5()), got {integrator}")

    field = flat_vector_field if flat_state else rod_vector_field
    if tableau is getattr(type(integrator), "tableau", None):
        step_fn = _jitted_step(type(integrator), field)
    else:  # a tableau set on the instance: not shared between instances, so not cached
        step_fn = functools.partial(runge_kutta_step, tableau, field)

    def body(y, step):
        y1 = step_fn(step.start, step.size, y, (constants, step))
        return y1, (y1 if save_all else None)

    y_tip, ys = jax.lax.scan(body, y0.flat() if flat_state else y0, grid)
    if flat_state:
        y_tip = RodState.from_flat(y_tip)
        ys = jax.vmap(RodState.from_flat)(ys) if save_all else None
    if not save_all:
        return y_tip
    return jax.tree_util.tree_map(lambda a, b: jax.numpy.concatenate([a[None], b]), y0, ys)
