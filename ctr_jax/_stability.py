"""Elastic stability of an equilibrium: the Jacobi (conjugate point) test on the shooting map.

Following Ha, Park and Dupont ("Elastic stability of concentric tube robots: a stability measure
and design test", IEEE T-RO 32(1), 2016, and their extension to external loads), an equilibrium
of the boundary-value problem is a strict minimum of the potential energy when the shooting map has
no conjugate point along the robot: with J(s) = d(moments at s) / d(moments at s = 0) (the bending
moment in the Bishop frame and every tube's torsional moment, frozen beyond its end; dead loads do
not vary with the state), det J(s) must not vanish on (0, tip]. At s = 0, J = I.

`Stability.margin` is the smallest det J over the samples (dimensionless, scaled moments): it is
positive for a stable equilibrium and crosses zero where stability is lost (for two identical tubes
at 180 deg, at L kappa sqrt(EI / GJ) = pi / 2). Its size is not a distance to instability in any
physical unit; compare it along a path or a design parameter.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from ._equilibrium import Equilibrium
from ._integrate import integrate
from ._joints import Joints
from ._loads import Loads
from ._robot import Robot
from ._rotation import quaternion_to_matrix
from ._shooting import ShootingSolver, _initial_state, shooting_problem, solve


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
    equilibrium: Equilibrium | None = None,
) -> Stability:
    """Stability of the equilibrium of `robot` at `joints` under `loads` (or of `equilibrium`, a
    solution of the same problem, e.g. one found by continuation). Batch with `jax.vmap`."""
    loads = Loads() if loads is None else loads
    if equilibrium is None:
        equilibrium = solve(robot, joints, loads, solver=solver)
    problem = shooting_problem(robot, joints, loads, solver)
    unknowns = jax.lax.stop_gradient(equilibrium.shooting_unknowns) / problem.moment_scale

    def moments_along(x):
        states = integrate(solver.integrator, _initial_state(x, problem), problem.constants, problem.grid,
                           save_all=True)
        rotations = jax.vmap(quaternion_to_matrix)(states.quaternion)
        bending = jnp.einsum("pji,pj->pi", rotations, states.moment)[:, :2]
        return jnp.concatenate([bending, states.torsional_moments], axis=1) / problem.moment_scale

    jacobians = jax.jacfwd(moments_along)(unknowns)  # (P, N + 2, N + 2)
    determinant = jnp.linalg.det(jacobians)
    margin = jnp.min(determinant[1:])
    return Stability(
        stable=equilibrium.converged & (margin > 0),
        margin=margin,
        arc_length=equilibrium.arc_length,
        determinant=determinant,
        equilibrium=equilibrium,
    )
