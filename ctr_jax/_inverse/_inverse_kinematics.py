"""Inverse kinematics under load: the joint values that put the tip on a target, on a stable equilibrium.

Method: Levenberg-Marquardt on the joints q = (beta, alpha) (scaled: translations by the longest tube
length L, rotations in rad), with the exact tip Jacobian of the loaded equilibrium (implicit
differentiation, `ctr.jacobian`'s) and the loads fixed in the world frame. Every trial point is a
warm-started shooting solve from the last accepted equilibrium, so the iteration follows one branch of
equilibria continuously.

- Joint limits (`ctr.JointLimits` plus the nesting rules, `_joint_limits.py`): the step is solved with
  the active constraints it would violate held as equalities, and what remains is clamped into the
  feasible set; every iterate is feasible (no clipping of the answer after the fact).
- Redundancy (more joints than target components): with `secondary="start"` the attempt from the
  guess goes on once the tip is within tolerance, each step adding the move towards the guess
  projected onto the null space of J ((A + eps I)^-1 eps v, eps a tiny fraction of the largest
  curvature), until that move vanishes: the answer is the solution nearest the guess (locally, in the
  scaled joints, within the limits; `_iteration`). `secondary="none"`, and the attempts from seeds:
  plain Levenberg-Marquardt, stopping within tolerance.
- Batching: the targets run through a fixed number of slots, a few iterations per compiled call;
  slots whose target finished take the next one (`_levenberg_marquardt`).
- Stability: the answer's equilibrium is tested (conjugate points) and must be stable with
  `margin > min_margin`; else the element counts as failed and the next start is tried.
- Starts: the `guess` joints when given, then the nearest entries (tip space) of a seed table: a
  `ctr.sweep` of quasi-random feasible joints under the loads, keeping its stable equilibria.

One module for the solve: the iteration, its slots and the attempts from the starts share the private
target, settings and state records (`_Target`, `_Settings`, `_State`).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from .._batch._batching import (
    batch_sharding,
    batch_size,
    blank_invalid,
    chunked,
    flatten_loads,
    load_batch_shape,
    multiple_of,
    put_on,
    take_elements,
    to_host,
)
from .._batch._sweep import sweep
from .._equilibrium import Equilibrium
from .._joints import Joints
from .._loads import Loads
from .._robot import Robot
from .._rotation import skew_vee
from .._shooting._derivatives import joint_derivatives, rotation_vector_rates
from .._shooting._settings import ShootingSolver
from .._shooting._solve import equilibrium_at_known_root, search_from_guess
from .._small_linalg import solve as small_solve
from .._validation import as_float_array, require_rotations
from ._joint_limits import FeasibleJoints, JointLimits, feasible_joints
from ._seed_table import SeedTable, ik_seed_table, nearest_seeds

# the penalty on an active constraint's row, relative to the largest curvature of the step's problem
_ACTIVE_PENALTY = 1e8
# a constraint with less slack than this (m or rad) counts as active; a step that crosses one by more
# than this holds it
_ACTIVE_SLACK = 1e-10
# the null-space projection of the secondary objective damps directions with curvature above this
# fraction of the largest
_NULL_SPACE_DAMPING = 1e-8
# secondary="start": the iteration goes on within tolerance until the move towards the start is below this
# (scaled joints: rad, and translations in units of the longest tube length), or it was halved below
# _SMALLEST_PULL; a step nearer the start may leave the tip within _SECONDARY_BAND times the tolerance
_STATIONARY_MOVE = 1e-6
_SMALLEST_PULL = 1e-3
_SECONDARY_BAND = 100.0
_INITIAL_DAMPING = 1e-3
# iterations per compiled call of the refilling loop (then finished slots take new elements)
_ITERATIONS_PER_CALL = 4
# a trial point's warm solve gets this many Newton steps (a near step converges in 2-4; under vmap one
# slow element holds up the batch): a solve that fails rejects the step, and a smaller one is tried
_TRIAL_NEWTON_STEPS = 8
_LARGEST_DAMPING = 1e10
# default number of slots (elements iterated together) of the Levenberg-Marquardt batch
_SLOTS = 64


class InverseKinematics(eqx.Module):
    """Result of `ctr.inverse_kinematics`; every field has the batch shape S of the targets in front.

    - `joints`: the joint values found (within the limits and nesting rules).
    - `equilibrium`: the equilibrium there under the loads (stability tested: `.stable`, `.margin`).
    - `position_error` (S,) m: |tip - target|. `orientation_error` (S,) rad: angle between the tip
      frame and the target orientation (NaN without an orientation target).
    - `converged` (S,) bool: position (and orientation) error within tolerance, on a converged,
      stable equilibrium with margin > `min_margin`. Where False (an unreachable target, or no start
      reached it), the closest point found is returned with its error.
    - `stable` (S,) bool: the equilibrium at `joints` is stable.
    - `num_steps` (S,) int: Levenberg-Marquardt iterations of the returned attempt; `attempt` (S,)
      int: which start gave it (0: `guess` when given, else the nearest seed; k: the k-th next).
    """

    joints: Joints
    equilibrium: Equilibrium
    position_error: Float[Array, "*S"]
    orientation_error: Float[Array, "*S"]
    converged: Bool[Array, "*S"]
    stable: Bool[Array, "*S"]
    num_steps: Int[Array, "*S"]
    attempt: Int[Array, "*S"]


class _Target(eqx.Module):
    position: Array  # (3,) m
    rotation: Array | None  # (3, 3) or None
    start: Array  # (2N,) joints to start from
    pull: Array  # 1: seek the solution nearest `start` (secondary="start", a start from the guess), else 0
    unknowns: Array  # (N + 2,) N m: the (stable) equilibrium there


class _Settings(eqx.Module):
    feasible: FeasibleJoints
    scale: Array  # (2N,): joint units per scaled unit (L for translations, 1 rad for rotations)
    length: Array  # m: the position residual's unit
    orientation_weight: Array  # m per rad of orientation error
    position_tolerance: float = eqx.field(static=True)
    orientation_tolerance: float = eqx.field(static=True)
    min_margin: float = eqx.field(static=True)
    search_solver: ShootingSolver = eqx.field(static=True)
    check_solver: ShootingSolver = eqx.field(static=True)
    samples: str = eqx.field(static=True)
    max_steps: int = eqx.field(static=True)


def pose_residual(position, rotation, d_position, d_rotation, target_position, target_rotation, length,
              orientation_weight, scale):
    """Scaled residual r (3 or 6,): position error in units of `length` (m), orientation error
    (rotation vector, rad) times `orientation_weight` / `length` (m per rad / m); and its Jacobian
    with respect to the scaled joints (joint units per scaled unit: `scale`)."""
    parts = [(position - target_position) / length]
    rows = [d_position / length]
    if target_rotation is not None:
        weight = orientation_weight / length
        parts.append(weight * skew_vee(rotation @ target_rotation.T))
        rows.append(weight * rotation_vector_rates(target_rotation, d_rotation))
    return jnp.concatenate(parts), jnp.concatenate(rows) * scale


class _State(eqx.Module):
    """One slot of the Levenberg-Marquardt batch (a target's attempt from one start)."""

    q: Array  # joints (m, rad)
    unknowns: Array  # the shooting unknowns (N m) of the equilibrium at q
    residual: Array
    jacobian: Array
    damping: Array
    pull: Array
    growth: Array
    curvature: Array  # the largest diagonal entry of J^T J at the start (the damping's unit)
    num_steps: Array
    done: Array
    fresh: Array  # not started: the next iteration evaluates the start instead of taking a step
    # the iterate within tolerance nearest the start so far (distance inf: none yet), the answer
    best_q: Array
    best_unknowns: Array
    best_distance: Array


def _evaluate(robot, loads, q, unknowns, fallback_q, target, settings):
    """Warm solve at joints q from `unknowns`; where it fails, at `fallback_q` (a known root)."""
    n = robot.num_tubes
    found = search_from_guess(robot, Joints(q[:n], q[n:]), loads, settings.search_solver, unknowns, "tip",
                              stabilise=False, checked=True)
    ok = found.converged & jnp.all(jnp.isfinite(found.shooting_unknowns))
    root = jnp.where(ok, found.shooting_unknowns, unknowns)
    used = jnp.where(ok, q, fallback_q)
    position, rotation, d_position, d_rotation = joint_derivatives(robot, used, loads, root, settings.search_solver)
    residual, jacobian = pose_residual(position, rotation, d_position, d_rotation, target.position,
                                   target.rotation, settings.length, settings.orientation_weight, settings.scale)
    ok = ok & jnp.all(jnp.isfinite(residual)) & jnp.all(jnp.isfinite(jacobian))
    return ok, root, residual, jnp.where(jnp.isfinite(jacobian), jacobian, 0.0)


def angle_between(rotation, other):
    """Angle (rad) of the rotation taking frame `other` to frame `rotation`."""
    cosine = 0.5 * (jnp.trace(rotation @ other.T) - 1.0)
    return jnp.arccos(jnp.clip(cosine, -1.0, 1.0))


def _within(position_error, orientation_error, settings: _Settings, factor=1.0):
    """Position error (m) and orientation error (rad, None without an orientation target) within
    `factor` times the tolerances."""
    ok = position_error <= factor * settings.position_tolerance
    if orientation_error is None:
        return ok
    return ok & (orientation_error <= factor * settings.orientation_tolerance)


def _within_tolerance(residual, target: _Target, settings: _Settings, factor=1.0):
    """`_within` for a scaled residual (the orientation part: the rotation vector's sine-of-angle
    length, equal to the angle to first order)."""
    orientation_error = None
    if target.rotation is not None:
        orientation_error = jnp.linalg.norm(residual[3:]) * settings.length / settings.orientation_weight
    return _within(jnp.linalg.norm(residual[:3]) * settings.length, orientation_error, settings, factor)


def constrained_step(jacobian, residual, damping, reference, q, feasible: FeasibleJoints, scale,
                     hold_crossed: bool = False, parts: bool = False):
    """The step d on the scaled joints (dq = scale d) at joints q: the damped least-squares step
    argmin |r + J d|^2 + damping |d|^2, plus `reference` projected onto the null space of J (what
    moves along the solutions without changing the tip to first order; None: no such move). The constraints the step
    would violate are held (heavily penalised rows) and the step solved again: with
    `hold_crossed=False` those already active (held where they are; the caller clamps what else
    the step crosses), with `hold_crossed=True` every constraint the step would cross (held on its
    boundary, so the other joints make up for it: a control loop does not alternate between a
    clipped and a held step when it meets a limit). `parts=True`: the damped least-squares step and the
    null-space move separately (their sum is the step)."""
    rows = feasible.rows * scale  # constraints on the scaled joints: rows @ d <= slack
    slack = jnp.maximum(feasible.bounds - feasible.rows @ q, 0.0)
    candidate = jnp.ones(slack.shape, bool) if hold_crossed else slack <= _ACTIVE_SLACK
    target = slack if hold_crossed else jnp.zeros_like(slack)
    normal = jacobian.T @ jacobian
    size = normal.shape[0]
    largest = jnp.max(jnp.diag(normal))
    penalty = _ACTIVE_PENALTY * (largest + damping)
    tiny = _NULL_SPACE_DAMPING * largest + jnp.finfo(q.dtype).tiny

    def step(held):
        weighted = rows * held[:, None]
        held_normal = normal + penalty * weighted.T @ weighted
        # where(held, target, 0), not target * held: target is inf where a joint is unbounded
        right = -jacobian.T @ residual + penalty * weighted.T @ jnp.where(held, target, 0.0)
        least_squares = small_solve(held_normal + damping * jnp.eye(size), right)
        if reference is None:
            return least_squares, jnp.zeros_like(least_squares)
        # (A + eps)^-1 eps v: v's part in the null space of J (the row space is damped out)
        null = tiny * small_solve(held_normal + tiny * jnp.eye(size), reference)
        return least_squares, null

    def more_held(held, least_squares, null):
        return held | (candidate & (rows @ (least_squares + null) > target + _ACTIVE_SLACK))

    # hold the violated constraints and solve again, until no more are violated (at most 3 rounds)
    def another_round(carry):
        held, least_squares, null, rounds = carry
        return (rounds < 3) & jnp.any(more_held(held, least_squares, null) != held)

    def round_(carry):
        held, least_squares, null, rounds = carry
        held = more_held(held, least_squares, null)
        return (held, *step(held), rounds + 1)

    held = jnp.zeros(slack.shape, bool)
    _, least_squares, null, _ = jax.lax.while_loop(another_round, round_, (held, *step(held), jnp.array(0)))
    return (least_squares, null) if parts else least_squares + null


def _iteration(robot, loads, target: _Target, settings: _Settings, s: _State) -> _State:
    """One Levenberg-Marquardt iteration (a fresh slot: the evaluation of its start instead).

    Where `target.pull` is 1 (secondary="start", from the guess) the iteration goes on after the tip is
    within tolerance: from such a point the step also moves the joints along the solutions towards the start
    (the null-space part of the step), and is taken when it brings the joints nearer the start with the
    tip within `_SECONDARY_BAND` times the tolerance (the following steps correct the tip); the move is
    halved after a step that is not taken. It stops when that move is below `_STATIONARY_MOVE`: the
    answer is then the solution nearest the start (a local minimum of the scaled joint distance on the
    solution set, within the limits). The answer is the nearest iterate within tolerance."""
    dtype = s.q.dtype
    q0 = settings.feasible.clamp(target.start)  # a start outside the limits: solved at the nearest point within
    # the move towards the start is made from points within tolerance only; a step from elsewhere is a
    # correction (Levenberg-Marquardt) back to the target. (Pulling from the first step on slowed the
    # approach until some targets were not reached; pulling anywhere within the band let the tip drift
    # to the band's edge and stay there.)
    seeking = (target.pull > 0) & _within_tolerance(s.residual, target, settings)
    least_squares, null = constrained_step(s.jacobian, s.residual, s.damping,
                                           jnp.where(seeking, s.pull, 0.0) * (q0 - s.q) / settings.scale,
                                           s.q, settings.feasible, settings.scale, parts=True)
    d = least_squares + null
    d = jnp.where(jnp.all(jnp.isfinite(d)), d, 0.0)
    q_new = jnp.where(s.fresh, q0, settings.feasible.clamp(s.q + d * settings.scale))
    ok, root, r_new, j_new = _evaluate(robot, loads, q_new, jnp.where(s.fresh, target.unknowns, s.unknowns),
                                       jnp.where(s.fresh, q0, s.q), target, settings)
    new_within = ok & _within_tolerance(r_new, target, settings)
    start_curvature = jnp.maximum(jnp.max(jnp.diag(j_new.T @ j_new)), jnp.finfo(dtype).tiny)
    inf = jnp.asarray(jnp.inf, dtype)
    started = _State(q=q0, unknowns=root, residual=r_new, jacobian=j_new, damping=_INITIAL_DAMPING * start_curvature,
                     pull=jnp.asarray(target.pull, dtype), growth=jnp.asarray(2.0, dtype),
                     curvature=start_curvature, num_steps=s.num_steps, fresh=jnp.array(False),
                     done=jnp.logical_not(ok) | new_within, best_q=q0, best_unknowns=root,
                     best_distance=jnp.where(new_within, 0.0, inf))

    taken = (q_new - s.q) / settings.scale
    cost = 0.5 * jnp.sum(s.residual**2)
    new_cost = 0.5 * jnp.sum(r_new**2)
    predicted = cost - 0.5 * jnp.sum((s.residual + s.jacobian @ taken) ** 2)
    ratio = (cost - new_cost) / jnp.maximum(predicted, jnp.finfo(dtype).tiny)
    improved = ok & (new_cost < cost) & (ratio > 1e-4)  # the Levenberg-Marquardt test
    new_distance = jnp.linalg.norm((q_new - q0) / settings.scale)
    nearer = (seeking & ok & _within_tolerance(r_new, target, settings, _SECONDARY_BAND)
              & (new_distance < jnp.linalg.norm((s.q - q0) / settings.scale)))
    accept = improved | nearer
    damping = jnp.where(improved, s.damping * jnp.maximum(1 / 3, 1 - (2 * ratio - 1) ** 3),
                        jnp.where(accept, s.damping, s.damping * s.growth))
    damping = jnp.minimum(damping, 2 * _LARGEST_DAMPING * s.curvature)  # finite (the loop stops above the largest)
    growth = jnp.where(accept, 2.0, jnp.minimum(2.0 * s.growth, 1e3))
    pull = jnp.where(seeking, jnp.where(accept, jnp.minimum(target.pull, 2 * s.pull), 0.5 * s.pull), s.pull)
    pick = lambda a, b: jnp.where(accept, a, b)  # noqa: E731
    residual = pick(r_new, s.residual)
    nearest = accept & new_within & (new_distance < s.best_distance)
    # near the start where it can get: the move towards it (per unit pull) is tiny, or halved too often
    settled = (target.pull == 0) | seeking & ((s.pull < _SMALLEST_PULL)
                                                 | (jnp.max(jnp.abs(null)) <= _STATIONARY_MOVE * s.pull))
    stalled = (damping > _LARGEST_DAMPING * s.curvature) | (jnp.max(jnp.abs(taken)) < 1e-14) & ~accept
    stepped = _State(q=pick(q_new, s.q), unknowns=pick(root, s.unknowns), residual=residual,
                     jacobian=pick(j_new, s.jacobian), damping=damping, pull=pull, growth=growth,
                     curvature=s.curvature, num_steps=s.num_steps + 1, fresh=jnp.array(False),
                     done=(_within_tolerance(residual, target, settings) & settled) | stalled,
                     best_q=jnp.where(nearest, q_new, s.best_q),
                     best_unknowns=jnp.where(nearest, root, s.best_unknowns),
                     best_distance=jnp.where(nearest, new_distance, s.best_distance))
    new = jax.tree_util.tree_map(lambda a, b: jnp.where(s.fresh, a, b), started, stepped)
    # under vmap the loop runs on for elements already done: keep them as they are
    return jax.tree_util.tree_map(lambda a, b: jnp.where(s.done, b, a), new, s)


@eqx.filter_jit
def _advance_batch(robot, loads, target, state, settings, iterations):
    """At most `iterations` (traced int) iterations of every slot; a slot stops when done or at
    `settings.max_steps` steps."""

    def one(lo, t, s):
        def running(carry):
            s, k = carry
            return jnp.logical_not(s.done) & (s.num_steps < settings.max_steps) & (k < iterations)

        def body(carry):
            s, k = carry
            return _iteration(robot, lo, t, settings, s), k + 1

        return jax.lax.while_loop(running, body, (s, jnp.array(0)))[0]

    return jax.vmap(one)(loads, target, state)


def _finish_one(robot, loads, target: _Target, q, unknowns, num_steps, settings: _Settings):
    """The answer of one attempt: the stability-tested equilibrium at the final joints, the errors."""
    n = robot.num_tubes
    eq = equilibrium_at_known_root(robot, Joints(q[:n], q[n:]), loads, settings.check_solver, unknowns,
                                   settings.samples, checked=True)
    # unbounded rotations: the equivalent angle (whole turns) nearest the start, the same shape
    feasible = settings.feasible
    free = jnp.isinf(feasible.rotation_lower) & jnp.isinf(feasible.rotation_upper)
    turns = jnp.where(free, jnp.round((q[n:] - target.start[n:]) / (2 * jnp.pi)), 0.0) * 2 * jnp.pi
    q = q.at[n:].add(-turns)
    eq = eqx.tree_at(lambda e: e.tube_angles, eq, eq.tube_angles - turns)
    # no equilibrium (the start's solve failed): no tip, no error to report
    position_error = jnp.where(eq.converged, jnp.linalg.norm(eq.tip_position - target.position), jnp.nan)
    if target.rotation is None:
        orientation_error = jnp.full((), jnp.nan, q.dtype)
    else:
        orientation_error = angle_between(eq.tip_rotation, target.rotation)
    stable = eq.stable & (eq.margin > settings.min_margin)
    within = _within(position_error, None if target.rotation is None else orientation_error, settings)
    converged = within & eq.converged & stable & jnp.all(jnp.isfinite(target.unknowns))
    return dict(q=q, equilibrium=eq, position_error=position_error, orientation_error=orientation_error,
                converged=converged, stable=stable, num_steps=num_steps)


@eqx.filter_jit
def _finish_batch(robot, loads, target, q, unknowns, num_steps, settings):
    return jax.vmap(lambda lo, t, qi, u, k: _finish_one(robot, lo, t, qi, u, k, settings))(
        loads, target, q, unknowns, num_steps)


def _blank_states(slots: int, num_joints: int, num_unknowns: int, num_residuals: int, dtype) -> _State:
    """Idle slots (done, nothing to compute), as numpy arrays to be refilled."""
    zeros = lambda *shape: np.zeros((slots, *shape), dtype)  # noqa: E731
    return _State(q=zeros(num_joints), unknowns=zeros(num_unknowns), residual=zeros(num_residuals),
                  jacobian=zeros(num_residuals, num_joints), damping=zeros(), pull=zeros(), growth=zeros(),
                  curvature=np.ones(slots, dtype), num_steps=np.zeros(slots, np.int32), done=np.ones(slots, bool),
                  fresh=np.zeros(slots, bool), best_q=zeros(num_joints), best_unknowns=zeros(num_unknowns),
                  best_distance=np.full(slots, np.inf, dtype))


def _levenberg_marquardt(robot, loads, target: _Target, count: int, settings: _Settings, slots: int, sharding):
    """Levenberg-Marquardt for `count` elements through `slots` slots: each call iterates every slot
    at most `_ITERATIONS_PER_CALL` times, and the slots whose element finished take the next ones
    (a batch does not wait for its slowest element). Returns the results of `_finish_one`, numpy."""
    n = robot.num_tubes
    dtype = target.start.dtype
    state = _blank_states(slots, 2 * n, n + 2, 3 if target.rotation is None else 6, dtype)
    slot_element = np.full(slots, -1)
    next_element = 0
    q = np.zeros((count, 2 * n), dtype)
    unknowns = np.zeros((count, n + 2), dtype)
    num_steps = np.zeros(count, np.int32)
    while True:
        empty = np.flatnonzero(slot_element < 0)[: count - next_element]
        slot_element[empty] = np.arange(next_element, next_element + empty.size)
        next_element += empty.size
        state.fresh[empty], state.done[empty], state.num_steps[empty] = True, False, 0
        active = slot_element >= 0
        if not active.any():
            break
        inputs = put_on((*take_elements((loads, target), np.maximum(slot_element, 0)), state), sharding)
        state = jax.tree_util.tree_map(lambda x: np.array(to_host(x)), _advance_batch(robot, *inputs, settings,
                                                                                      _ITERATIONS_PER_CALL))
        finished = active & (state.done | (state.num_steps >= settings.max_steps))
        element = slot_element[finished]
        # the iterate within tolerance nearest the start, where there is one; else the last (closest to the target)
        found = np.isfinite(state.best_distance)[:, None]
        q[element] = np.where(found, state.best_q, state.q)[finished]
        unknowns[element] = np.where(found, state.best_unknowns, state.unknowns)[finished]
        num_steps[element] = state.num_steps[finished]
        slot_element[finished] = -1
        state.done[finished] = True
    return chunked(lambda lo, t, qi, u, k: _finish_batch(robot, lo, t, qi, u, k, settings),
                   (loads, target, q, unknowns, num_steps), count, slots, sharding, lambda _: None)


def _target_array(value, name: str, event_shape):
    array = as_float_array(value, name)
    if array.shape[array.ndim - len(event_shape):] != event_shape or array.ndim < len(event_shape):
        raise ValueError(f"{name}: expected shape (..., {', '.join(map(str, event_shape))}), got {array.shape}")
    if not bool(jnp.all(jnp.isfinite(array))):
        raise ValueError(f"{name}: must be finite (no NaN or infinity)")
    return array


def _settings(robot, feasible, solver, orientation_weight, position_tolerance, orientation_tolerance, min_margin,
              secondary, samples, max_steps) -> _Settings:
    if secondary not in ("start", "none"):
        raise ValueError(f"secondary: expected 'start' or 'none', got {secondary!r}")
    if samples not in ("tip", "backbone"):
        raise ValueError(f"samples: expected 'tip' or 'backbone', got {samples!r}")
    for name, value in (("position_tolerance", position_tolerance), ("orientation_tolerance", orientation_tolerance)):
        if not (np.isfinite(value) and value > 0):
            raise ValueError(f"{name}: must be a positive number, got {value!r}")
    if max_steps < 1:
        raise ValueError(f"max_steps: must be >= 1, got {max_steps}")
    dtype = jnp.result_type(float)
    length = float(jnp.max(robot.lengths))
    n = robot.num_tubes
    weight = length if orientation_weight is None else float(orientation_weight)
    if not weight > 0:
        raise ValueError(f"orientation_weight: must be positive (m per rad), got {orientation_weight!r}")
    return _Settings(feasible=feasible, scale=jnp.asarray([length] * n + [1.0] * n, dtype),
                     length=jnp.asarray(length, dtype), orientation_weight=jnp.asarray(weight, dtype),
                     position_tolerance=float(position_tolerance), orientation_tolerance=float(orientation_tolerance),
                     min_margin=float(min_margin),
                     # the batch's programs are vmapped: the flat state layout (`ShootingSolver.for_batches`)
                     search_solver=dataclasses.replace(solver, stability="off",
                                                       max_steps=min(solver.max_steps,
                                                                            _TRIAL_NEWTON_STEPS)).for_batches(),
                     check_solver=dataclasses.replace(solver, stability="check").for_batches(), samples=samples,
                     max_steps=max_steps)


def inverse_kinematics(
    robot: Robot,
    target_position,
    loads: Loads | None = None,
    *,
    target_orientation=None,
    guess: Joints | None = None,
    limits: JointLimits | None = None,
    orientation_weight: float | None = None,
    position_tolerance: float = 1e-6,
    orientation_tolerance: float = 1e-4,
    min_margin: float = 0.0,
    secondary: Literal["start", "none"] = "start",
    solver: ShootingSolver = ShootingSolver(),
    table: SeedTable | None = None,
    table_size: int = 512,
    max_attempts: int = 8,
    max_steps: int = 20,
    samples: Literal["tip", "backbone"] = "tip",
    chunk_size: int | None = None,
    progress: bool = False,
    devices=None,
) -> InverseKinematics:
    """Joint values that put the tip of `robot` on `target_position` under `loads`, on a stable equilibrium.

    **Arguments:**
    - `target_position` (S_p + (3,)) m, world frame; `target_orientation` (S_o + (3, 3)), optional:
      the tip frame's columns in world. They broadcast with the batch dimensions of `loads` (world
      frame: the IK holds the tip on the target *under* these loads) and of `guess` to the batch S.
    - `guess`: joints to start from (S_g + (N,)), e.g. the previous answer along a path; when the
      attempt from it fails, the seed table's nearest entries are tried.
    - `limits`: `ctr.JointLimits` (translation and rotation bounds per tube); the nesting rules of
      `ctr.solve` always hold. Every iterate stays within both.
    - `orientation_weight` (m per rad; default: the longest tube length): how much an orientation
      error counts against a position error.
    - `position_tolerance` (m), `orientation_tolerance` (rad): what counts as on target.
    - `min_margin`: the answer's stability margin (`Equilibrium.margin`) must exceed this.
    - `secondary`: with more joints than target components and a `guess`, "start" returns the solution
      nearest the guess (a local minimum of the joint distance, translations in units of the longest
      tube length, rotations in rad, on the solutions within the limits; within `max_steps`): after
      the tip is within tolerance, the iteration moves along the solutions towards the guess until
      that move vanishes. "none": plain Levenberg-Marquardt, stopping as soon as the tip is within
      tolerance. Starts from the seed table are not pulled (their joints are arbitrary).
    - `solver`: the shooting solver (its `stability` setting is used for the seed table and starts;
      the iterations skip the test; the answer is tested).
    - `table`: a `ctr.ik_seed_table` to reuse (else one of `table_size` entries is swept here, under
      `loads` when they are unbatched, else unloaded). `max_attempts`: starts tried per target.
    - `max_steps`: Levenberg-Marquardt iterations per attempt. `chunk_size`, `progress`, `devices`: as
      `ctr.sweep` (in a job of several processes, every process calls this with the same arguments,
      each solves the shards of its own devices and returns the whole result).

    **Returns:** an `InverseKinematics` (`joints`, `equilibrium`, `position_error`, `converged`, ...).
    Unreachable targets come back with `converged=False` and the closest point found.
    """
    loads = Loads() if loads is None else loads
    n = robot.num_tubes
    position = _target_array(target_position, "target_position", (3,))
    rotation = None
    if target_orientation is not None:
        rotation = _target_array(target_orientation, "target_orientation", (3, 3))
        require_rotations(rotation, "target_orientation")
    if max_attempts < 1:
        raise ValueError(f"max_attempts: must be >= 1, got {max_attempts}")
    feasible = feasible_joints(robot, limits)
    settings = _settings(robot, feasible, solver, orientation_weight, position_tolerance, orientation_tolerance,
                         min_margin, secondary, samples, max_steps)
    guess_q = None
    shapes = [position.shape[:-1], load_batch_shape(loads)]
    if rotation is not None:
        shapes.append(rotation.shape[:-2])
    if guess is not None:
        if not isinstance(guess, Joints) or guess.num_tubes != n:
            raise ValueError(f"guess: expected a ctr.Joints of {n} tubes")
        guess_q = jnp.concatenate([guess.translation, guess.rotation], axis=-1)
        shapes.append(guess_q.shape[:-1])
    batch_shape = tuple(np.broadcast_shapes(*shapes))
    total = math.prod(batch_shape)
    if total == 0:
        raise ValueError("inverse_kinematics: the batch is empty")
    flat_loads = flatten_loads(loads, batch_shape)
    positions = np.asarray(jnp.broadcast_to(position, batch_shape + (3,)).reshape(total, 3))
    rotations = None if rotation is None else np.asarray(
        jnp.broadcast_to(rotation, batch_shape + (3, 3)).reshape(total, 3, 3))

    starts = []  # per attempt: (joints (B, 2N), unknowns (B, N + 2) or None to solve)
    if guess_q is not None:
        clamped = jax.vmap(feasible.clamp)(jnp.broadcast_to(guess_q, batch_shape + (2 * n,)).reshape(total, 2 * n))
        starts.append((clamped, None))
    if len(starts) < max_attempts:
        if table is None:
            table_loads = loads if load_batch_shape(loads) == () else Loads()
            table = ik_seed_table(robot, table_loads, limits=limits, count=table_size, solver=solver,
                                  chunk_size=chunk_size, devices=devices)
        inside = np.flatnonzero(np.asarray(feasible.contains(table.joints)))
        if inside.size == 0:
            raise ValueError("table: no entry of the seed table lies within the joint limits (build it with "
                             "ctr.ik_seed_table(..., limits=...))")
        table = SeedTable(joints=table.joints[inside], tip_position=table.tip_position[inside],
                          tip_rotation=table.tip_rotation[inside], unknowns=table.unknowns[inside], loads=table.loads)
        same_loads = load_batch_shape(loads) == () and _same_loads(loads, table.loads)
        nearest = nearest_seeds(table, positions, rotations, float(settings.orientation_weight),
                           max_attempts - len(starts))
        for k in range(nearest.shape[1]):
            q = table.joints[nearest[:, k]]
            starts.append((q, table.unknowns[nearest[:, k]] if same_loads else None))

    sharding, num_devices = batch_sharding(devices)
    best = None
    for attempt, (q0, unknowns0) in enumerate(starts):
        todo = np.arange(total) if best is None else np.flatnonzero(~np.asarray(best["converged"]))
        if todo.size == 0:
            break
        sub_loads = jax.tree_util.tree_map(lambda x: x[todo], flat_loads)
        q0 = jnp.asarray(q0)[todo]
        if unknowns0 is None:  # the stable equilibrium at the start joints under the target's loads
            base = sweep(robot, Joints(q0[:, :n], q0[:, n:]), sub_loads, solver=solver, samples="tip",
                         chunk_size=chunk_size, progress=False, devices=devices)
            unknowns0 = jnp.where(jnp.asarray(base.stable)[:, None], jnp.asarray(base.equilibrium.shooting_unknowns),
                                  jnp.nan)
        else:
            unknowns0 = jnp.asarray(unknowns0)[todo]
        # the secondary objective: the solution nearest the guess (a seed's joints are arbitrary)
        pull = 1.0 if secondary == "start" and guess_q is not None and attempt == 0 else 0.0
        target = _Target(position=jnp.asarray(positions[todo]),
                         rotation=None if rotations is None else jnp.asarray(rotations[todo]),
                         start=q0, pull=jnp.full(todo.size, pull, q0.dtype), unknowns=unknowns0)
        usable = np.asarray(jnp.all(jnp.isfinite(unknowns0), axis=-1))
        if not usable.any():
            continue
        stand_in = np.where(usable, np.arange(todo.size), np.flatnonzero(usable)[0])
        target, sub_loads = jax.tree_util.tree_map(lambda x: x[stand_in], (target, sub_loads))
        slots = multiple_of(batch_size(total, chunk_size or _SLOTS), num_devices)  # one shape for every attempt
        out = _levenberg_marquardt(robot, sub_loads, target, todo.size, settings, slots, sharding)
        out = blank_invalid(out, ~usable)
        out["attempt"] = np.full(todo.size, attempt)
        best = _merge(best, out, todo, total)
    if best is None:
        raise ValueError("inverse_kinematics: no start has a stable equilibrium under the loads")
    tried = np.isfinite(best["position_error"])
    best["position_error"][~tried] = np.nan
    best["attempt"][~tried] = -1
    best = jax.tree_util.tree_map(lambda x: jnp.asarray(x).reshape(batch_shape + x.shape[1:]), best)
    q = best.pop("q")
    return InverseKinematics(joints=Joints(q[..., :n], q[..., n:]), **best)


def _same_loads(a: Loads, b: Loads) -> bool:
    leaves_a, leaves_b = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    return len(leaves_a) == len(leaves_b) and all(
        np.shape(x) == np.shape(y) and np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(leaves_a, leaves_b))


def _merge(best, new, index, total):
    """Per element: the new attempt's result where it converged, or where nothing converged yet and it
    got closer to the target."""
    new = jax.tree_util.tree_map(np.asarray, new)
    if best is None:
        best = jax.tree_util.tree_map(lambda x: np.full((total,) + x.shape[1:], np.nan if np.issubdtype(
            x.dtype, np.floating) else 0, x.dtype), new)
        best["position_error"][:] = np.inf
    old_error = best["position_error"][index]
    better = new["converged"] | (~best["converged"][index] & (np.nan_to_num(new["position_error"], nan=np.inf)
                                                             < old_error))

    def put(old, fresh):
        old = np.array(old)
        old[index[better]] = fresh[better]
        return old

    return jax.tree_util.tree_map(put, best, new)
