"""Tip-force estimation (intrinsic force sensing): the tip wrench that explains a measured tip pose.

The unknown wrench (tip force, and tip moment when the tip orientation is measured) is the
weighted least-squares fit of the model's tip pose to the measurement (optimistix
Levenberg-Marquardt over the exact, implicitly differentiated equilibrium), with an optional
Gaussian prior. Its covariance is the inverse of the Fisher information J^T W J (+ prior
precision), J the model's d(tip pose) / d(wrench), i.e. the relevant block of the tip compliance.
Directions the measurement does not see (a near-singular compliance, e.g. the axial force on a
straight robot, whose rods are inextensible) are reported as unobservable, with infinite variance,
not as a confident number.

Every solve starts from the stable equilibrium under the known loads (`ctr.sweep`, default
`stability="ensure"`), and the equilibrium at the estimate is tested for stability: an estimate
whose equilibrium is not a stable shape is not `converged`.
"""

from __future__ import annotations

import dataclasses
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import Array, Bool, Float, Int

from .._batch._batching import (
    batch_sharding,
    batch_size,
    blank_invalid,
    chunked,
    flatten_joints,
    flatten_loads,
    joint_batch_shape,
    load_batch_shape,
    multiple_of,
)
from .._batch._sweep import sweep
from .._equilibrium import Equilibrium
from .._joints import Joints
from .._loads import Loads, with_tip_wrench
from .._robot import Robot
from .._rotation import skew_vee
from .._shooting._derivatives import rotation_vector_rates, wrench_derivatives
from .._shooting._settings import ShootingSolver
from .._shooting._solve import equilibrium_at_known_root, search_from_guess, with_stability_test
from .._validation import as_float_array, require_rotations

# a measurement whose trial solve failed gets this whitened residual per component (LM rejects the step)
_FAILED_RESIDUAL = 1e6
# trial wrenches beyond this many units of EI / L^2 (N) and EI / L (N m) count as failed without a
# solve: far beyond what a tube robot holds (its Euler buckling load is 2.5 EI / L^2), and the shooting
# there can "converge" on meaningless roots whose derivatives overflow
_LARGEST_WRENCH = 20.0
# eigenvalues of the Fisher information below this fraction of the largest: direction not observed
_OBSERVABLE_RCOND = 1e-10


class ForceEstimate(eqx.Module):
    """Result of `estimate_tip_force`; every field has the batch shape S in front.

    - `force` (S, 3) N and `moment` (S, 3) N m: the estimated tip wrench, world frame, *in addition
      to* the known `loads` (the moment is zero when it is not estimated).
    - `covariance` (S, K, K): covariance of the estimated unknowns (K = 3: force; K = 6: force then
      moment), N^2, N^2 m, N^2 m^2. Entries touched by an unobservable direction are +inf (diagonal)
      or NaN (off-diagonal). `information` (S, K, K): the Fisher information it inverts.
    - `observable` (S,) bool: every direction of the unknowns is seen by the measurement (or fixed
      by the prior). Where False, the estimate's components along the unobserved directions stay at
      the prior mean (zero without a prior) and their variance is infinite. `unobserved` (S, K, K):
      the projector onto those directions (zero where all are observed). Example: from the tip
      position alone, an axial tip force on a nearly straight robot only scales the deflection, as a
      change of the lateral force would; that direction (mostly axial) is unobserved.
    - `chi_squared` (S,): sum of squared whitened measurement residuals at the estimate (about
      `degrees_of_freedom` = measured components - observed unknowns, when the noise model holds and
      that is > 0; 0 for an exactly determined fit such as a force from a position).
    - `equilibrium`: the equilibrium under known loads + estimate (tip samples).
    - `converged` (S,) bool: the fit converged and its equilibrium is converged and stable.
      `stable` (S,) bool: that equilibrium passes the conjugate-point test. `num_steps` (S,) int:
      Levenberg-Marquardt iterations.
    """

    force: Float[Array, "*S 3"]
    moment: Float[Array, "*S 3"]
    covariance: Float[Array, "*S K K"]
    information: Float[Array, "*S K K"]
    observable: Bool[Array, "*S"]
    unobserved: Float[Array, "*S K K"]
    chi_squared: Float[Array, "*S"]
    degrees_of_freedom: Int[Array, "*S"]
    equilibrium: Equilibrium
    converged: Bool[Array, "*S"]
    stable: Bool[Array, "*S"]
    num_steps: Int[Array, "*S"]


