"""Batched equilibria: broadcasting joints and loads, chunks, progress, continuation, sharding.

`sweep` solves one equilibrium per element of the broadcast batch shape of `joints` and `loads`.
It processes the flattened batch in chunks of a fixed size (one compilation, bounded memory),
optionally sharded over several devices along the batch axis with `jax.sharding` (SPMD: the same
code runs on one CPU, several GPUs, or several processes or hosts after `jax.distributed.initialize()`,
where every process passes the same inputs, keeps the shards of its own devices, and the results of
every chunk are gathered on all processes).

Every element reports how it was started (`Sweep.start`): from the default guess (`COLD`), from
its neighbour's solution along the continuation axis (`NEIGHBOUR`), by load ramping (`RAMPED`) or
from the zero guess (`ZERO_GUESS`, no base moments); the last two are retried automatically, in that
order, for the elements that did not converge otherwise.

One module for the passes of a sweep (search, retries, test, stabilisation, continuation): they are
steps of one algorithm over the same host-side state (the equilibria so far, start codes, what is still
untested) and call the same compiled batch programs; split, each module would take that state and
those programs from the others.
"""

from __future__ import annotations

import dataclasses
import enum
import math
import time
from collections.abc import Sequence
from typing import TYPE_CHECKING, Literal, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from .._configuration import configuration_flags
from .._dataset import START_DESCRIPTION, equilibrium_dataset
from .._equilibrium import Equilibrium
from .._joints import Joints
from .._loads import Loads
from .._robot import Robot
from .._rod._problem import is_stable
from .._shooting._root_finders import Broyden, Newton
from .._shooting._settings import ShootingSolver
from .._shooting._solve import (
    NEARBY_MAX_STEPS,
    descent_start,
    energy_at_root,
    margin_and_starts,
    search_and_jacobian,
    search_from_guess,
)
from .._validation import from_host
from ._batching import (
    batch_shape_of,
    batch_sharding,
    batch_size,
    blank_invalid,
    chunked,
    default_chunk_size,
    flatten_joints,
    flatten_loads,
    multiple_of,
    progress_bar,
    put_on,
    take_elements,
    to_host,
)

if TYPE_CHECKING:  # xarray is imported on first use
    import xarray as xr


class Start(enum.IntEnum):
    """How an element of a sweep was started (`Sweep.start` holds these codes as ints)."""

    COLD = 0  # from the default (torsionally rigid) guess
    NEIGHBOUR = 1  # from its neighbour's solution along the continuation axis
    RAMPED = 2  # retried with load ramping
    ZERO_GUESS = 3  # retried from the zero guess
    STABILISED = 4  # its root was unstable (or not found): energy descent to a stable equilibrium


COLD, NEIGHBOUR, RAMPED, ZERO_GUESS, STABILISED = (Start.COLD, Start.NEIGHBOUR, Start.RAMPED, Start.ZERO_GUESS,
                                                   Start.STABILISED)

# iterations per compiled call of a cold sweep: most equilibria of the benchmark robots converge
# within these (`experiments/benchmark.py`)
_STEPS_PER_CALL = {Newton: 8, Broyden: 12}

class Sweep(eqx.Module):
    """Result of `sweep`: arrays with the broadcast batch shape S in front.

    - `equilibrium`: an `Equilibrium` whose arrays have shape S + (their single-solve shape).
    - `start` (S,) int: a `ctr.Start` code, how each element was found: `COLD` (0), `NEIGHBOUR` (1),
      `RAMPED` (2), `ZERO_GUESS` (3) or `STABILISED` (4: the root found was unstable, or none was, and
      the energy descent reached a stable equilibrium; `ShootingSolver(stability="ensure")`).
    - `valid` (S,) bool: the element's joints and loads pass `ctr.solve`'s checks; invalid elements
      are not solved (NaN outputs, `converged` False) instead of stopping the whole sweep.
    - `seconds`: wall time of the whole sweep (s), compilation included.
    """

    equilibrium: Equilibrium
    start: np.ndarray
    valid: np.ndarray
    seconds: float = eqx.field(static=True)

    @property
    def converged(self):
        return self.equilibrium.converged

    @property
    def stable(self):
        """(S,) bool: converged and stable (conjugate-point test); False where not established."""
        return self.equilibrium.stable

    @property
    def margin(self):
        """(S,) the conjugate-point margin (positive: stable; NaN where not established)."""
        return self.equilibrium.margin

    @property
    def shape(self) -> tuple[int, ...]:
        return tuple(self.start.shape)

    def to_xarray(self, dims=None, coords=None) -> xr.Dataset:
        """The sweep as an `xarray.Dataset` in the library's one layout (the `Equilibrium` variables
        plus `start` and `valid`; units as attributes; `.to_netcdf(path)` or `.to_zarr(path)` saves
        it). `dims`: names of the batch dimensions (default `batch_0`, ...); `coords`: their values."""
        data = equilibrium_dataset(self.equilibrium, dims, coords, {"seconds": self.seconds})
        batch = list(data["converged"].dims)
        data["start"] = (batch, np.asarray(self.start), {"description": START_DESCRIPTION})
        data["valid"] = (batch, np.asarray(self.valid), {"description": "joints and loads pass ctr.solve's checks"})
        return data


