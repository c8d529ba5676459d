"""All equilibria of a configuration: shooting from many starts, distinct roots, their energy and
stability; and the number of stable equilibria over a batch of configurations (the "snap-risk map":
where a design can hold more than one stable shape, it can snap between them).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._configuration import apply_checks, check_shapes, configuration_checks
from ._energy import moments_are_zero, potential_energy_traced
from ._equilibrium import Equilibrium
from ._joints import Joints
from ._loads import Loads
from ._problem import rigid_guess, shooting_problem
from ._robot import Robot
from ._shooting import ShootingSolver, solve_traced

_CHECK_ONLY = ShootingSolver(stability="check")


class Equilibria(eqx.Module):
    """The distinct equilibria of one configuration found by `equilibria`, lowest energy first.

    - `equilibrium`: an `Equilibrium` with a leading axis K (backbone samples).
    - `energy` (K,) J: potential energy (NaN for loads with moments, which have none).
    - `stable` (K,) bool and `margin` (K,): the conjugate-point verdict of each.
    - `tip_position` (K, 3) m. `num_stable`: how many are stable. `num_starts`: starts tried.
    """

    equilibrium: Equilibrium
    energy: np.ndarray
    stable: np.ndarray
    margin: np.ndarray
    tip_position: np.ndarray
    num_stable: int = eqx.field(static=True)
    num_starts: int = eqx.field(static=True)

    @property
    def count(self) -> int:
        return int(self.energy.shape[0])


def _starts(robot, joints, loads, solver, num_starts, key):
    """Scaled starting unknowns (num_starts, N + 2): the rigid guess, the zero guess, and random
    perturbations of the rigid guess of growing size (in units of the reference moment)."""
    problem = jax.lax.stop_gradient(shooting_problem(robot, joints, loads, solver.num_steps))
    rigid = rigid_guess(problem)
    size = jnp.linspace(0.25, 3.0, max(num_starts - 2, 1))[:, None]
    noise = jax.random.normal(key, (max(num_starts - 2, 1), rigid.shape[0]), rigid.dtype)
    starts = jnp.concatenate([rigid[None], jnp.zeros_like(rigid)[None], rigid[None] + size * noise])
    return starts[:num_starts] * problem.moment_scale


@eqx.filter_jit
def _solve_from_starts(robot, joints, loads, solver, num_starts, key):
    starts = _starts(robot, joints, loads, solver, num_starts, key)
    eqs = jax.vmap(lambda u: solve_traced(robot, joints, loads, solver, u, "backbone", False, stabilise=False)[0])(
        starts)
    energy = jax.vmap(lambda eq: potential_energy_traced(robot, joints, loads, eq))(eqs)
    return eqs, jnp.where(moments_are_zero(loads), energy, jnp.nan)


def equilibria(
    robot: Robot,
    joints: Joints,
    loads: Loads | None = None,
    *,
    num_starts: int = 64,
    solver: ShootingSolver = _CHECK_ONLY,
    seed: int = 0,
    distinct: float = 1e-6,
) -> Equilibria:
    """The distinct equilibria of `robot` at `joints` under `loads` (one configuration, unbatched).

    **Arguments:**
    - `num_starts`: shooting solves, batched: from the default (torsionally rigid) guess, the zero
      guess, and random perturbations of the rigid guess of growing size (seeded by `seed`).
    - `solver`: the shooting settings (its `stability` setting is ignored: every root is tested, none
      is replaced).
    - `distinct`: two converged roots are the same equilibrium when their tip positions and tube
      twists differ by less than `distinct` (m, and rad for the twists).

    Finding every equilibrium is not guaranteed (none of the methods in use can); more starts find
    more. **Returns:** an `Equilibria`, lowest energy first (NaN energies last).
    """
    loads = Loads() if loads is None else loads
    if not isinstance(num_starts, int) or num_starts < 1:
        raise ValueError(f"equilibria.num_starts: expected an int >= 1, got {num_starts!r}")
    check = eqx.tree_at(lambda s: s.stability, solver, "check") if solver.stability == "off" else solver
    check_shapes(robot, joints, loads)
    apply_checks(configuration_checks(robot, joints, loads), joints)
    eqs, energy = _solve_from_starts(robot, joints, loads, check, num_starts, jax.random.PRNGKey(seed))
    eqs, energy = jax.tree_util.tree_map(np.asarray, (eqs, energy))
    keys = np.concatenate([eqs.tip_position, eqs.tube_twist], axis=1)
    kept: list[int] = []
    for k in np.flatnonzero(eqs.converged & np.all(np.isfinite(keys), axis=1)):
        if all(np.max(np.abs(keys[k] - keys[j])) >= distinct for j in kept):
            kept.append(k)
    order = sorted(kept, key=lambda k: (np.isnan(energy[k]), energy[k]))
    chosen = jax.tree_util.tree_map(lambda x: x[np.asarray(order, int)], eqs)
    return Equilibria(equilibrium=chosen, energy=energy[order], stable=np.asarray(chosen.stable),
                      margin=np.asarray(chosen.margin), tip_position=np.asarray(chosen.tip_position),
                      num_stable=int(np.sum(chosen.stable)), num_starts=num_starts)


def count_stable_equilibria(
    robot: Robot,
    joints: Joints,
    loads: Loads | None = None,
    *,
    num_starts: int = 32,
    solver: ShootingSolver = _CHECK_ONLY,
    seed: int = 0,
    distinct: float = 1e-6,
) -> np.ndarray:
    """Number of distinct stable equilibria found (see `equilibria`) at every configuration of a batch
    of joints (arrays (..., N)), same loads for all: the snap-risk map of a design (1: one stable
    shape; 2 or more: the robot can snap between shapes there). **Returns:** an int array (...)."""
    loads = Loads() if loads is None else loads
    batch = joints.translation.shape[:-1]
    flat = Joints(joints.translation.reshape(-1, robot.num_tubes), joints.rotation.reshape(-1, robot.num_tubes))
    counts = [equilibria(robot, Joints(flat.translation[k], flat.rotation[k]), loads, num_starts=num_starts,
                         solver=solver, seed=seed, distinct=distinct).num_stable
              for k in range(flat.translation.shape[0])]
    return np.asarray(counts, int).reshape(batch)
