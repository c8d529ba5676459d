"""`ctr.stability`: the conjugate-point test of an equilibrium (`_conjugate_point.py`) with det J(s) along
the robot, solving for the equilibrium first where none is given."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from .._equilibrium import Equilibrium
from .._joints import Joints
from .._loads import Loads
from .._robot import Robot
from .._rod._problem import is_stable, shooting_problem
from ._conjugate_point import conjugate_point_test
from ._settings import ShootingSolver
from ._solve import solve


class Stability(eqx.Module):
    """Result of `stability`.

    - `stable` bool: converged and det J(s) > 0 at every sample. `margin`: min over s of det J(s).
    - `arc_length` (P,) m and `determinant` (P,): det J(s) at s = 0 and after every integration step.
    - `equilibrium`: the equilibrium that was tested.
    """

    stable: Bool[Array, ""]
    margin: Float[Array, ""]
    arc_length: Float[Array, " P"]
    determinant: Float[Array, " P"]
    equilibrium: Equilibrium


def stability(
    robot: Robot,
    joints: Joints,
    loads: Loads | None = None,
    *,
    solver: ShootingSolver = ShootingSolver(),
    guess: Equilibrium | jax.Array | None = None,
    equilibrium: Equilibrium | None = None,
) -> Stability:
    """Stability of the equilibrium of `robot` at `joints` under `loads`, with det J(s) along the robot.

    **Arguments:** as for `ctr.solve` (`solver`: its steps are the samples of det J; `guess`: a warm
    start of the solve); `equilibrium`: test this solution of the same problem (e.g. one found by
    continuation) instead of solving. Batch with `jax.vmap`.
    """
    loads = Loads() if loads is None else loads
    if equilibrium is None:
        equilibrium = solve(robot, joints, loads, solver=solver, guess=guess)
    return _stability(robot, joints, loads, solver, equilibrium)


@eqx.filter_jit
def _stability(robot, joints, loads, solver, equilibrium) -> Stability:
    problem = shooting_problem(robot, joints, loads, solver.num_steps)
    determinant, margin, _ = conjugate_point_test(equilibrium.shooting_unknowns / problem.moment_scale, problem,
                                               solver.integrator)
    return Stability(
        stable=is_stable(equilibrium.converged, margin),
        margin=margin,
        arc_length=jnp.concatenate([problem.grid.start[:1], problem.grid.start + problem.grid.size]),
        determinant=determinant,
        equilibrium=equilibrium,
    )