# The batched programs below solve with checked=True (no run-time checks): `sweep` has computed each
# element's validity (`_valid_batch`) and put a valid stand-in in place of every invalid element.
@eqx.filter_jit
def _solve_batch(robot, joints, loads, solver, samples):
    """vmap of the solve over a chunk, not stabilised (a later pass does that for the elements that need
    it); module-level so that repeated sweeps reuse the compilation."""
    solver = solver.for_batches()
    return jax.vmap(lambda j, lo: search_from_guess(robot, j, lo, solver, None, samples, stabilise=False,
                                                    checked=True))(joints, loads)


@eqx.filter_jit
def _descent_batch(robot, joints, loads, solver, unknowns, converged):
    """vmap over a chunk: the energy descent from each root `unknowns` (N m; from the torsionally rigid
    shape where not `converged`), the start (N m) of the search that polishes its minimum."""
    solver = solver.for_batches()
    return jax.vmap(lambda j, lo, u, c: descent_start(robot, j, lo, solver, u, c))(joints, loads, unknowns, converged)


@eqx.filter_jit
def _solve_slots(robot, joints, loads, solver, samples, guess, jacobian, step_cap, load_fraction):
    """One call of a search in refilling slots (`_search_in_slots`): every slot iterates at most
    `step_cap` (per slot) more times from `guess` (N m; NaN: the default guess) and, for Broyden,
    `jacobian` (NaN: the exact one), under its loads times `load_fraction`.
    **Returns:** the equilibria and the final Jacobian approximations (empty for Newton)."""
    broyden = solver.broyden
    solver = solver.for_batches()

    def one(j, lo, g, jac, cap, fraction):
        eq, final = search_and_jacobian(robot, j, lo, solver, g, samples, jacobian=jac if broyden else None,
                                        step_cap=cap, load_fraction=fraction, checked=True)
        return eq, (final if broyden else jac)

    return jax.vmap(one)(joints, loads, guess, jacobian, step_cap, load_fraction)


@eqx.filter_jit
def _margin_batch(robot, joints, loads, solver, unknowns, converged):
    """vmap over a chunk: the conjugate-point margin of each root `unknowns` (N m; NaN where not
    `converged`) and the starts (N m) of the searches near it (`margin_and_starts`: one program for
    every test of a sweep and the starts of its unstable roots)."""
    solver = solver.for_batches()
    return jax.vmap(lambda j, lo, u, c: margin_and_starts(u, c, robot, j, lo, solver))(joints, loads, unknowns,
                                                                                       converged)


@eqx.filter_jit
def _energy_batch(robot, joints, loads, solver, unknowns):
    """vmap over a chunk: the potential energy (J) at each root `unknowns` (N m)."""
    solver = solver.for_batches()
    return jax.vmap(lambda j, lo, u: energy_at_root(robot, j, lo, solver, u))(joints, loads, unknowns)


