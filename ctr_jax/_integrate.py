"""Fixed-grid integration of the rod equations with a diffrax Runge-Kutta step inside `lax.scan`.

`diffrax.diffeqsolve` runs a `while_loop`; under `jax.vmap` and forward-mode autodiff a `lax.scan`
over a grid whose length is static is much cheaper (see shared/STYLE.md), and our grid must put
steps exactly on the segment breakpoints anyway. So we take diffrax's solver objects (their
tableaux and step functions) and drive them ourselves. The step after a breakpoint is flagged as
`made_jump` so that FSAL solvers re-evaluate the vector field there.
"""

from __future__ import annotations

from typing import ClassVar

import diffrax
import jax
import jax.numpy as jnp
import numpy as np

from ._rod import RodConstants, RodState, rod_vector_field
from ._segments import StepGrid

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


def integrate(
    solver: diffrax.AbstractSolver,
    y0: RodState,
    constants: RodConstants,
    grid: StepGrid,
    *,
    save_all: bool,
):
    """Integrate from s = 0 over every step of `grid`.

    Returns the state at the tip, or, with `save_all=True`, the states at s = 0 and after every step
    (a `RodState` whose leaves have a leading axis of length M + 1).
    """
    term = diffrax.ODETerm(rod_vector_field)
    first_step = jax.tree_util.tree_map(lambda x: x[0], grid)
    state0 = solver.init(term, grid.start[0], grid.start[0] + grid.size[0], y0,
                         (constants, first_step))

    def body(carry, step):
        y, solver_state = carry
        y1, _, _, solver_state, _ = solver.step(
            term, step.start, step.start + step.size, y, (constants, step), solver_state,
            step.first_in_segment,
        )
        return (y1, solver_state), (y1 if save_all else None)

    (y_tip, _), ys = jax.lax.scan(body, (y0, state0), grid)
    if not save_all:
        return y_tip
    return jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a[None], b]), y0, ys)