class _Measurement(eqx.Module):
    """What is known per element (flattened batch)."""

    position: Array  # (3,) m
    rotation: Array | None  # (3, 3) or None
    start: Array  # (N + 2,) N m: the stable equilibrium under the known loads (NaN: none, zero guess)


class _Model(eqx.Module):
    """What is the same for every element."""

    position_weight: Array  # (3,) 1/m
    rotation_weight: Array | None  # (3,) 1/rad
    prior_mean: Array  # (K,)
    # (K, K): L^T with L L^T = prior covariance^-1; zeros without a prior (rows that add nothing, so
    # that a fit with and one without a prior are one compiled program)
    prior_sqrt_information: Array
    scale: Array  # (K,) N, N m: the size of a unit step of the fitted unknowns
    search_solver: ShootingSolver  # stability off: every solve (the final equilibrium is tested once)
    optimizer: optx.AbstractLeastSquaresSolver
    max_steps: int = eqx.field(static=True)


def _rotation_error(model_rotation, measured_rotation):
    """Small rotation vector (world frame, rad) of model R relative to measured R_m: vee of the skew
    part of R R_m^T (sin(angle) times the axis; the rotation vector to first order)."""
    return skew_vee(model_rotation @ measured_rotation.T)


def _search_root(robot, joints, loads, wrench, base_wrench, guess, solver) -> tuple[Equilibrium, Array, Array, Array]:
    """The equilibrium under loads + tip `wrench`, searched from `guess` (the root under loads +
    `base_wrench`), no derivatives. Returns it, whether the search converged, and a root (N m) with
    the wrench it belongs to for implicit derivatives: where the search failed, `guess` under
    `base_wrench` (a true root, so that the derivatives stay finite; the caller masks them)."""
    found = search_from_guess(robot, joints, with_tip_wrench(loads, wrench), solver, guess, "tip",
                              stabilise=False, checked=True)
    ok = found.converged & jnp.all(jnp.isfinite(found.shooting_unknowns))
    return found, ok, jnp.where(ok, found.shooting_unknowns, guess), jnp.where(ok, wrench, base_wrench)


class _Trial(eqx.Module):
    """One element's data for the fit's trial solves (`_trial_pose`)."""

    robot: Robot
    joints: Joints
    loads: Loads
    base_wrench: Array
    guess: Array
    solver: ShootingSolver


@eqx.filter_custom_jvp
def _trial_pose(wrench, trial: _Trial):
    """Tip position and rotation under loads + `wrench` (NaN where the solve failed)."""
    eq, ok, _, _ = _search_root(trial.robot, trial.joints, trial.loads, wrench, trial.base_wrench, trial.guess,
                                trial.solver)
    return jnp.where(ok, eq.tip_position, jnp.nan), jnp.where(ok, eq.tip_rotation, jnp.nan)


@_trial_pose.def_jvp
def _trial_pose_jvp(primals, tangents):
    # the Jacobian is formed here with jacfwd (K tangents through the implicit solve), so that the
    # least-squares solver's linearisation, which optimistix's Levenberg-Marquardt transposes, is a
    # matrix product
    wrench, trial = primals
    dw = tangents[0]
    _, ok, root, used = _search_root(trial.robot, trial.joints, trial.loads, wrench, trial.base_wrench, trial.guess,
                                     trial.solver)
    position, rotation, d_position, d_rotation = wrench_derivatives(trial.robot, trial.joints, trial.loads, root,
                                                                    used, trial.solver)
    primal = jnp.where(ok, position, jnp.nan), jnp.where(ok, rotation, jnp.nan)
    if dw is None:
        return primal, jax.tree_util.tree_map(jnp.zeros_like, primal)
    d_position = jnp.where(ok & jnp.isfinite(d_position), d_position, 0.0)
    d_rotation = jnp.where(ok & jnp.isfinite(d_rotation), d_rotation, 0.0)
    return primal, (d_position @ dw, d_rotation @ dw)