def _slot_widths(chunk: int, num_devices: int) -> tuple[int, int]:
    """The widths of a sweep's vmapped calls: `chunk`, and a narrow one, a sixteenth of it, for the
    last searches of a pass and the small passes (retries, stabilisation), so that a call over a few
    elements does not cost a whole chunk's (a vmapped loop runs every slot); chunks under 256 have
    only their own width."""
    return chunk, (multiple_of(chunk // 16, num_devices) if chunk >= 256 else chunk)


def _width_for(count: int, widths: tuple[int, int]) -> int:
    """The width for a pass of `count` elements: the narrow one up to a quarter of a chunk (several
    narrow calls cost about as much as one wide call over as many elements)."""
    wide, narrow = widths
    return wide if count > max(narrow, wide // 4) else narrow


def _batched(fn, inputs, count, widths, sharding):
    """`chunked` at the width (`_slot_widths`) that suits `count` elements."""
    return chunked(fn, inputs, count, _width_for(count, widths), sharding, lambda n: None)


def _test_stability(robot, eq, joints, loads, solver, widths, sharding, which=None):
    """`eq` (found with the stability test off) with the stability verdict of every root (or of the
    elements `which`), each root tested once (a search in refilling slots that tested inside would
    test every slot after every call)."""
    which = np.arange(joints.translation.shape[0]) if which is None else which
    converged = np.asarray(eq.converged)
    stable_all, margin_all = np.array(eq.stable), np.array(eq.margin)
    stable_all[which], margin_all[which] = False, np.nan  # the verdict where no root was found
    which = which[converged[which]]
    if which.size:
        margin = _batched(lambda j, lo, u, c: _margin_batch(robot, j, lo, solver, u, c)[0],
                          (*take_elements((joints, loads), which), np.asarray(eq.shooting_unknowns)[which],
                           converged[which]), which.size, widths, sharding)
        stable_all[which], margin_all[which] = is_stable(converged[which], margin, xp=np), margin
    return eqx.tree_at(lambda e: (e.stable, e.margin), eq, (stable_all, margin_all))


@eqx.filter_jit
def _valid_batch(robot, joints, loads):
    """Per element: do the joint and load values pass `ctr.solve`'s checks?"""
    return jax.vmap(lambda j, lo: jnp.all(configuration_flags(robot, j, lo)))(joints, loads)


def sweep(
    robot: Robot,
    joints: Joints,
    loads: Loads | None = None,
    *,
    solver: ShootingSolver = ShootingSolver(),
    chunk_size: int | None = None,
    progress: bool = False,
    devices: Sequence[jax.Device] | Mesh | None = None,
    continuation_axis: int | None = None,
    retry_with_load_steps: int = 4,
    retry_from_zero_guess: bool = True,
    samples: Literal["backbone", "tip"] = "tip",
    steps_per_call: int | None = None,
) -> Sweep:
    """Equilibria for every element of the broadcast batch of `joints` and `loads`.

    **Arguments:**
    - `joints`: arrays of shape S_j + (N,); `loads`: fields of shape S_l + (event shape); the batch
      shapes broadcast to S.
    - `chunk_size`: equilibria solved side by side per compiled call (default 1024 on CPU, where
      larger chunks run slower, and 65536 on accelerators); bounds memory. A smaller batch B
      runs as one call of B rounded up to a power of two (at least 8, padded): batches of nearby
      sizes share one compilation. With continuation it counts lines (each line runs sequentially
      inside the call).
    - `progress`: show a progress bar with equilibria/s (rich; off by default, as everywhere).
    - `devices`: a sequence of devices or a `jax.sharding.Mesh`: each chunk is sharded over them
      along the batch axis (with continuation: along the lines). None: the default device, or, in a
      job of several processes (every process called `jax.distributed.initialize()` and calls `sweep`
      with the same arguments), the devices of all processes: each process solves the shards of its
      own devices, and every process returns the whole result; only process 0 shows progress.
    - `continuation_axis`: an axis of S along which each solve starts from its neighbour's solution
      (the first element of each line starts cold).
    - `retry_with_load_steps`: elements that did not converge are solved again with this many load
      ramping stages (0 disables the retry).
    - `retry_from_zero_guess`: elements that still did not converge are solved again from the zero
      guess (no base moments). For soft tubes with long transmissions, where the default (torsionally
      rigid) guess can be far from the equilibrium, this finds one for many of them
      (`experiments/stability_cost.py` counts them); where several equilibria exist it may be another one than a
      continuation would follow.
    - `samples`: "tip" (default; light) or "backbone".
    - `steps_per_call`: cold sweeps run at most this many Newton (Broyden) iterations per compiled
      call; an element that needs more keeps its slot and continues from its iterate in the next
      call while the finished slots take new elements (default 8 for Newton, 12 for Broyden, as
      `solver.cold_root_finder` says). A
      vmapped loop runs as long as its slowest element, so this keeps a few hard elements from
      holding up the whole chunk; the iterates, hence the results, are those of single solves (to
      round-off: the unknowns pass through N m between calls).

    **Returns:** a `Sweep`.
    """
    start_time = time.perf_counter()
    loads = Loads() if loads is None else loads
    batch_shape = batch_shape_of(joints, loads)
    total = math.prod(batch_shape)
    if total == 0:
        raise ValueError("sweep: the batch is empty")
    flat_joints = flatten_joints(joints, batch_shape)
    flat_loads = flatten_loads(loads, batch_shape)
    valid = np.asarray(_valid_batch(robot, flat_joints, flat_loads))
    if not valid.any():
        raise NoValidElementError("sweep: no element of the batch passes ctr.solve's checks (call ctr.solve on "
                                  "one element for the reason)")
    if not valid.all():  # solve a valid stand-in in their place, then blank them out
        stand_in = np.where(valid, np.arange(total), np.flatnonzero(valid)[0])
        flat_joints, flat_loads = take_elements((flat_joints, flat_loads), stand_in)
    sharding, num_devices = batch_sharding(devices)
    chunk = multiple_of(batch_size(total, chunk_size or default_chunk_size(devices)), num_devices)

    # everything but the continuation lines searches as from the default guess (the retries' fixed
    # starts and the stabilising polish included): with `cold_root_finder`, so that these elements do not
    # depend on `solver.root_finder`
    cold = solver.for_cold_search()

    # every search runs with the test off (the same programs as an unchecked sweep, shared by the cold
    # search, the retries and the searches near unstable roots); every root is then tested once. Both
    # with settings that ensure and check settings share (`for_search`)
    tested = cold.for_search()
    search = dataclasses.replace(tested, stability="off")
    widths = _slot_widths(chunk, num_devices)
    per_call = steps_per_call or _STEPS_PER_CALL[type(cold.root_finder)]

    def searches(tasks, advance=lambda n: None, one_stage=False, steps_per_call=per_call):
        # `one_stage`: without the load ramping of `solver.load_steps` (stages the caller runs itself).
        # Only the cold pass, whose searches differ most in length, stops them after `per_call`
        # iterations; the other passes run each search whole. Either way fixed per pass, so that an
        # element's iterations do not depend on the batch it is in
        settings = dataclasses.replace(search, load_steps=1) if one_stage else search
        return _search_in_slots(robot, settings, samples, flat_joints, flat_loads, tasks, widths, sharding,
                                steps_per_call, advance)

    bar, task = progress_bar(progress and jax.process_index() == 0, total)  # one bar per job
    with bar:
        if continuation_axis is None:
            if per_call >= solver.max_steps:
                eq = chunked(lambda j, lo: _solve_batch(robot, j, lo, search, samples), (flat_joints, flat_loads),
                             total, chunk, sharding, lambda n: bar.advance(task, n))
            else:
                eq = searches(_SearchTasks.of(np.arange(total), robot, flat_joints.translation.dtype, cold.max_steps),
                              lambda n: bar.advance(task, n))
            start = np.full(total, COLD)
            untested = np.ones(total, bool)
        else:
            eq, start = _continuation(robot, solver, samples, flat_joints, flat_loads, batch_shape,
                                      continuation_axis, chunk, sharding, num_devices,
                                      lambda n: bar.advance(task, n))
            untested = np.zeros(total, bool)  # the lines test their roots
        if retry_with_load_steps > 1:
            eq, start, untested = _retry_ramped(eq, start, untested, searches, robot, flat_joints, cold,
                                                retry_with_load_steps)
        if retry_from_zero_guess:
            eq, start, untested = _retry_zero_guess(eq, start, untested, searches, robot, flat_joints, cold)
        if cold.stability != "off":
            eq = _test_stability(robot, eq, flat_joints, flat_loads, tested, widths, sharding, np.flatnonzero(untested))
        if solver.stability == "ensure":
            eq, start = _stabilise(robot, eq, start, flat_joints, flat_loads, cold, tested, searches, widths, chunk,
                                   sharding)
    if not valid.all():
        eq = blank_invalid(eq, ~valid)
    eq = jax.tree_util.tree_map(lambda x: from_host(np.asarray(x).reshape(batch_shape + x.shape[1:])), eq)
    return Sweep(equilibrium=eq, start=start.reshape(batch_shape), valid=valid.reshape(batch_shape),
                 seconds=time.perf_counter() - start_time)


class NoValidElementError(ValueError):
    """`sweep` of a batch none of whose elements passes `ctr.solve`'s checks."""


def blank_sweep(robot: Robot, joints: Joints, loads: Loads, solver: ShootingSolver, samples: str) -> Sweep:
    """What `sweep` would report for a batch none of whose elements passes the checks, had it solved
    it: every element invalid (NaN outputs, flags False, counts 0, start `COLD`). Nothing is solved
    (the shapes come from tracing one solve): a block of a grid written in blocks can lie wholly
    outside the valid joints while the grid does not."""
    batch_shape = batch_shape_of(joints, loads)
    one = take_elements((flatten_joints(joints, batch_shape), flatten_loads(loads, batch_shape)), np.zeros(1, int))
    shapes = eqx.filter_eval_shape(_solve_batch, robot, *one, solver.for_cold_search(), samples)
    total = math.prod(batch_shape)
    eq = jax.tree_util.tree_map(lambda x: np.zeros((total,) + x.shape[1:], x.dtype), shapes)
    eq = jax.tree_util.tree_map(lambda x: from_host(x.reshape(batch_shape + x.shape[1:])),
                                blank_invalid(eq, np.ones(total, bool)))
    return Sweep(equilibrium=eq, start=np.full(batch_shape, COLD), valid=np.zeros(batch_shape, bool), seconds=0.0)


class _SearchTasks(NamedTuple):
    """Searches for `_search_in_slots`: of element `element` (index into the flat batch), from `guess`
    (N m; NaN: the default guess), under the loads times `load_fraction`, at most `max_steps`
    iterations."""

    element: np.ndarray  # (T,) int
    guess: np.ndarray  # (T, N + 2) N m
    load_fraction: np.ndarray  # (T,)
    max_steps: np.ndarray  # (T,) int

    @classmethod
    def of(cls, element, robot, dtype, max_steps, guess=np.nan, load_fraction=1.0):
        """Tasks with the same load fraction and iteration limit (`guess` N m, one per task or
        broadcast to every task)."""
        count = element.size
        return cls(element, np.broadcast_to(np.asarray(guess, dtype), (count, robot.num_tubes + 2)),
                   np.full(count, load_fraction, dtype), np.full(count, max_steps, np.int64))


def _search_in_slots(robot, solver, samples, joints, loads, tasks: _SearchTasks, widths, sharding, per_call,
                     advance):
    """The searches `tasks` through slots of a fixed width: each call iterates every slot at most
    `per_call` times; finished slots (converged, diverged, or out of their
    `max_steps`) take the next tasks, the others continue from their iterate (and Broyden Jacobian),
    so that the results are those of uninterrupted searches. A pass of more tasks than the narrow
    width (`_slot_widths`) runs at the wide one until what is left fits the narrow one.
    **Returns:** the equilibria, NumPy arrays with the tasks' axis in front."""
    wide, narrow = widths
    total = tasks.element.size
    num_unknowns = robot.num_tubes + 2
    dtype = joints.translation.dtype
    jacobian_shape = (num_unknowns, num_unknowns) if solver.broyden else (0, 0)
    width = _width_for(total, widths)
    slot_task = np.full(width, -1)
    guess = np.full((width, num_unknowns), np.nan, dtype)
    jacobian = np.full((width,) + jacobian_shape, np.nan, dtype)
    used = np.zeros(width, np.int64)
    results, next_task = None, 0
    while True:
        empty = np.flatnonzero(slot_task < 0)
        fresh = empty[: max(0, total - next_task)]
        slot_task[fresh] = np.arange(next_task, next_task + fresh.size)
        next_task += fresh.size
        guess[fresh], jacobian[fresh], used[fresh] = tasks.guess[slot_task[fresh]], np.nan, 0
        active = slot_task >= 0
        if not active.any():
            break
        if width > narrow and next_task == total and active.sum() <= narrow:  # the tail: narrow slots
            keep = np.flatnonzero(active)
            width = narrow
            slot_task, used = _padded(slot_task[keep], width, -1), _padded(used[keep], width, 0)
            guess, jacobian = _padded(guess[keep], width, np.nan), _padded(jacobian[keep], width, np.nan)
            active = slot_task >= 0
        task = np.maximum(slot_task, 0)
        limit = tasks.max_steps[task]
        cap = np.where(active, np.minimum(per_call, limit - used), 0).astype(np.int32)
        args = put_on((*take_elements((joints, loads), tasks.element[task]), guess, jacobian, cap,
                       tasks.load_fraction[task]), sharding)
        eq, final = jax.block_until_ready(_solve_slots(robot, args[0], args[1], solver, samples, *args[2:]))
        eq, final = jax.tree_util.tree_map(to_host, (eq, final))
        if results is None:
            results = jax.tree_util.tree_map(lambda x: np.empty((total,) + x.shape[1:], x.dtype), eq)
        steps = eq.num_newton_steps
        used = used + steps
        # out of this call's steps without a verdict: continue next call, if any steps are left
        going_on = active & ~eq.converged & (steps >= cap) & (used < limit)
        done = active & ~going_on
        eq = eqx.tree_at(lambda e: e.num_newton_steps, eq, used.astype(steps.dtype))
        for out, value in zip(jax.tree_util.tree_leaves(results), jax.tree_util.tree_leaves(eq)):
            out[slot_task[done]] = value[done]
        guess[going_on], jacobian[going_on] = eq.shooting_unknowns[going_on], final[going_on]
        slot_task[done] = -1
        advance(int(done.sum()))
    return results


def _padded(values, width, fill):
    out = np.full((width,) + values.shape[1:], fill, values.dtype)
    out[: values.shape[0]] = values
    return out


@eqx.filter_jit
def _follow_lines(robot, joints, loads, solver, samples):
    """Solve lines of equilibria (arrays (length, lines, ...)), each element started from a linear
    extrapolation of its two predecessors; module-level so that repeated sweeps reuse the compilation.

    With Broyden's `solver.root_finder` each solve also starts from the Jacobian approximation its
    predecessor ended with (the last converged one's after a failure), so that along a line no exact
    Jacobian is formed after the first element (a cold search with `solver.cold_root_finder`, which hands
    on its final Jacobian, exact after a Newton search): a warm solve costs a few integrations."""
    broyden = solver.broyden
    solver = solver.for_batches()

    def solve_one(j, lo, guess=None, jacobian=None):
        # stabilised in the line, so that the next element continues from the stable branch
        eq, final = search_and_jacobian(robot, j, lo, solver, guess, samples,
                                        stabilise=solver.stability == "ensure", jacobian=jacobian, checked=True)
        return eq, (final if broyden else jnp.zeros((0, 0), eq.shooting_unknowns.dtype))

    def step(carry, inputs):
        # predictor: secant through the two previous solutions, else the previous one; a non-finite
        # guess means the default one (at the line's start, and where the neighbour did not converge)
        previous, previous_ok, before, before_ok, jacobian = carry
        j, lo = inputs
        guess = jnp.where(before_ok, 2 * previous - before, previous)
        guess = jnp.where(previous_ok, guess, jnp.nan)
        eq, final = solve_one(j, lo, guess=guess, jacobian=jacobian if broyden else None)
        if broyden:
            final = jnp.where(eq.converged & jnp.all(jnp.isfinite(final)), final, jacobian)
        return (eq.shooting_unknowns, eq.converged, previous, previous_ok, final), eq

    def line_solve(line_joints, line_loads):
        if broyden:
            # the first element forms the exact Jacobian that the rest of the line updates
            first, first_jacobian = solve_one(take_elements(line_joints, 0), take_elements(line_loads, 0))
            no_root = jnp.full_like(first.shooting_unknowns, jnp.nan)
            carry = (first.shooting_unknowns, first.converged, no_root, jnp.array(False), first_jacobian)
            _, tail = jax.lax.scan(step, carry, take_elements((line_joints, line_loads), slice(1, None)))
            return jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a[None], b]), first, tail)
        # Newton: every element, the first included, is one pass of the scan (the stabilised solve is
        # compiled once; the first element's NaN guess is the default guess)
        no_root = jnp.full(robot.num_tubes + 2, jnp.nan, jnp.result_type(robot.lengths, line_joints.translation))
        carry = (no_root, jnp.array(False), no_root, jnp.array(False), jnp.zeros((0, 0), no_root.dtype))
        return jax.lax.scan(step, carry, (line_joints, line_loads))[1]

    return jax.vmap(line_solve, in_axes=(1, 1), out_axes=1)(joints, loads)


