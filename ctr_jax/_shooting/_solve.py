"""The shooting solve: Newton or Broyden (optimistix) on the base moments so that the tip conditions
hold, a stability verdict on every root, and a stable equilibrium in place of an unstable root.

The problem (unknowns, residual) is defined in `_rod/_problem.py`. A solve has three stages:
1. search: a root finder (`ctr.Newton()` or `ctr.Broyden()`, `_root_finders.py`) from the guess, optionally after
   load ramping;
2. physics: the conjugate-point test (`_conjugate_point.py`) on the root; with `stability="ensure"` an
   unstable root is replaced by the stable root of lowest energy that searches from starts around it
   find (along its unstable mode, tubes wound), and where they find none (or the search failed) by
   descending the potential energy (`_energy/_minimise.py`) and polishing the minimum with the root finder;
3. derivatives: `attach_implicit_derivative` (`_root_finders.py`) gives the root the implicit function
   theorem's derivative at the root, however it was found.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import optimistix as optx

from .._configuration import (
    apply_checks,
    check_shapes,
    configuration_checks,
)
from .._diagnostics import diagnose
from .._energy._minimise import minimise_energy, project_onto_grid
from .._energy._potential import energy_of_samples, moments_are_zero
from .._equilibrium import Equilibrium
from .._joints import Joints
from .._loads import Loads
from .._robot import Robot
from .._rod._problem import (
    ShootingProblem,
    equilibrium_from_states,
    integrate_backbone,
    is_stable,
    residual_is_small,
    rigid_guess,
    scale_loads,
    shooting_problem,
    shooting_residual,
    tip_residual,
    wound_unknowns,
)
from .._segments import num_breakpoints
from .._validation import error_if, is_concrete
from ._conjugate_point import (
    conjugate_point_test,
    jacobi_fields,
    jacobi_fields_and_residual,
    margin_of_jacobi_fields,
    unstable_mode,
)
from ._root_finders import attach_implicit_derivative
from ._settings import ShootingSolver

# `converged` also requires the returned boundary residual (scaled) below this multiple of atol.
_RESIDUAL_FACTOR = 100.0
# the energy descent of the stabilisation stops at this Newton step on its dimensionless unknowns
_DESCENT_TOLERANCE = {jnp.dtype("float64"): 1e-8, jnp.dtype("float32"): 1e-4}
# and after this many minimiser steps. Under jax.vmap a batch of descents runs as long as its slowest
# element, so the limit is what a descent that does not converge costs the whole batch (converged
# descents take far fewer on the benchmark's 3-tube workload and on comet_nylon at random joints).
_DESCENT_MAX_STEPS = 30
# the searches from an unstable root start this far along its unstable mode, in units of 1 + |unknowns|
# (max norm, scaled unknowns), both signs
_MODE_STEPS = (0.1, 0.3)
# and stop after this many iterations: most that converge take 9-15 (Broyden), and under jax.vmap the
# searches that do not converge set the time of all
NEARBY_MAX_STEPS = 16
# how an unstable root is replaced, in this order (`_descend_to_stable`)
STABILISING_STAGES = ("nearby", "descent")


def _ramp_loads(problem: ShootingProblem, solver: ShootingSolver, newton, unknowns0):
    """Warm start for the full loads: solve at loads k / K of the full ones, k = 1..K-1, in turn."""
    fractions = jnp.arange(1, solver.load_steps, dtype=unknowns0.dtype) / solver.load_steps

    def stage(unknowns, fraction):
        solution = optx.root_find(shooting_residual, newton, unknowns,
                                  args=(scale_loads(problem, fraction), solver.integrator),
                                  max_steps=solver.max_steps, throw=False)
        return solution.value, None

    return jax.lax.scan(stage, unknowns0, fractions)[0]


class _Root(eqx.Module):
    """A root (or the last iterate) of the scaled shooting residual and what is known about it."""

    unknowns: jax.Array
    converged: jax.Array
    result: optx.RESULTS
    num_steps: jax.Array
    margin: jax.Array
    stabilised: jax.Array

    @property
    def stable(self) -> jax.Array:
        return is_stable(self.converged, self.margin)


def _tested_root(unknowns, result, num_steps, problem, solver, *, stabilised) -> _Root:
    """The `_Root` at `unknowns` (the search's `result` and `num_steps`): converged (a successful
    search whose boundary residual is small) and, unless stability is off, the conjugate-point
    test's margin (NaN where not converged). The test's integration gives the residual too; with
    stability off no integration is done here: `converged` is the search's success, and the output
    integration adds the residual check (`_equilibrium_at_root`'s `residual_limit`)."""
    converged = result == optx.RESULTS.successful
    if solver.stability == "off":  # the residual is checked on the output integration (`_equilibrium_at_root`)
        margin = jnp.full((), jnp.nan, unknowns.dtype)
    else:
        _, margin, residual = conjugate_point_test(unknowns, problem, solver.integrator)
        converged = converged & residual_is_small(residual, boundary_residual_limit(solver, residual.dtype))
    return _Root(unknowns=unknowns, converged=converged, result=result, num_steps=num_steps,
                 margin=jnp.where(converged, margin, jnp.nan), stabilised=jnp.array(stabilised))


def boundary_residual_limit(solver: ShootingSolver, dtype) -> float:
    """The largest scaled boundary residual of a converged root: `_RESIDUAL_FACTOR` atol."""
    return _RESIDUAL_FACTOR * solver.tolerances(dtype)[1]


def _search(problem, solver, unknowns0, options):
    """Root finding from `unknowns0` (no derivatives: `problem` carries none here)."""
    finder = solver.optimistix_root_finder(unknowns0.dtype)
    if solver.load_steps > 1:
        unknowns0 = _ramp_loads(problem, solver, finder, unknowns0)
    solution = optx.root_find(shooting_residual, finder, unknowns0, args=(problem, solver.integrator),
                              max_steps=solver.max_steps, throw=False, options=options)
    return solution


def _backbone_at(problem, solver, root: _Root) -> Equilibrium:
    """The conformation at `root`'s unknowns, sampled along the backbone (no derivatives, no residual)."""
    states = integrate_backbone(root.unknowns, problem, solver.integrator)
    return equilibrium_from_states(
        states, problem, root.unknowns, jnp.zeros_like(root.unknowns), converged=root.converged,
        result=root.result, num_steps=root.num_steps, stable=root.stable, margin=root.margin,
        stabilised=root.stabilised, samples="backbone")


def _energy_at(robot, joints, loads, problem, solver, root: _Root):
    """The potential energy (J) of the conformation at `root`'s unknowns (loads without moments)."""
    return energy_of_samples(robot, joints, loads, _backbone_at(problem, solver, root))


def _nearby_starts(robot, joints, problem, solver, unknowns):
    """Scaled starts (4 + 4 N, N + 2) around the unstable root `unknowns` (scaled): displaced along its
    unstable mode (`unstable_mode`) by +-`_MODE_STEPS` times (1 + |unknowns|) (max norm), and with one
    tube wound by +-90 and +-180 deg more over its length (base torque +-GJ_i angle / l_i: neighbouring
    branches of a soft robot's twist differ mainly there)."""
    moments, angles = jacobi_fields(unknowns, problem, solver.integrator)
    return _starts_from_fields(robot, joints, problem, unknowns, moments, angles)


def _starts_from_fields(robot, joints, problem, unknowns, moments, angles):
    """`_nearby_starts` from the root's Jacobi fields (`jacobi_fields`)."""
    mode = unstable_mode(moments, angles)
    size = jnp.asarray(_MODE_STEPS, unknowns.dtype)[:, None] * (1.0 + jnp.max(jnp.abs(unknowns)))
    return jnp.concatenate([unknowns + size * mode, unknowns - size * mode,
                            wound_unknowns(unknowns, robot, joints, problem)])


def margin_and_starts(shooting_unknowns, converged, robot, joints, loads, solver: ShootingSolver):
    """`stability_margin` of the root `shooting_unknowns` (N m), and, from the same Jacobi fields, the
    starts (4 + 4 N, N + 2), N m, of the searches for a stable root near it that `solve` runs if it is
    unstable (`_nearby_starts`; meaningless where it is stable). `ctr.sweep` tests every root with this
    (the starts cost little beside the test) and runs the searches in its refilling slots, at most
    `NEARBY_MAX_STEPS` iterations each, keeping the stable root of lowest `energy_at_root` as `solve`
    does."""
    problem = jax.lax.stop_gradient(shooting_problem(robot, joints, loads, solver.num_steps))
    unknowns = shooting_unknowns / problem.moment_scale
    (moments, angles), _ = jacobi_fields_and_residual(unknowns, problem, solver.integrator)
    margin = margin_of_jacobi_fields(moments, angles)[1]
    starts = _starts_from_fields(robot, joints, problem, unknowns, moments, angles)
    return jnp.where(converged, margin, jnp.nan), starts * problem.moment_scale


def energy_at_root(robot, joints, loads, solver, shooting_unknowns) -> jax.Array:
    """The potential energy (J) of the conformation at `shooting_unknowns` (N m; loads without moments),
    as `solve` compares the stable roots found near an unstable one."""
    problem = jax.lax.stop_gradient(shooting_problem(robot, joints, loads, solver.num_steps))
    unknowns = shooting_unknowns / problem.moment_scale
    root = _Root(unknowns=unknowns, converged=jnp.array(True), result=optx.RESULTS.successful,
                 num_steps=jnp.array(0), margin=jnp.full((), jnp.nan, unknowns.dtype), stabilised=jnp.array(False))
    return _energy_at(robot, joints, loads, problem, solver, root)


def _stable_root_nearby(robot, joints, loads, problem, solver, root: _Root) -> _Root:
    """Searches (at most `NEARBY_MAX_STEPS` iterations each) from the starts around the unstable root
    `root` (`_nearby_starts`); of the stable roots found, the one of lowest potential energy (not stable
    where none is; the searches' iterations are added to `root`'s)."""
    nearby = dataclasses.replace(solver, max_steps=min(solver.max_steps, NEARBY_MAX_STEPS),
                                 load_steps=1)

    def search_from(start):
        found = _search(problem, nearby, start, None)
        candidate = _tested_root(found.value, found.result, root.num_steps + found.stats["num_steps"], problem,
                                 solver, stabilised=True)
        return candidate, _energy_at(robot, joints, loads, problem, solver, candidate)

    candidates, energy = jax.vmap(search_from)(_nearby_starts(robot, joints, problem, solver, root.unknowns))
    best = jnp.argmin(jnp.where(candidates.stable & jnp.isfinite(energy), energy, jnp.inf))
    return jax.tree_util.tree_map(lambda x: x[best], candidates)


def _descent_guess(robot, joints, loads, problem, solver, root: _Root) -> jax.Array:
    """The scaled shooting unknowns of the local minimum of the energy that the descent reaches from
    `root` (from the torsionally rigid shape where `root` did not converge); `root`'s unknowns where
    the descent gives no finite ones."""
    num_segments = num_breakpoints(robot, loads) - 1
    nodes = max(solver.descent_nodes, num_segments + 1)
    tolerance = _DESCENT_TOLERANCE.get(jnp.dtype(root.unknowns.dtype), 1e-10)
    backbone = _backbone_at(problem, solver, root)
    start = jnp.where(root.converged, project_onto_grid(robot, joints, loads, nodes, backbone), 0.0)
    start = jnp.where(jnp.all(jnp.isfinite(start)), start, 0.0)
    minimum = minimise_energy(robot, joints, loads, nodes, start, jnp.logical_not(root.converged),
                              rtol=tolerance, atol=tolerance, max_steps=_DESCENT_MAX_STEPS,
                              escape_saddles=False)
    guess = minimum.equilibrium.shooting_unknowns / problem.moment_scale
    return jnp.where(jnp.all(jnp.isfinite(guess)), guess, root.unknowns)


def _energy_descent(robot, joints, loads, problem, solver, root: _Root) -> _Root:
    """The root reached by polishing, with the root finder, the local minimum of the energy that the
    descent reaches from `root` (`_descent_guess`)."""
    guess = _descent_guess(robot, joints, loads, problem, solver, root)
    polished = _search(problem, solver, guess, None)
    return _tested_root(polished.value, polished.result, root.num_steps + polished.stats["num_steps"],
                        problem, solver, stabilised=True)


def descent_start(robot, joints, loads, solver, shooting_unknowns, converged) -> jax.Array:
    """The start (N m) of the search that polishes the energy descent's minimum from the root
    `shooting_unknowns` (N m; from the torsionally rigid shape where not `converged`), as `solve`
    runs it (`_energy_descent`); the root itself (the default guess where not `converged`) where the
    descent gives no finite minimum. `ctr.sweep` runs the polishing search in its refilling slots."""
    problem = jax.lax.stop_gradient(shooting_problem(robot, joints, loads, solver.num_steps))
    unknowns = jnp.where(converged, shooting_unknowns / problem.moment_scale,
                         _initial_unknowns(problem, None, robot.num_tubes))
    root = _Root(unknowns=unknowns, converged=jnp.asarray(converged), result=optx.RESULTS.successful,
                 num_steps=jnp.array(0), margin=jnp.full((), jnp.nan, unknowns.dtype), stabilised=jnp.array(False))
    return _descent_guess(robot, joints, loads, problem, solver, root) * problem.moment_scale


def _descend_to_stable(robot, joints, loads, problem, solver, root: _Root, stages=STABILISING_STAGES) -> _Root:
    """Replace an unstable root, or a failed search, by a stable equilibrium reached from it: first the
    searches from starts around the root (`_stable_root_nearby`: the stable root of lowest energy they
    find); where they find none, or the search had failed, the energy descent (`_energy_descent`).
    Kept only if it improves on `root` (stable; or converged where `root` was not). `stages`: a subset of
    `STABILISING_STAGES` (`ctr.sweep` runs them as passes of their own). Each stage is a
    loop of at most one pass, so that under `jax.vmap` it costs nothing unless some element of the
    batch needs it (a `lax.cond` would run it for every element).

    Not merged with the first search into one loop of two passes (which would compile the search and
    the test once): with the descent nested in that loop, a vmapped solve whose elements need no
    descent runs many times as long."""

    def once(needed, stage):
        def body(carry):
            return stage(carry[0]), jnp.array(True)

        def condition(carry):
            return jnp.logical_not(carry[1]) & needed(carry[0])

        return lambda current: jax.lax.while_loop(condition, body, (current, jnp.array(False)))[0]

    def along_mode(current):
        found = _stable_root_nearby(robot, joints, loads, problem, solver, current)
        return jax.tree_util.tree_map(lambda a, b: jnp.where(found.stable, a, b), found, current)

    def descent(current):
        new = _energy_descent(robot, joints, loads, problem, solver, current)
        better = new.stable | (new.converged & jnp.logical_not(current.converged))
        return jax.tree_util.tree_map(lambda a, b: jnp.where(better, a, b), new, current)

    energy = moments_are_zero(loads)
    if "nearby" in stages:
        root = once(lambda r: _stage_needed("nearby", r, energy), along_mode)(root)
    if "descent" in stages:
        root = once(lambda r: _stage_needed("descent", r, energy), descent)(root)
    return root


def _stage_needed(stage: str, root: _Root, energy) -> jax.Array:
    """Whether a stabilising stage applies to `root` (`energy`: the loads have a potential): the searches
    nearby to a converged unstable root, the descent to any root not stable."""
    needed = energy & jnp.logical_not(root.stable)
    return needed & root.converged if stage == "nearby" else needed


def solve(
    robot: Robot,
    joints: Joints,
    loads: Loads | None = None,
    *,
    solver: ShootingSolver = ShootingSolver(),
    guess: Equilibrium | jax.Array | None = None,
    samples: Literal["backbone", "tip"] = "backbone",
    throw: bool = False,
) -> Equilibrium:
    """Equilibrium of `robot` at `joints` under `loads` (world frame, SI units).

    **Arguments:**
    - `robot`, `joints` (arrays of shape (N,)), `loads` (None: unloaded).
    - `solver`: a `ShootingSolver` (steps, integrator, tolerances, what to do about stability).
    - `guess`: a previous `Equilibrium` (warm start from its shooting unknowns) or an (N + 2,)
      array of base moments in N m; None, or a guess with a NaN, starts from the default guess
      (a torsionally rigid, straight-backbone estimate).
    - `samples`: "backbone" (every step) or "tip" (only the tip: cheaper for large sweeps).
    - `throw`: raise if the solve did not converge, or (with `stability="ensure"`) if no stable
      equilibrium was found (else see `converged` and `stable`).

    **Which equilibrium:** the root reached by the root finder from the guess (from the default
    guess with `solver.cold_root_finder`, Broyden's iteration unless set otherwise), if it is stable;
    else (default `stability="ensure"`) the stable root of lowest potential energy that searches
    from starts around that root find (displaced along its unstable mode, both signs, and with one
    tube wound by +-90 or +-180 deg), and where they find none the local minimum of the energy
    reached by descending from the root (from the torsionally rigid shape if the root finder
    failed), polished by shooting. Where several stable equilibria exist, this is a neighbour of
    the root found; along a path of joint values use a warm start (`guess=`, `ctr.sweep(...,
    continuation_axis=)`, `ctr.trace_path`) to follow the robot's actuation history instead.

    Works under `jax.jit`, `jax.vmap` (batch joints and/or loads) and forward/reverse autodiff
    (implicit differentiation at the returned root; no derivatives through the iterations).

    **Returns:** an `Equilibrium` (`converged`, `stable`, `margin` per element).
    """
    if loads is None:
        loads = Loads()
    if not isinstance(robot, Robot):
        raise TypeError(f"robot: expected a ctr.Robot, got {type(robot).__name__}")
    if not isinstance(joints, Joints):
        raise TypeError(f"joints: expected a ctr.Joints, got {type(joints).__name__}")
    if not isinstance(loads, Loads):
        raise TypeError(f"loads: expected a ctr.Loads, got {type(loads).__name__}")
    if samples not in ("backbone", "tip"):
        raise ValueError(f"samples: expected 'backbone' or 'tip', got {samples!r}")
    check_shapes(robot, joints, loads)
    if isinstance(guess, Equilibrium):
        guess = guess.shooting_unknowns
    if guess is None:  # here, so that Broyden and Newton settings share the compiled cold solve
        solver = solver.for_cold_search()
    ensure = solver.stability == "ensure"
    if is_concrete(robot, joints, loads, guess):
        # checked now: the compiled programs carry no run-time checks (no host callbacks, so that JAX's
        # persistent compilation cache can keep them, and they compile faster)
        apply_checks(configuration_checks(robot, joints, loads), joints)
        # separate programs, so that what is compiled is shared: the search (and test) does not depend on
        # `samples`, each stabilising stage is compiled (and run) only for configurations that need it and
        # starts from the root found, and the small output program is the only one per `samples`
        root = _solve_search(robot, joints, loads, solver.for_search(), guess)
        if ensure:  # one program per stage, each compiled (and run) only where it is needed
            energy = moments_are_zero(loads)
            for stage in STABILISING_STAGES:
                if bool(_stage_needed(stage, root, energy)):
                    root = _solve_stabilising_stage(robot, joints, loads, solver, root, stage)
        limit = None if solver.stability != "off" else jnp.asarray(boundary_residual_limit(solver, root.unknowns.dtype))
        eq = _solve_outputs(robot, joints, loads, root, samples, solver.num_steps, solver.integrator, limit)
        if throw:
            _raise_now(eq, solver, robot, joints, loads)
        return eq
    return _solve(robot, joints, loads, solver, guess, samples, throw, ensure)


_FAILED = ("ctr.solve: the shooting (Newton) solve did not converge; try a warm start (guess=), "
           "load ramping, more ShootingSolver.max_steps, or check the loads")
_UNSTABLE = ("ctr.solve: the equilibrium found is unstable (conjugate-point test) and no stable one was "
             "reached (energy descent needs loads without moments); check Equilibrium.stable")


def _raise_now(eq: Equilibrium, solver: ShootingSolver, robot, joints, loads) -> None:
    """`throw=True` for a concrete result: a plain exception, with the likely causes where visible."""
    message = None
    if not bool(eq.converged):
        message = _FAILED
    elif solver.stability == "ensure" and not bool(eq.stable):
        message = _UNSTABLE
    if message is not None:
        hints = diagnose(robot, joints, loads)
        if hints:
            message += "\nLikely causes:\n" + "\n".join(f"- {hint}" for hint in hints)
        raise eqx.EquinoxRuntimeError(message)


def _raise_if_failed(eq: Equilibrium, solver: ShootingSolver) -> Equilibrium:
    eq = error_if(eq, jnp.logical_not(eq.converged), _FAILED)
    if solver.stability == "ensure":
        eq = error_if(eq, jnp.logical_not(eq.stable), _UNSTABLE)
    return eq


@eqx.filter_jit
def _solve(robot, joints, loads, solver, guess, samples, throw, stabilise) -> Equilibrium:
    return search_from_guess(robot, joints, loads, solver, guess, samples, stabilise=stabilise, throw=throw)


@eqx.filter_jit
def _solve_search(robot, joints, loads, solver, guess) -> _Root:
    """The search and the stability test of an eager `solve` (inputs checked already)."""
    problem = jax.lax.stop_gradient(shooting_problem(robot, joints, loads, solver.num_steps))
    return _first_root(problem, solver, _initial_unknowns(problem, guess, robot.num_tubes))[0]


@eqx.filter_jit
def _solve_stabilising_stage(robot, joints, loads, solver, root: _Root, stage) -> _Root:
    """One stage (of `STABILISING_STAGES`) of the stabilisation of an eager `solve` from the root found
    before."""
    problem = jax.lax.stop_gradient(shooting_problem(robot, joints, loads, solver.num_steps))
    return _descend_to_stable(robot, joints, loads, problem, solver, root, (stage,))


@eqx.filter_jit
def _solve_outputs(robot, joints, loads, root: _Root, samples, num_steps, integrator, residual_limit) -> Equilibrium:
    """The `Equilibrium` of an eager `solve` at its root (only the integration and the outputs; the
    residual limit is traced, so that solvers differing only in tolerances share this program)."""
    return _equilibrium_at_root(shooting_problem(robot, joints, loads, num_steps), integrator, root, samples,
                                residual_limit)


def _initial_unknowns(problem: ShootingProblem, guess, num_tubes: int) -> jax.Array:
    """The scaled unknowns a search starts from: `guess` (N m, (N + 2,)) where it is finite, else the
    default guess. `problem` carries no derivatives."""
    default = rigid_guess(problem)
    if guess is None:
        return default
    guess = jnp.asarray(guess, problem.grid.start.dtype)
    if guess.shape != (num_tubes + 2,):
        raise ValueError(f"guess: expected shape ({num_tubes + 2},), got {guess.shape}")
    guess = jax.lax.stop_gradient(guess) / problem.moment_scale
    return jnp.where(jnp.all(jnp.isfinite(guess)), guess, default)


def _first_root(problem: ShootingProblem, solver: ShootingSolver, unknowns0, *, hand_on_jacobian=False,
                jacobian=None, step_cap=None, known_root=False):
    """Stages 1 and the test of 2: the root (`_Root`) searched from `unknowns0`, or `unknowns0` itself
    with `known_root`, and Broyden's final Jacobian (None unless `hand_on_jacobian`: the caller's
    settings iterate with Broyden's method)."""
    if known_root:
        found, result, num_steps, final_jacobian = unknowns0, optx.RESULTS.successful, jnp.array(0), None
    else:
        search = _search(problem, solver, unknowns0, _root_options(jacobian, step_cap))
        found, result, num_steps = search.value, search.result, search.stats["num_steps"]
        final_jacobian = getattr(search.state, "jacobian", None)
        if final_jacobian is None and hand_on_jacobian:
            # a cold Newton search for Broyden settings: the exact Jacobian at its root lets Broyden
            # continue from it (along a continuation line; removed from programs that do not use it)
            final_jacobian = jax.jacfwd(lambda u: shooting_residual(u, (problem, solver.integrator)))(found)
    return _tested_root(found, result, num_steps, problem, solver, stabilised=False), final_jacobian


def _equilibrium_at_root(problem: ShootingProblem, integrator, root: _Root, samples,
                         residual_limit=None) -> Equilibrium:
    """Stage 3 and the outputs: the root with the implicit function theorem's derivative (from
    `problem`'s), the backbone integrated from it, sampled as `samples` says. `stable` is False where
    the stability test did not run (`stability="off"`: the margin is NaN). With a `residual_limit`
    (stability off, whose `_tested_root` integrates nothing) `converged` also needs this
    integration's scaled boundary residual below it."""
    unknowns = attach_implicit_derivative(root.unknowns, (problem, integrator), shooting_residual)
    states = integrate_backbone(unknowns, problem, integrator)
    residual = tip_residual(jax.tree_util.tree_map(lambda x: x[-1], states), problem)
    converged = root.converged
    if residual_limit is not None:
        converged = converged & residual_is_small(jax.lax.stop_gradient(residual), residual_limit)
    return equilibrium_from_states(
        states, problem, unknowns, residual, converged=converged, result=root.result,
        num_steps=root.num_steps, stable=root.stable, margin=root.margin, stabilised=root.stabilised,
        samples=samples)


def search_from_guess(robot, joints, loads, solver, guess, samples, *, stabilise, throw=False, checked=False):
    """The traced `solve`: the equilibrium found by a search from `guess` (N m; None, or a NaN: the
    default guess, searched with `solver.cold_root_finder`), tested and, with `stabilise`, stabilised.

    `stabilise`: replace an unstable root by a stable equilibrium (see `ShootingSolver.stability`); True
    runs every stage of `_descend_to_stable`, a tuple of `STABILISING_STAGES` only those. `throw`:
    raise (`eqx.error_if`) where it did not converge, or is not stable with "ensure". `checked=True`:
    the caller has checked the joints and loads already (no run-time checks)."""
    return _solve_traced(robot, joints, loads, solver, guess, samples, throw, stabilise=stabilise,
                         checked=checked)[0]


def search_and_jacobian(robot, joints, loads, solver, guess, samples, *, jacobian=None, step_cap=None,
                        load_fraction=None, stabilise=False, checked=False):
    """`search_from_guess` that also hands on Broyden's final Jacobian approximation of the scaled
    shooting map (None for Newton): Broyden starts from `jacobian` where it is finite (else from the
    exact one), so that a search can resume where another stopped. `step_cap` (traced int) stops this
    call's iterations early (`converged` False, `num_newton_steps == step_cap`: resume from
    `shooting_unknowns` and the returned Jacobian). `load_fraction` (traced): solve under the loads
    times this fraction, the default guess still that of the full loads (a stage of load ramping, as
    `ShootingSolver.load_steps` runs inside one search). **Returns:** `(equilibrium, jacobian)`."""
    return _solve_traced(robot, joints, loads, solver, guess, samples, False, stabilise=stabilise,
                         jacobian=jacobian, step_cap=step_cap, load_fraction=load_fraction, checked=checked)


def equilibrium_at_known_root(robot, joints, loads, solver, root, samples, *, stabilise=False, checked=False):
    """The equilibrium at `root` (N m), a root of this problem found before: no search; tested
    (`converged` from its boundary residual) and, with `stabilise`, stabilised as `search_from_guess`
    does. `ctr.sweep` stabilises the roots it found this way, inverse problems check theirs."""
    return _solve_traced(robot, joints, loads, solver, root, samples, False, stabilise=stabilise,
                         known_root=True, checked=checked)[0]


def _solve_traced(robot, joints, loads, solver, guess, samples, throw, *, stabilise, jacobian=None, step_cap=None,
                  load_fraction=None, known_root=False, checked=False):
    """The core of the three entry points above (see them for the arguments)."""
    if not checked:
        joints = apply_checks(configuration_checks(robot, joints, loads), joints)
    hand_on_jacobian = solver.broyden
    if guess is None and jacobian is None and not known_root:
        solver = solver.for_cold_search()
    problem = shooting_problem(robot, joints, loads, solver.num_steps)
    fixed = jax.lax.stop_gradient(problem)  # the search sees no derivatives; stage 3 attaches them
    unknowns0 = _initial_unknowns(fixed, guess, robot.num_tubes)
    if load_fraction is not None:
        problem = scale_loads(problem, load_fraction)
        fixed = jax.lax.stop_gradient(problem)
    root, final_jacobian = _first_root(fixed, solver, unknowns0,
                                       hand_on_jacobian=hand_on_jacobian, jacobian=jacobian, step_cap=step_cap,
                                       known_root=known_root)
    if stabilise:
        stages = STABILISING_STAGES if stabilise is True else stabilise
        root = _descend_to_stable(jax.lax.stop_gradient(robot), jax.lax.stop_gradient(joints),
                                  jax.lax.stop_gradient(loads), fixed, solver, root, stages)
    limit = boundary_residual_limit(solver, root.unknowns.dtype) if solver.stability == "off" else None
    equilibrium = _equilibrium_at_root(problem, solver.integrator, root, samples, limit)
    if throw:
        equilibrium = _raise_if_failed(equilibrium, solver)
    return equilibrium, final_jacobian


def stability_margin(shooting_unknowns, converged, robot, joints, loads, solver: ShootingSolver) -> jax.Array:
    """The conjugate-point margin of the root `shooting_unknowns` (N m) of this problem (on `solver`'s
    steps, whatever its `stability` says); NaN where not `converged`."""
    problem = jax.lax.stop_gradient(shooting_problem(robot, joints, loads, solver.num_steps))
    margin = conjugate_point_test(shooting_unknowns / problem.moment_scale, problem, solver.integrator)[1]
    return jnp.where(converged, margin, jnp.nan)


def with_stability_test(eq: Equilibrium, robot, joints, loads, solver: ShootingSolver) -> Equilibrium:
    """`eq`, an equilibrium of this problem found without the stability test, with `stable` and
    `margin` from the conjugate-point test (on `solver`'s steps, whatever its `stability` says)."""
    margin = stability_margin(eq.shooting_unknowns, eq.converged, robot, joints, loads, solver)
    return eqx.tree_at(lambda e: (e.stable, e.margin), eq, (is_stable(eq.converged, margin), margin))


def _root_options(jacobian, step_cap) -> dict | None:
    options = {}
    if jacobian is not None:
        options.update(jacobian=jax.lax.stop_gradient(jacobian), exact_where_missing=step_cap is not None)
    if step_cap is not None:
        options.update(step_cap=step_cap)
    return options or None