def _whitened_residual(position, rotation, measurement: _Measurement, model: _Model):
    parts = [model.position_weight * (position - measurement.position)]
    if measurement.rotation is not None:
        parts.append(model.rotation_weight * _rotation_error(rotation, measurement.rotation))
    return jnp.concatenate(parts)


def _estimate_one(robot: Robot, joints: Joints, loads: Loads, measurement: _Measurement, model: _Model):
    # no stable start (the solve under the known loads failed): from no base moments; the fit's
    # failed trial solves then fall back on a non-root, and `converged` ends up False
    guess = jnp.where(jnp.all(jnp.isfinite(measurement.start)), measurement.start, 0.0)

    def wrench(y):
        return model.prior_mean + model.scale * y

    def plausible(y):
        return jnp.max(jnp.abs(y)) <= _LARGEST_WRENCH

    trial = _Trial(robot, joints, loads, model.prior_mean, guess, model.search_solver)

    def residual(y, _):
        w = jnp.where(plausible(y), wrench(y), model.prior_mean)
        r = _whitened_residual(*_trial_pose(w, trial), measurement, model)
        r = jnp.where(plausible(y) & jnp.all(jnp.isfinite(r)), r, _FAILED_RESIDUAL)
        return jnp.concatenate([r, model.prior_sqrt_information @ (w - model.prior_mean)])

    y0 = jnp.zeros_like(model.scale)
    solution = optx.least_squares(residual, model.optimizer, y0, max_steps=model.max_steps, throw=False)
    estimate = jnp.where(plausible(solution.value), wrench(solution.value), model.prior_mean)

    # the equilibrium at the estimate, its stability, and d(tip pose) / d(wrench) there
    _, ok, root, used = _search_root(robot, joints, loads, estimate, model.prior_mean, guess, model.search_solver)
    eq = equilibrium_at_known_root(robot, joints, with_tip_wrench(loads, used), model.search_solver, root,
                                   "tip", checked=True)
    eq = with_stability_test(eq, robot, joints, with_tip_wrench(loads, used), model.search_solver)
    _, rotation, d_position, d_rotation = wrench_derivatives(robot, joints, loads, root, used, model.search_solver)
    d_phi = rotation_vector_rates(rotation, d_rotation)
    rows = [model.position_weight[:, None] * d_position]
    if measurement.rotation is not None:
        rows.append(model.rotation_weight[:, None] * d_phi)
    jacobian = jnp.concatenate(rows)  # whitened residual per wrench unit
    jacobian = jnp.where(jnp.isfinite(jacobian), jacobian, 0.0)
    information = jacobian.T @ jacobian + model.prior_sqrt_information.T @ model.prior_sqrt_information
    covariance, observed, unobserved = _covariance(information)
    measured_rank = _covariance(jacobian.T @ jacobian)[1]
    measured = _whitened_residual(eq.tip_position, eq.tip_rotation, measurement, model)
    fitted = ((solution.result == optx.RESULTS.successful) & ok & plausible(solution.value) & eq.converged & eq.stable
              & jnp.all(jnp.isfinite(measured)))
    degrees = measured.shape[0] - measured_rank
    return dict(wrench=estimate, covariance=covariance, information=information,
                observable=observed == model.scale.shape[0], unobserved=unobserved, chi_squared=jnp.sum(measured**2),
                degrees_of_freedom=jnp.maximum(degrees, 0), equilibrium=eq, converged=fitted,
                stable=eq.stable & ok, num_steps=solution.stats["num_steps"])


def _covariance(information):
    """Inverse of the symmetric `information` over its observed eigen-directions, with +inf variance
    (NaN covariance off the diagonal) on the components an unobserved direction touches; the number
    of observed directions; the projector onto the unobserved ones."""
    eigenvalues, vectors = jnp.linalg.eigh(information)
    observed = eigenvalues > _OBSERVABLE_RCOND * jnp.maximum(jnp.max(eigenvalues), jnp.finfo(eigenvalues.dtype).tiny)
    inverse = jnp.where(observed, 1.0 / jnp.where(observed, eigenvalues, 1.0), 0.0)
    covariance = (vectors * inverse) @ vectors.T
    unobserved = (vectors * jnp.where(observed, 0.0, 1.0)) @ vectors.T  # projector onto them
    touched = jnp.abs(unobserved) > 1e-12
    blind = jnp.where(jnp.eye(information.shape[0], dtype=bool), jnp.inf, jnp.nan)
    return jnp.where(touched, blind, covariance), jnp.sum(observed), unobserved