def _continuation(robot, solver, samples, joints, loads, batch_shape, axis, chunk, sharding, num_devices,
                  advance):
    """Solve along `axis` of the batch, each element warm-started from its predecessors."""
    axis = axis % len(batch_shape)
    length = batch_shape[axis]
    order = np.moveaxis(np.arange(math.prod(batch_shape)).reshape(batch_shape), axis, 0).reshape(length, -1)

    def follow(line_order, line_solver, progress):
        # lines solved side by side: the width of the vmap, bounds the memory; sharded over the lines
        per_chunk = multiple_of(batch_size(line_order.shape[1], chunk), num_devices)
        pieces = []
        for begin in range(0, line_order.shape[1], per_chunk):
            index = np.minimum(np.arange(begin, begin + per_chunk), line_order.shape[1] - 1)
            line_joints, line_loads = take_elements((joints, loads), line_order[:, index])
            if sharding is not None:  # arrays (length, lines, ...): shard the lines
                line_sharding = NamedSharding(sharding.mesh, PartitionSpec(None, *sharding.spec))
                line_joints, line_loads = put_on((line_joints, line_loads), line_sharding)
            out = jax.block_until_ready(_follow_lines(robot, line_joints, line_loads, line_solver, samples))
            count = min(per_chunk, line_order.shape[1] - begin)
            pieces.append(jax.tree_util.tree_map(lambda x: to_host(x)[:, :count], out))
            progress(count * length)
        return jax.tree_util.tree_map(lambda *xs: np.concatenate(xs, axis=1), *pieces)

    if solver.stability != "ensure":
        stacked = follow(order, solver, advance)
    else:
        # every line first with the test only; the lines with an element that is not stable (and loads
        # that allow the energy descent) again with the descent in the line, so that they continue from
        # the stable branch. Identical results to stabilising every line (the descent changes nothing
        # on a line whose roots are all stable), but the descent, which slows a vmapped line several
        # times even where it never runs, runs only on the lines that need it.
        stacked = follow(order, dataclasses.replace(solver, stability="check"), advance)
        descent_possible = _energy_possible(loads)[order]
        redo = np.flatnonzero(np.any(~np.asarray(stacked.stable) & descent_possible, axis=0))
        if redo.size:
            again = follow(order[:, redo], solver, lambda n: None)
            stacked = jax.tree_util.tree_map(lambda a, b: _set_lines(a, redo, b), stacked, again)
    flat = np.empty(order.size, dtype=np.int64)
    flat[order.reshape(-1)] = np.arange(order.size)
    eq = jax.tree_util.tree_map(lambda x: x.reshape((order.size,) + x.shape[2:])[flat], stacked)
    start = np.full(order.size, COLD)
    previous_converged = np.asarray(eq.converged)[order[:-1]]
    start[order[1:]] = np.where(previous_converged, NEIGHBOUR, COLD)
    start[np.asarray(eq.stabilised).reshape(-1)] = STABILISED
    return eq, start


