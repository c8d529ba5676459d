"""All equilibria of a configuration: shooting from many starts, distinct roots, their energy and
stability; and the number of stable equilibria over a batch of configurations (the "snap-risk map":
where a design can hold more than one stable shape, it can snap between them).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._configuration import apply_checks, check_shapes, configuration_checks, configuration_flags
from .._energy._potential import moments_are_zero, potential_energy_traced
from .._equilibrium import Equilibrium
from .._joints import Joints
from .._loads import Loads
from .._robot import Robot
from .._rod._problem import rigid_guess, shooting_problem, wound_unknowns
from .._shooting._settings import ShootingSolver
from .._shooting._solve import search_from_guess
from ._batching import progress_bar
from ._grid import grid_fields

if TYPE_CHECKING:  # xarray is imported on first use
    import xarray as xr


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
    """Scaled starting unknowns (num_starts, N + 2), in this order: the rigid guess, the zero guess,
    the rigid guess with one tube wound by +-pi/2 and +-pi more over its length (base torque
    +-GJ_i theta / l_i: other branches of the twist differ mainly there), then random perturbations of
    the rigid guess of growing size (in units of the reference moment)."""
    problem = jax.lax.stop_gradient(shooting_problem(robot, joints, loads, solver.num_steps))
    rigid = rigid_guess(problem)
    winds = wound_unknowns(rigid, robot, joints, problem)
    count = max(num_starts - 2 - winds.shape[0], 1)
    size = jnp.linspace(0.25, 3.0, count)[:, None]
    noise = jax.random.normal(key, (count, rigid.shape[0]), rigid.dtype)
    starts = jnp.concatenate([rigid[None], jnp.zeros_like(rigid)[None], winds, rigid[None] + size * noise])
    return starts[:num_starts] * problem.moment_scale


def _solve_from_starts_traced(robot, joints, loads, solver, num_starts, key):
    starts = _starts(robot, joints, loads, solver, num_starts, key)
    eqs = jax.vmap(lambda u: search_from_guess(robot, joints, loads, solver, u, "backbone", stabilise=False,
                                               checked=True))(starts)
    energy = jax.vmap(lambda eq: potential_energy_traced(robot, joints, loads, eq))(eqs)
    return eqs, jnp.where(moments_are_zero(loads), energy, jnp.nan)


_solve_from_starts = eqx.filter_jit(_solve_from_starts_traced)


@eqx.filter_jit
def _tips_from_starts(robot, joints, loads, solver, num_starts, key):
    """vmap over configurations (leading axis of `joints`) of the solves from every start: the keys that
    tell roots apart (tip, twists), converged and stable flags (no backbone samples kept)."""
    def one(j):
        eqs, _ = _solve_from_starts_traced(robot, j, loads, solver, num_starts, key)
        keys = jnp.concatenate([eqs.tip_position, eqs.tube_twist], axis=-1)
        return keys, eqs.converged, eqs.stable

    return jax.vmap(one)(joints)


def _distinct(keys: np.ndarray, usable: np.ndarray, distinct: float) -> list[int]:
    """Indices of the first of each group of usable roots whose keys differ by less than `distinct`."""
    kept: list[int] = []
    for k in np.flatnonzero(usable & np.all(np.isfinite(keys), axis=1)):
        if all(np.max(np.abs(keys[k] - keys[j])) >= distinct for j in kept):
            kept.append(k)
    return kept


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
      guess, the rigid guess with one tube wound by +-90 and +-180 deg more (4 N starts), and random
      perturbations of the rigid guess of growing size (seeded by `seed`).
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
    kept = _distinct(np.concatenate([eqs.tip_position, eqs.tube_twist], axis=1), eqs.converged, distinct)
    order = sorted(kept, key=lambda k: (np.isnan(energy[k]), energy[k]))
    chosen = jax.tree_util.tree_map(lambda x: x[np.asarray(order, int)], eqs)
    return Equilibria(equilibrium=chosen, energy=energy[order], stable=np.asarray(chosen.stable),
                      margin=np.asarray(chosen.margin), tip_position=np.asarray(chosen.tip_position),
                      num_stable=int(np.sum(chosen.stable)), num_starts=num_starts)


class StableCounts(eqx.Module):
    """Result of `count_stable_equilibria`, per configuration of the batch (arrays of its shape):
    `num_stable` (int), the number of distinct stable equilibria found (1: one stable shape; 2 or
    more: the robot can snap between shapes there; 0: none found or not valid), and `valid` (bool),
    False where the joints break the nesting rules (nothing solved there); `num_starts` per
    configuration."""

    num_stable: np.ndarray
    valid: np.ndarray
    num_starts: int = eqx.field(static=True)


def count_stable_equilibria(
    robot: Robot,
    joints: Joints,
    loads: Loads | None = None,
    *,
    num_starts: int = 32,
    solver: ShootingSolver = _CHECK_ONLY,
    seed: int = 0,
    distinct: float = 1e-6,
    chunk_size: int = 16,
    progress: bool = False,
) -> StableCounts:
    """Number of distinct stable equilibria found (see `equilibria`) at every configuration of a batch
    of joints (arrays (..., N)), the same loads for all: the snap-risk map of a design (1: one stable
    shape; 2 or more: the robot can snap between shapes there; 0: none found).

    Configurations are solved `chunk_size` at a time, each from `num_starts` starts (one compiled
    call per chunk: `chunk_size * num_starts` solves side by side). Configurations whose joints break
    the nesting rules are not solved (`valid` False, `num_stable` 0). **Returns:** `StableCounts`.
    """
    loads = Loads() if loads is None else loads
    if not isinstance(chunk_size, int) or chunk_size < 1:
        raise ValueError(f"count_stable_equilibria.chunk_size: expected an int >= 1, got {chunk_size!r}")
    if not isinstance(num_starts, int) or num_starts < 1:
        raise ValueError(f"count_stable_equilibria.num_starts: expected an int >= 1, got {num_starts!r}")
    check = eqx.tree_at(lambda s: s.stability, solver, "check") if solver.stability == "off" else solver
    n = robot.num_tubes
    translation, rotation = jnp.broadcast_arrays(jnp.asarray(joints.translation, float),
                                                 jnp.asarray(joints.rotation, float))
    if translation.shape[-1:] != (n,):
        raise ValueError(f"Joints.translation: expected shape (..., {n}), got {translation.shape}")
    batch = translation.shape[:-1]
    flat = Joints(translation.reshape(-1, n), rotation.reshape(-1, n))
    check_shapes(robot, Joints(flat.translation[0], flat.rotation[0]), loads)
    valid = np.asarray(jax.vmap(lambda j: jnp.all(configuration_flags(robot, j, loads)))(flat))
    counts = np.zeros(valid.shape, int)
    todo = np.flatnonzero(valid)
    key = jax.random.PRNGKey(seed)
    chunk_size = max(1, min(chunk_size, int(todo.size)))
    bar, task = progress_bar(progress, int(todo.size))
    with bar:
        for lo in range(0, todo.size, chunk_size):
            index = todo[lo:lo + chunk_size]
            padded = np.concatenate([index, np.full(chunk_size - index.size, index[0])])  # one compiled shape
            keys, converged, stable = jax.tree_util.tree_map(np.asarray, _tips_from_starts(
                robot, jax.tree_util.tree_map(lambda x: x[padded], flat), loads, check, num_starts, key))
            for row, k in enumerate(index):
                counts[k] = len(_distinct(keys[row], converged[row] & stable[row], distinct))
            bar.advance(task, index.size)
    return StableCounts(num_stable=counts.reshape(batch), valid=valid.reshape(batch), num_starts=num_starts)


def snap_risk_map(
    robot: Robot,
    axes,
    *,
    joints: Joints | None = None,
    loads: Loads | None = None,
    **options,
) -> xr.Dataset:
    """The number of stable equilibria over a grid of joint values: an `xarray.Dataset` with the
    variable `num_stable` (int; -1 where the joints break the nesting rules) and one dimension per
    axis. `axes`: ordered mapping from `translation[i]` (m), `rotation[i]` (rad) or `rotation_deg[i]`
    (deg) to 1-D values (as `ctr.sweep_grid`); `joints`: the values not swept (default zero);
    `options`: passed to `count_stable_equilibria` (num_starts, chunk_size, progress, ...).
    Plot it with `ctr.plot_snap_risk`."""
    import xarray as xr

    if any(name.startswith("tip_") for name in axes):
        raise ValueError("snap_risk_map.axes: only joint axes (translation[i], rotation[i], rotation_deg[i]); "
                         "the loads are the same at every point")
    loads = Loads() if loads is None else loads
    dims, coords, fields = grid_fields(robot, axes, joints, loads)
    found = count_stable_equilibria(robot, Joints(jnp.asarray(fields["translation"]),
                                                  jnp.asarray(fields["rotation"])), loads, **options)
    counts = np.where(found.valid, found.num_stable, -1)
    attrs = {"long_name": "number of distinct stable equilibria found", "description":
             "1: one stable shape; >= 2: the robot can snap between shapes; 0: none found; -1: joints not valid"}
    return xr.Dataset({"num_stable": (dims, counts, attrs),
                       "translation": (dims + ["tube"], fields["translation"], {"units": "m"}),
                       "rotation": (dims + ["tube"], fields["rotation"], {"units": "rad"})},
                      coords=coords, attrs={"library": "ctr_jax", "num_starts": options.get("num_starts", 32)})