@eqx.filter_jit
def _estimate_batch(robot, joints, loads, measurement, model):
    return jax.vmap(lambda j, lo, m: _estimate_one(robot, j, lo, m, model))(joints, loads, measurement)


def _std(value, name: str, dtype) -> Array:
    array = np.broadcast_to(np.asarray(value, dtype=float), (3,)) if np.ndim(value) <= 1 else None
    if array is None or not np.all(np.isfinite(array)) or np.any(array <= 0):
        raise ValueError(f"{name}: expected a positive scalar or (3,) array, got {value!r}")
    return jnp.asarray(1.0 / array, dtype)


def _prior(prior, size: int, dtype):
    """The prior's mean (K,) and square-root information L^T (K, K); without a prior zeros of both."""
    if prior is None:
        return jnp.zeros(size, dtype), jnp.zeros((size, size), dtype)
    try:
        mean, covariance = prior
    except (TypeError, ValueError) as error:
        raise ValueError("prior: expected (mean, covariance)") from error
    mean = np.asarray(mean, dtype=float)
    covariance = np.asarray(covariance, dtype=float)
    if mean.shape != (size,) or covariance.shape != (size, size):
        raise ValueError(f"prior: expected mean ({size},) and covariance ({size}, {size}) for the "
                         f"{'force and moment' if size == 6 else 'force'}, got {mean.shape} and {covariance.shape}")
    if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(covariance))):
        raise ValueError("prior: mean and covariance must be finite")
    try:
        root = np.linalg.cholesky(np.linalg.inv(0.5 * (covariance + covariance.T)))
    except np.linalg.LinAlgError as error:
        raise ValueError("prior: the covariance must be symmetric positive definite") from error
    return jnp.asarray(mean, dtype), jnp.asarray(root.T, dtype)