def _set_lines(lines, index, new):
    lines = np.array(lines)
    lines[:, index] = new
    return lines


def _merge(eq, start, elements, again, improved, code, untested=None):
    """`eq` with the equilibria `again` of `elements` where `improved`, marked `code` in `start` (and, if
    given, in `untested`: their stability is still to be tested; then returned as a third value)."""
    chosen = elements[improved]

    def merge(old, new):
        old = np.array(old)
        old[chosen] = np.asarray(new)[improved]
        return old

    eq = jax.tree_util.tree_map(merge, eq, again)
    start = start.copy()
    start[chosen] = code
    if untested is None:
        return eq, start
    untested = untested.copy()
    untested[chosen] = True
    return eq, start, untested


def _retry_ramped(eq, start, untested, searches, robot, joints, solver, load_steps):
    """The elements that did not converge, searched again from the default guess with load ramping: at
    loads k / K of the full ones, k = 1..K, each stage from the last iterate of the one before (as
    `ShootingSolver.load_steps` does inside one search); kept where the last stage converged."""
    failed = np.flatnonzero(~np.asarray(eq.converged))
    if failed.size == 0:
        return eq, start, untested
    guess = np.nan
    for stage in range(1, load_steps + 1):
        fraction = np.asarray(stage, joints.translation.dtype) / load_steps
        again = searches(_SearchTasks.of(failed, robot, joints.translation.dtype, solver.max_steps, guess, fraction),
                         one_stage=True, steps_per_call=solver.max_steps)
        guess = again.shooting_unknowns
    return _merge(eq, start, failed, again, np.asarray(again.converged), RAMPED, untested)


def _retry_zero_guess(eq, start, untested, searches, robot, joints, solver):
    """The elements that still did not converge, searched again from the zero guess (no base moments)."""
    failed = np.flatnonzero(~np.asarray(eq.converged))
    if failed.size == 0:
        return eq, start, untested
    again = searches(_SearchTasks.of(failed, robot, joints.translation.dtype, solver.max_steps, 0.0),
                     steps_per_call=solver.max_steps)
    return _merge(eq, start, failed, again, np.asarray(again.converged), ZERO_GUESS, untested)


def _energy_possible(loads) -> np.ndarray:
    """Per element of the flat batch: the loads have a potential energy (no tip or distributed moment)."""
    return (np.all(np.asarray(loads.tip_moment) == 0, axis=-1)
            & np.all(np.asarray(loads.distributed_moment) == 0, axis=-1))


def _stabilise(robot, eq, start, joints, loads, solver, tested, searches, widths, chunk, sharding):
    """The elements whose root is unstable or was not found (loads with an energy), replaced by a stable
    equilibrium as `ctr.solve` does (`_descend_to_stable`), each stage a pass of its own over the
    elements that need it: the searches near each unstable root (in the slots of the other searches:
    the stable root of lowest energy they find), then the energy descent where they found none."""
    energy = _energy_possible(loads)
    unstable = np.flatnonzero(~np.asarray(eq.stable) & np.asarray(eq.converged) & energy)
    if unstable.size:
        eq, start = _stable_roots_nearby(robot, eq, start, joints, loads, tested, searches, widths, sharding,
                                         unstable)
    failed = np.flatnonzero(~np.asarray(eq.stable) & energy)
    if failed.size:
        eq, start = _descend(robot, eq, start, joints, loads, solver, tested, searches, widths, chunk, sharding,
                             failed)
    return eq, start