def estimate_tip_force(
    robot: Robot,
    joints: Joints,
    measured_tip_position,
    loads: Loads | None = None,
    *,
    measured_tip_rotation=None,
    position_std=5e-5,
    rotation_std=None,
    estimate_moment: bool | None = None,
    prior=None,
    solver: ShootingSolver = ShootingSolver(),
    optimizer: optx.AbstractLeastSquaresSolver = optx.LevenbergMarquardt(rtol=1e-8, atol=1e-8),
    max_steps: int = 64,
    chunk_size: int | None = None,
    progress: bool = False,
    devices=None,
) -> ForceEstimate:
    """Estimate the tip wrench acting on `robot` at `joints` from a measured tip pose.

    **Arguments:**
    - `joints` (S_j + (N,)), `measured_tip_position` (S_p + (3,), m, world frame) and
      `measured_tip_rotation` (S_r + (3, 3), tip frame columns in world, optional) broadcast to the
      batch shape S, together with the batch dimensions of `loads`.
    - `loads`: the loads known to act (gravity, a tool's weight, ...), world frame; the estimate is
      the tip wrench in addition to them.
    - `position_std` (m, scalar or (3,)) and `rotation_std` (rad, scalar or (3,); needed with a
      measured rotation): standard deviations of independent Gaussian measurement noise.
    - `estimate_moment`: also estimate the tip moment (default: when the rotation is measured;
      without a rotation it needs a `prior`, else three positions cannot fix six unknowns).
    - `prior`: optional Gaussian prior `(mean, covariance)` on the unknowns (force (3,), or force
      and moment (6,); N and N m).
    - `solver`: the shooting solver; the starting equilibria use its stability setting (default
      "ensure": stable), the fit's trial solves skip the test, the final one is tested.
    - `optimizer`, `max_steps`: the least-squares solver and its iteration limit.
    - `chunk_size`, `progress`, `devices`: as in `ctr.sweep` (in a job of several processes, every
      process calls this with the same arguments, each solves the shards of its own devices and
      returns the whole result).

    **Returns:** a `ForceEstimate` (`force`, `moment`, `covariance`, `observable`, `converged`, ...).
    """
    loads = Loads() if loads is None else loads
    dtype = jnp.result_type(float)
    position = as_float_array(measured_tip_position, "measured_tip_position")
    if position.shape[-1:] != (3,):
        raise ValueError(f"measured_tip_position: expected shape (..., 3), got {position.shape}")
    if not bool(jnp.all(jnp.isfinite(position))):
        raise ValueError("measured_tip_position: must be finite (no NaN or infinity)")
    rotation = None
    if measured_tip_rotation is not None:
        rotation = as_float_array(measured_tip_rotation, "measured_tip_rotation")
        require_rotations(rotation, "measured_tip_rotation")
        if rotation_std is None:
            raise ValueError("rotation_std: needed with measured_tip_rotation (rad)")
    if estimate_moment is None:
        estimate_moment = rotation is not None
    if estimate_moment and rotation is None and prior is None:
        raise ValueError("estimate_moment: a tip moment cannot be estimated from the tip position alone; "
                         "give measured_tip_rotation or a prior")
    size = 6 if estimate_moment else 3
    prior_mean, prior_root = _prior(prior, size, dtype)
    if max_steps < 1:
        raise ValueError(f"max_steps: must be >= 1, got {max_steps}")
    position_weight = _std(position_std, "position_std", dtype)
    rotation_weight = None if rotation is None else _std(rotation_std, "rotation_std", dtype)

    batch_shape = tuple(np.broadcast_shapes(joint_batch_shape(joints), load_batch_shape(loads), position.shape[:-1],
                                            () if rotation is None else rotation.shape[:-2]))
    total = math.prod(batch_shape)
    if total == 0:
        raise ValueError("estimate_tip_force: the batch is empty")
    flat_joints = flatten_joints(joints, batch_shape)
    flat_loads = flatten_loads(loads, batch_shape)
    # the starting equilibria: stable shapes under the known loads (and the prior mean wrench)
    base = sweep(robot, flat_joints, jax.vmap(with_tip_wrench, in_axes=(0, None))(flat_loads, prior_mean),
                 solver=solver, chunk_size=chunk_size, progress=progress, samples="tip", devices=devices)
    valid = np.asarray(base.valid)
    stand_in = np.where(valid, np.arange(total), np.flatnonzero(valid)[0])
    flat_joints, flat_loads = jax.tree_util.tree_map(lambda x: x[stand_in], (flat_joints, flat_loads))
    measurement = _Measurement(
        position=jnp.broadcast_to(position, batch_shape + (3,)).reshape(total, 3)[stand_in],
        rotation=None if rotation is None else jnp.broadcast_to(rotation, batch_shape + (3, 3)).reshape(total, 3, 3)[
            stand_in],
        start=jnp.asarray(base.equilibrium.shooting_unknowns)[stand_in])

    stiffness = float(jnp.max(robot.bending_stiffness))
    length = float(jnp.max(robot.lengths))
    scale = jnp.asarray([stiffness / length**2] * 3 + [stiffness / length] * (size - 3), dtype)
    model = _Model(position_weight=position_weight, rotation_weight=rotation_weight,
                   prior_mean=prior_mean, prior_sqrt_information=prior_root, scale=scale,
                   # vmapped (`_estimate_batch`): the flat state layout (`ShootingSolver.for_batches`)
                   search_solver=dataclasses.replace(solver, stability="off").for_batches(),
                   optimizer=optimizer, max_steps=max_steps)
    sharding, num_devices = batch_sharding(devices)
    chunk = multiple_of(batch_size(total, chunk_size or 1024), num_devices)
    out = chunked(lambda j, lo, m: _estimate_batch(robot, j, lo, m, model), (flat_joints, flat_loads, measurement),
                  total, chunk, sharding, lambda n: None)
    out = blank_invalid(out, ~valid)
    out = jax.tree_util.tree_map(lambda x: jnp.asarray(x).reshape(batch_shape + x.shape[1:]), out)
    wrench = out.pop("wrench")
    moment = wrench[..., 3:] if size == 6 else jnp.zeros_like(wrench)
    return ForceEstimate(force=wrench[..., :3], moment=moment, **out)