def _descend(robot, eq, start, joints, loads, solver, tested, searches, widths, chunk, sharding, failed):
    """`_descend_to_stable`'s second stage for the elements `failed`: the energy descent from each root
    (from the torsionally rigid shape where none was found), its minimum polished by a search (in the
    slots) and tested; kept where stable, or converged where the element was not."""
    converged = np.asarray(eq.converged)[failed]
    roots = np.where(converged[:, None], np.asarray(eq.shooting_unknowns)[failed], 0.0)
    # a small pass: the descent's cost grows with the width (a dense Hessian per slot)
    size = multiple_of(batch_size(failed.size, chunk), 1 if sharding is None else sharding.mesh.devices.size)
    guess = chunked(lambda j, lo, u, c: _descent_batch(robot, j, lo, solver, u, c),
                    (*take_elements((joints, loads), failed), roots, converged), failed.size, size, sharding,
                    lambda n: None)
    dtype = joints.translation.dtype
    polished = searches(_SearchTasks.of(failed, robot, dtype, solver.max_steps, guess), steps_per_call=solver.max_steps)
    polished = _test_stability(robot, polished, take_elements(joints, failed), take_elements(loads, failed),
                               tested, widths, sharding)
    improved = np.asarray(polished.stable) | (np.asarray(polished.converged) & ~converged)
    eq, start = _merge(eq, start, failed, _stabilised(polished, eq, failed), improved, STABILISED)
    return eq, start


def _stable_roots_nearby(robot, eq, start, joints, loads, tested, searches, widths, sharding, unstable):
    """`_descend_to_stable`'s first stage for the unstable roots `unstable` (element indices): searches
    (at most `NEARBY_MAX_STEPS` iterations) from starts around each root, tested and, where several
    are stable, the one of lowest potential energy kept."""
    dtype = joints.translation.dtype
    roots = np.asarray(eq.shooting_unknowns)[unstable]
    # the test program again, for the starts of the unstable roots only: the sweep's test keeps no
    # (4 + 4 N, N + 2) starts per element
    starts = _batched(lambda j, lo, u, c: _margin_batch(robot, j, lo, tested, u, c)[1],
                      (*take_elements((joints, loads), unstable), roots, np.ones(unstable.size, bool)), unstable.size,
                      widths, sharding)
    per_root = starts.shape[1]
    element = np.repeat(unstable, per_root)
    max_steps = min(tested.max_steps, NEARBY_MAX_STEPS)
    tasks = _SearchTasks.of(element, robot, dtype, max_steps, starts.reshape(-1, starts.shape[-1]))
    found = searches(tasks, one_stage=True, steps_per_call=max_steps)
    candidates = take_elements((joints, loads), element)
    found = _test_stability(robot, found, *candidates, tested, widths, sharding)
    stable = np.asarray(found.stable)
    energy = np.full(element.size, np.inf, dtype)  # only the stable candidates compete
    which = np.flatnonzero(stable)
    if which.size:
        energy[which] = _batched(lambda j, lo, u: _energy_batch(robot, j, lo, tested, u),
                                 (*take_elements(candidates, which), np.asarray(found.shooting_unknowns)[which]),
                                 which.size, widths, sharding)
    score = np.where(np.isfinite(energy), energy, np.inf).reshape(-1, per_root)
    best = np.arange(unstable.size) * per_root + np.argmin(score, axis=1)
    chosen = _stabilised(jax.tree_util.tree_map(lambda x: np.asarray(x)[best], found), eq, unstable)
    eq, start = _merge(eq, start, unstable, chosen, stable[best], STABILISED)
    return eq, start


def _stabilised(found, eq, elements):
    """`found`, equilibria of `elements` reached from their roots in `eq`, marked stabilised and with the
    iterations of the search that found those roots added (as `ctr.solve` counts them)."""
    steps = np.asarray(eq.num_newton_steps)[elements] + np.asarray(found.num_newton_steps)
    return eqx.tree_at(lambda e: (e.stabilised, e.num_newton_steps), found,
                       (np.ones(elements.size, bool), steps.astype(np.asarray(found.num_newton_steps).dtype)))
