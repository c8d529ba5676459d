"""Calibration: fit robot parameters (and a tracker registration) to measured tip positions.

A nonlinear least-squares problem over M measured configurations,

    minimise  sum_k w_k |R_s(k) p_k(theta) + t_s(k) - m_k|^2,

where p_k(theta) is the model's tip position (robot/world frame; or a point fixed in the tip frame,
`"tip_offset"`) at joints q_k for robot parameters theta, m_k the measured tip position (measurement
frame), and (R_s, t_s) the rigid registration robot frame -> measurement frame of measurement k's
session s(k) (identity when `registration=False`). It is
solved with optimistix (Levenberg-Marquardt by default). The Jacobian of the tip positions with
respect to the robot parameters comes from `ctr.solve`'s implicit differentiation (`jax.jacfwd`
through the shooting solve, vmapped over the M configurations); it is formed once per iteration and
reused for every column the least-squares solver asks for, so registration parameters cost no
extra solves.

Parameters are kept physical: curvature scales, bending stiffnesses, torsion ratios, curved
lengths and rotation gains are fitted as logarithms (of their ratio to the starting value). Units: SI
(m, rad, N m^2, 1/m, kg); internally lengths are scaled to mm and the tip mass to grams so that the
iteration is well conditioned.

One module for one least-squares problem: the parameter names and their transforms, the residual,
the fit and the covariance summary share the private problem and data records; split, they would
pass those between modules.
"""

from __future__ import annotations

from collections.abc import Sequence
from functools import partial

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import Array, Bool, Float, Int

from .._batch._batching import flatten_loads
from .._configuration import configuration_flags, first_broken_rule
from .._joints import Joints
from .._loads import Loads
from .._robot import Robot
from .._rod._problem import shooting_problem, tip_pose_derivatives
from .._rotation import rotation_from_vector
from .._shooting._settings import ShootingSolver
from .._shooting._solve import search_from_guess
from .._validation import split_parameter_name, tube_groups

#: Robot parameters `calibrate` can fit, per tube (`"name"`: every tube, `"name[i]"`: tube i only,
#: `"name[i,j]"`: one parameter shared by tubes i and j).
TUBE_PARAMETERS = ("curvature", "bending_stiffness", "torsion_ratio", "curved_length",
                   "translation_offset", "rotation_offset", "rotation_gain", "tip_offset")
#: Fit name for the direction of gravity in the robot frame (needs `gravity=`): 2 parameters.
GRAVITY_DIRECTION = "gravity_direction"
#: Fit name for a point mass at the robot tip (e.g. a tracked tool; needs `gravity=`): 1 parameter, kg.
TIP_MASS = "tip_mass"
_LOG_PARAMETERS = ("curvature", "bending_stiffness", "torsion_ratio", "curved_length")
_LOG_JOINT_PARAMETERS = ("rotation_gain",)  # fitted as logs, like _LOG_PARAMETERS, but act on the joints
_TIP_OFFSET = ("tip_offset_x", "tip_offset_y", "tip_offset_z")  # internal kinds, one per component
_LENGTH_PARAMETERS = ("translation_offset",) + _TIP_OFFSET
_LENGTH_UNIT = 1e-3  # m: internal unit of lengths (residuals, offsets, registration translations)
_MASS_UNIT = 1e-3  # kg: internal unit of the tip mass
_NOT_CONVERGED_RESIDUAL = 1e3  # internal units (1 m): residual of a measurement whose solve failed


class Calibration(eqx.Module):
    """Result of `calibrate`. Frames: "robot" is ctr_jax's world frame (origin at the base, z along the
    base tangent); "measurement" is the frame of `measured_tip_positions`. Units: SI.

    **Fields:**
    - `robot`: the fitted `ctr.Robot`.
    - `parameters`: fitted (or, where not fitted, starting) values by name: `curvature` (N,) 1/m (of
      each tube's distal precurvature section), `bending_stiffness`, `torsional_stiffness` (N,) N m^2,
      `torsion_ratio` (N,) GJ/EI, `curved_length` (N,) m (length of the distal section),
      `translation_offset` (N,) m and `rotation_offset` (N,) rad (added to every measurement's joints),
      `rotation_gain` (N,) (every measurement's rotation alpha_i is used as gain_i alpha_i + offset_i),
      `tip_offset` (N, 3) m (row i: the measured point in the tip frame of tube i, `Equilibrium.tip_rotation`,
      for the joint groups whose innermost tube is tube i),
      `gravity` (3,) m/s^2 in the robot frame and `tip_mass` () kg, the point mass at the tip (both only
      when `gravity=` was given).
    - `standard_errors`: one-sigma uncertainties of the same entries from `covariance` (0 where not
      fitted), plus `registration_rotation` (S, 3) rad (rotation vector) and `registration_translation`
      (S, 3) m.
    - `registration_rotation` (S, 3, 3), `registration_translation` (S, 3) m: p_measurement =
      R_s p_robot + t_s for session s (identity and zero when not fitted).
    - `predictions` (M, 3) m: the model's tip positions in the measurement frame.
    - `residuals` (M, 3) m: predictions minus measurements (NaN where the solve failed).
    - `rms` m: sqrt(mean_k |residual_k|^2) (unweighted, over the measurements whose solve converged);
      `max_error` m: max_k |residual_k|; `session_rms` (S,) m: the RMS per session.
    - `parameter_names`: names of the entries of the least-squares vector, in `covariance` order, e.g.
      `"log curvature[1]"`, `"translation_offset[0]"` (m), `"registration[2].rotation[0]"` (rad),
      `"registration[2].translation[1]"` (m); log entries are natural logarithms of the ratio to the
      starting value (so their variance is a relative variance).
    - `covariance` (P, P): sigma^2 (J^T W J)^-1 over those entries (units as named), with J the
      Jacobian of the residuals at the solution and sigma^2 = sum_k w_k |r_k|^2 / (3M - P) the residual
      variance (pseudo-inverse where J^T W J is singular).
    - `solve_converged` (M,) bool: the equilibrium solve converged at the fitted parameters (on a
      stable equilibrium, with the solver's default `stability="ensure"`).
    - `used` (M,) bool: the measurement entered the fit (its solve converged at the starting values;
      those that did not are left out, whatever their weight).
    - `converged` bool: the least-squares solve converged and so did the equilibrium solve of every
      measurement used.
    - `result`: the optimistix result code; `num_steps`: least-squares iterations.
    """

    robot: Robot
    parameters: dict[str, Array]
    standard_errors: dict[str, Array]
    registration_rotation: Float[Array, "S 3 3"]
    registration_translation: Float[Array, "S 3"]
    predictions: Float[Array, "M 3"]
    residuals: Float[Array, "M 3"]
    rms: Float[Array, ""]
    max_error: Float[Array, ""]
    session_rms: Float[Array, " S"]
    covariance: Float[Array, "P P"]
    solve_converged: Bool[Array, " M"]
    used: Bool[Array, " M"]
    converged: Bool[Array, ""]
    result: optx.RESULTS
    num_steps: Int[Array, ""]
    parameter_names: tuple[str, ...] = eqx.field(static=True)


# ---------------------------------------------------------------------------------------------------
# the parameter vector


class _Spec(eqx.Module):
    """Which robot parameters are fitted: (kind, tubes) in vector order; one entry is one parameter,
    shared by the tubes listed (for gravity_direction, tubes is the component: (0,) or (1,))."""

    entries: tuple[tuple[str, tuple[int, ...]], ...] = eqx.field(static=True)

    @property
    def size(self) -> int:
        return len(self.entries)

    def names(self) -> tuple[str, ...]:
        names = []
        for kind, tubes in self.entries:
            index = ",".join(str(t) for t in tubes)
            if kind == GRAVITY_DIRECTION:
                names.append(f"{GRAVITY_DIRECTION}[{index}] (rad)")
            elif kind == TIP_MASS:
                names.append(f"{TIP_MASS} (kg)")
            else:
                log = kind in _LOG_PARAMETERS + _LOG_JOINT_PARAMETERS
                names.append(f"{'log ' if log else ''}{kind}[{index}]")
        return tuple(names)


def _parse_fit(fit: Sequence[str], robot: Robot, has_gravity: bool) -> _Spec:
    if isinstance(fit, str):
        fit = (fit,)
    n = robot.num_tubes
    entries = []
    for item in fit:
        kind, index = split_parameter_name(item)
        if kind == GRAVITY_DIRECTION and index is None:
            if not has_gravity:
                raise ValueError(f"fit: {GRAVITY_DIRECTION!r} needs gravity= (the starting acceleration)")
            entries += [(GRAVITY_DIRECTION, (0,)), (GRAVITY_DIRECTION, (1,))]
            continue
        if kind == TIP_MASS and index is None:
            if not has_gravity:
                raise ValueError(f"fit: {TIP_MASS!r} needs gravity= (its weight is tip_mass * gravity)")
            entries.append((TIP_MASS, (0,)))
            continue
        if kind in (GRAVITY_DIRECTION, TIP_MASS):
            raise ValueError(f"fit: {item!r}: {kind!r} takes no tube index (it is not a per-tube parameter)")
        if kind not in TUBE_PARAMETERS + _TIP_OFFSET:
            raise ValueError(f"fit: unknown parameter {item!r}; expected one of {TUBE_PARAMETERS + _TIP_OFFSET} "
                             f"(optionally "
                             f"with tube indices, e.g. 'curvature[1]', 'torsion_ratio[0,1,2]') or "
                             f"{GRAVITY_DIRECTION!r} or {TIP_MASS!r}")
        for tubes in tube_groups(index, n, "fit", item):
            entries += [(k, tubes) for k in (_TIP_OFFSET if kind == "tip_offset" else (kind,))]
    fitted = [(kind, tube) for kind, tubes in entries for tube in tubes]
    if len(set(fitted)) != len(fitted):
        raise ValueError(f"fit: a parameter is named twice in {tuple(fit)}")
    for kind, tube in fitted:
        if kind == "curvature" and not np.any(np.asarray(robot.tubes[tube].section_curvatures) != 0):
            raise ValueError(f"fit: 'curvature[{tube}]' scales the tube's precurvature, which is zero")
        if kind == "curved_length" and robot.tubes[tube].section_starts.shape[0] < 2:
            raise ValueError(f"fit: 'curved_length[{tube}]' needs a tube with a straight and a curved section")
    return _Spec(tuple(entries))


def _per_tube(z, spec: _Spec, kind: str, n: int):
    """(N,) internal values of `kind` (0 where not fitted)."""
    values = jnp.zeros(n, z.dtype)
    for index, (k, tubes) in enumerate(spec.entries):
        if k == kind:
            values = values.at[jnp.array(tubes)].set(z[index])
    return values


class _Values(eqx.Module):
    """What a parameter vector z means: the robot, joint offsets (N,) (m, rad) added to every
    measurement's joints, the tool offsets (N, 3) m (tip frame of tube i when tube i is the innermost
    tube of a group), the gravity tilt angles (2,) rad and the fitted change of the tip mass, kg."""

    robot: Robot
    translation_offset: Array
    rotation_offset: Array
    rotation_gain: Array
    tip_offset: Array
    gravity_angles: Array
    tip_mass: Array


def _apply(z, spec: _Spec, robot: Robot) -> _Values:
    n = robot.num_tubes
    log_curvature, log_stiffness, log_ratio, log_curved = (
        _per_tube(z, spec, kind, n) for kind in _LOG_PARAMETERS)
    fitted_kinds = {kind for kind, _ in spec.entries}
    tubes = []
    for i, tube in enumerate(robot.tubes):
        ei = tube.bending_stiffness * jnp.exp(log_stiffness[i])
        gj = tube.torsional_stiffness * jnp.exp(log_stiffness[i] + log_ratio[i])
        new = eqx.tree_at(
            lambda t: (t.section_curvatures, t.bending_stiffness, t.torsional_stiffness), tube,
            (tube.section_curvatures * jnp.exp(log_curvature[i]), ei, gj))
        if "curved_length" in fitted_kinds:
            curved = (tube.length - tube.section_starts[-1]) * jnp.exp(log_curved[i])
            new = eqx.tree_at(lambda t: t.section_starts, new,
                              tube.section_starts.at[-1].set(tube.length - curved))
        tubes.append(new)
    gravity_angles = jnp.stack([z[i] for i, (k, _) in enumerate(spec.entries) if k == GRAVITY_DIRECTION]
                               or [jnp.zeros((), z.dtype)] * 2)
    return _Values(
        robot=Robot(tubes),
        translation_offset=_per_tube(z, spec, "translation_offset", n) * _LENGTH_UNIT,
        rotation_offset=_per_tube(z, spec, "rotation_offset", n),
        rotation_gain=jnp.exp(_per_tube(z, spec, "rotation_gain", n)),
        tip_offset=jnp.stack([_per_tube(z, spec, k, n) for k in _TIP_OFFSET], axis=1) * _LENGTH_UNIT,
        gravity_angles=gravity_angles,
        tip_mass=sum((z[i] for i, (k, _) in enumerate(spec.entries) if k == TIP_MASS),
                     jnp.zeros((), z.dtype)) * _MASS_UNIT,
    )


def _gravity(g0, angles):
    """g0 rotated by the small rotation angles[0] e1 + angles[1] e2, with e1, e2 orthogonal to g0."""
    direction = g0 / jnp.linalg.norm(g0)
    helper = jnp.where(jnp.abs(direction[0]) < 0.9, jnp.array([1.0, 0.0, 0.0], g0.dtype),
                       jnp.array([0.0, 1.0, 0.0], g0.dtype))
    e1 = jnp.cross(direction, helper)
    e1 = e1 / jnp.linalg.norm(e1)
    e2 = jnp.cross(direction, e1)
    return rotation_from_vector(angles[0] * e1 + angles[1] * e2) @ g0


# ---------------------------------------------------------------------------------------------------
# the model


class _Group(eqx.Module):
    """Measurements solved with the robot's `num_tubes` outermost tubes."""

    joints: Joints  # arrays (M_g, N_g)
    loads: Loads
    loads_batched: bool = eqx.field(static=True)
    num_tubes: int = eqx.field(static=True)


class _Problem(eqx.Module):
    robot: Robot
    groups: tuple[_Group, ...]
    gravity: Array | None  # (3,) m/s^2, robot frame, or None
    spec: _Spec
    solver: ShootingSolver
    guesses: tuple[Array, ...]  # per group (M_g, N_g + 2) N m: where each solve starts (NaN: default guess)
    excluded: tuple[Array, ...]  # per group (M_g,) bool: measurements left out (solved in-plane, NaN out)
    tip_offset: Array  # (N, 3) m: starting tool offsets, to which the fitted ones are added
    tip_mass: Array  # () kg: starting tip mass, to which the fitted change is added


def _with_starts(problem: _Problem, guesses, excluded) -> _Problem:
    return eqx.tree_at(lambda p: (p.guesses, p.excluded), problem, (tuple(guesses), tuple(excluded)))


def _starting(problem: _Problem, guesses) -> _Problem:
    """The problem with every solve started from `guesses` (None: `ctr.solve`'s default guess; else one
    array (M_g, N_g + 2) N m per group, or one array for a single group; NaN rows: the default guess),
    none excluded."""
    dtype = problem.robot.lengths.dtype
    shapes = [(g.joints.translation.shape[0], g.num_tubes + 2) for g in problem.groups]
    if guesses is None:
        guesses = [jnp.full(shape, jnp.nan, dtype) for shape in shapes]
    else:
        if not isinstance(guesses, (list, tuple)):
            guesses = [guesses]
        guesses = [jnp.asarray(g, dtype) for g in guesses]
        if [g.shape for g in guesses] != shapes:
            raise ValueError(f"guesses: expected arrays of shapes {shapes} (one per joint group: M_g "
                             f"configurations, N_g + 2 shooting unknowns), got {[g.shape for g in guesses]}")
    return _with_starts(problem, guesses, [jnp.zeros(shape[0], bool) for shape in shapes])


def _measurement_inputs(z, problem: _Problem, num_tubes: int, joints: Joints, loads: Loads, guess, excluded):
    """What one measurement's solve takes at parameters z: (robot, joints, loads, guess, excluded, tool),
    tool (3,) m being the tip offset in the tip frame.

    An excluded measurement is solved at its translations with every tube's curvature plane aligned
    (absolute rotations 0) and no load, from the zero guess: that torsion-free planar state is an exact
    equilibrium whatever the parameters, so the solve converges at once and derivatives stay finite (a
    NaN equilibrium would make the fit's derivatives NaN). A trial translation offset may break the
    nesting order (e.g. flush tube ends): such a measurement is excluded too (it fails: large residual,
    the step is rejected) instead of raising."""
    values = _apply(z, problem.spec, problem.robot)
    n = num_tubes
    robot = Robot(values.robot.tubes[:n])
    shifted = joints.translation + values.translation_offset[:n]
    valid = jnp.all(configuration_flags(robot, Joints(shifted, joints.rotation), loads))
    excluded = excluded | ~valid
    rotation = jnp.where(excluded, jnp.zeros_like(joints.rotation),
                         values.rotation_gain[:n] * joints.rotation + values.rotation_offset[:n])
    joints = Joints(jnp.where(valid, shifted, joints.translation), rotation)
    if problem.gravity is not None:
        gravity = _gravity(problem.gravity, values.gravity_angles)
        weight = robot.linear_density[:, None] * gravity[None, :]
        extra = weight if loads.tube_distributed_force is None else loads.tube_distributed_force + weight
        loads = eqx.tree_at(lambda x: x.tube_distributed_force, loads, extra, is_leaf=lambda x: x is None)
        tip_weight = (problem.tip_mass + values.tip_mass) * gravity
        loads = eqx.tree_at(lambda x: x.tip_force, loads, loads.tip_force + tip_weight)
    loads = jax.tree.map(lambda x: jnp.where(excluded, jnp.zeros_like(x), x), loads)
    guess = jnp.where(excluded, jnp.zeros_like(guess), guess)
    return robot, joints, loads, guess, excluded, problem.tip_offset[n - 1] + values.tip_offset[n - 1]


def _per_measurement(problem: _Problem, fn):
    """fn(group, joints, loads, guess, excluded) over every measurement (vmapped per group), as a list
    per group."""
    results = []
    for group, guesses, excluded in zip(problem.groups, problem.guesses, problem.excluded):
        in_axes = (0, 0 if group.loads_batched else None, 0, 0)
        results.append(jax.vmap(partial(fn, group), in_axes=in_axes)(group.joints, group.loads, guesses, excluded))
    return results


@eqx.filter_jit
def _tip_positions_impl(z, problem: _Problem):
    """(M, 3) model tip positions (robot frame, m) and per group the shooting unknowns (M_g, N_g + 2) N m,
    both NaN where the solve did not converge or the measurement is excluded. (Jitted on its own so
    that its calls with the same structure share one compilation.)"""

    def one(group, joints, loads, guess, excluded):
        robot, joints, loads, guess, excluded, tool = _measurement_inputs(z, problem, group.num_tubes, joints,
                                                                          loads, guess, excluded)
        # checked=True: the joints are valid (or excluded and replaced by valid ones) by construction
        eq = search_from_guess(robot, joints, loads, problem.solver, guess, "tip",
                               stabilise=problem.solver.stability == "ensure", checked=True)
        # a prediction is the robot's shape only if it is stable (with the default "ensure" the
        # solve has descended to a stable equilibrium where it could; what is left is a failure)
        ok = eq.converged & ~excluded & (eq.stable if problem.solver.stability == "ensure" else True)
        return (jnp.where(ok, eq.tip_position + eq.tip_rotation @ tool, jnp.nan),
                jnp.where(ok, jax.lax.stop_gradient(eq.shooting_unknowns), jnp.nan))

    results = _per_measurement(problem, one)
    return jnp.concatenate([tips for tips, _ in results], axis=0), tuple(unknowns for _, unknowns in results)


@eqx.filter_jit
def _tip_jacobian(z, problem: _Problem, unknowns):
    """(M, 3, P) derivatives of the model tips at the roots `unknowns` (per group, N m; NaN: the solve
    failed there, derivative 0), by the implicit function theorem (`tip_pose_derivatives`: no search,
    stability test or descent in this program; jitted for calls outside the fit's program)."""
    solver = problem.solver
    problem = _with_starts(problem, unknowns, [jnp.any(~jnp.isfinite(u), axis=1) for u in unknowns])

    def one(group, joints, loads, root, failed):
        def inputs(x):
            return _measurement_inputs(x, problem, group.num_tubes, joints, loads, root, failed)

        _, _, _, root, excluded, tool = inputs(z)
        _, rotation, d_position, d_rotation = tip_pose_derivatives(
            root, z, lambda x: shooting_problem(*inputs(x)[:3], solver.num_steps), solver.integrator)
        d_tool = jax.jacfwd(lambda x: inputs(x)[5])(z)
        d_tip = d_position + jnp.einsum("ijk,j->ik", d_rotation, tool) + rotation @ d_tool
        return jnp.where(excluded | ~jnp.isfinite(d_tip), 0.0, d_tip)

    return jnp.concatenate(_per_measurement(problem, one), axis=0)


@eqx.filter_custom_jvp
def _tip_positions(z, problem):
    return _tip_positions_impl(z, problem)[0]


@_tip_positions.def_jvp
def _tip_positions_jvp(primals, tangents):
    # The Jacobian (M, 3, P) is formed here, at the first solve's equilibria. It depends on the primal
    # only, so `jax.linearize` (used by optimistix) computes it once per iteration and every
    # Jacobian-vector product after that is a matrix product. The tangent of `problem` (data, not
    # parameters) is ignored.
    z, problem = primals
    dz = tangents[0]
    tips, unknowns = _tip_positions_impl(z, problem)
    if dz is None:
        return tips, jnp.zeros_like(tips)
    return tips, _tip_jacobian(z, problem, unknowns) @ dz


def _model_tips(z, problem: _Problem):
    if problem.spec.size == 0:  # nothing robot-side to fit: the tips are data
        return jax.lax.stop_gradient(_tip_positions_impl(z, problem)[0])
    return _tip_positions(z, problem)


# ---------------------------------------------------------------------------------------------------
# registration


def _kabsch(points, targets, weights):
    """Rotation R and translation t minimising sum_k w_k |R p_k + t - m_k|^2 (proper rotation)."""
    total = jnp.sum(weights)
    p_mean = weights @ points / total
    m_mean = weights @ targets / total
    covariance = ((points - p_mean) * weights[:, None]).T @ (targets - m_mean)
    u, _, vt = jnp.linalg.svd(covariance)
    sign = jnp.sign(jnp.linalg.det(vt.T @ u.T))
    d = jnp.diag(jnp.stack([jnp.ones_like(sign), jnp.ones_like(sign), jnp.where(sign == 0, 1.0, sign)]))
    rotation = vt.T @ d @ u.T
    return rotation, m_mean - rotation @ p_mean


def _initial_registration(tips, measured, weights, labels, num_sessions):
    valid = jnp.all(jnp.isfinite(tips), axis=1)
    w = jnp.where(valid, jnp.mean(weights, axis=1), 0.0)
    safe_tips = jnp.where(valid[:, None], tips, 0.0)
    rotations, translations = [], []
    for s in range(num_sessions):
        rotation, translation = _kabsch(safe_tips, measured, jnp.where(labels == s, w, 0.0))
        rotations.append(rotation)
        translations.append(translation)
    return jnp.stack(rotations), jnp.stack(translations)


def _registration(y_registration, rotation0, translation0):
    """(S, 3, 3), (S, 3): exp(hat(w_s)) R0_s and t0_s + dt_s from the internal (S, 6) vector."""
    rotation = jax.vmap(rotation_from_vector)(y_registration[:, :3]) @ rotation0
    return rotation, translation0 + y_registration[:, 3:] * _LENGTH_UNIT


# ---------------------------------------------------------------------------------------------------
# the fit


class _Data(eqx.Module):
    problem: _Problem
    measured: Array  # (M, 3) m
    sqrt_weights: Array  # (M, 3)
    labels: Array  # (M,) int, 0..S-1
    rotation0: Array  # (S, 3, 3)
    translation0: Array  # (S, 3)
    registration: bool = eqx.field(static=True)


def _predict(y, data: _Data):
    """(M, 3) predicted tips in the measurement frame, m."""
    tips = _model_tips(y["robot"], data.problem)
    if data.registration:
        rotation, translation = _registration(y["registration"], data.rotation0, data.translation0)
    else:
        rotation, translation = data.rotation0, data.translation0
    return jnp.einsum("kij,kj->ki", rotation[data.labels], tips) + translation[data.labels]


def _residual(y, data: _Data):
    """Weighted residuals (M, 3) in mm, and the predictions (M, 3) m as auxiliary output. A measurement
    with positive weight whose solve failed gets a large constant residual (the step is rejected)."""
    predictions = _predict(y, data)
    residual = data.sqrt_weights * (predictions - data.measured) / _LENGTH_UNIT
    penalty = jnp.where(data.sqrt_weights > 0, _NOT_CONVERGED_RESIDUAL, 0.0)
    return jnp.where(jnp.isfinite(residual), residual, penalty), predictions


@eqx.filter_jit
def _fit(problem: _Problem, measured, sqrt_weights, labels, num_sessions: int, registration: bool,
         optimizer, max_steps: int):
    dtype = measured.dtype
    z0 = jnp.zeros(problem.spec.size, dtype)
    # every solve of the fit starts from the equilibrium at the starting parameters; measurements
    # whose solve fails there are left out of the fit (weight 0)
    tips0, unknowns0 = _tip_positions_impl(z0, problem)
    problem = _with_starts(problem, unknowns0, [jnp.any(~jnp.isfinite(u), axis=1) for u in unknowns0])
    usable = jnp.all(jnp.isfinite(tips0), axis=1)
    sqrt_weights = jnp.where(usable[:, None], sqrt_weights, 0.0)
    if registration:
        rotation0, translation0 = _initial_registration(tips0, measured, sqrt_weights**2, labels, num_sessions)
    else:
        rotation0 = jnp.broadcast_to(jnp.eye(3, dtype=dtype), (num_sessions, 3, 3))
        translation0 = jnp.zeros((num_sessions, 3), dtype)
    data = _Data(problem, measured, sqrt_weights, labels, rotation0, translation0, registration)
    y0 = {"robot": z0, "registration": jnp.zeros((num_sessions if registration else 0, 6), dtype)}
    solution = optx.least_squares(_residual, optimizer, y0, args=data, has_aux=True, max_steps=max_steps,
                                  throw=False)
    y, predictions = solution.value, solution.aux

    # covariance in natural units (log, m, rad) from the solver's own linearisation at the solution;
    # its input ordering is that of the flattened dict: "registration" (S, 6) before "robot"
    jacobian = solution.state.f_info.jac.as_matrix() * _LENGTH_UNIT  # d residual (m) / d internal
    jacobian = jacobian / _natural_scale(problem.spec, y0["registration"].shape[0])[None, :]
    residual = (sqrt_weights * (predictions - measured)).reshape(-1)  # m
    valid = jnp.isfinite(residual) & (sqrt_weights.reshape(-1) > 0)
    jacobian = jnp.where(valid[:, None], jacobian, 0.0)
    dof = jnp.maximum(jnp.sum(valid) - jacobian.shape[1], 1)
    sigma2 = jnp.sum(jnp.where(valid, residual, 0.0) ** 2) / dof
    covariance = sigma2 * jnp.linalg.pinv(jacobian.T @ jacobian, hermitian=True)
    rotation, translation = ((_registration(y["registration"], rotation0, translation0)) if registration
                             else (rotation0, translation0))
    return (y, solution.result, solution.stats["num_steps"], covariance, predictions, rotation, translation,
            usable)


def _natural_scale(spec: _Spec, num_registrations: int) -> np.ndarray:
    """Internal unit of every entry of the flattened vector (registration first), natural units."""
    registration_scale = np.tile([1.0, 1.0, 1.0, _LENGTH_UNIT, _LENGTH_UNIT, _LENGTH_UNIT], num_registrations)
    robot_scale = np.array([_LENGTH_UNIT if kind in _LENGTH_PARAMETERS else _MASS_UNIT if kind == TIP_MASS else 1.0
                            for kind, _ in spec.entries])
    return np.concatenate([registration_scale, robot_scale.reshape(-1)])


def _names(spec: _Spec, num_sessions: int, registration: bool) -> tuple[str, ...]:
    names = []
    if registration:
        for s in range(num_sessions):
            names += [f"registration[{s}].rotation[{i}]" for i in range(3)]
            names += [f"registration[{s}].translation[{i}]" for i in range(3)]
    return tuple(names) + spec.names()


def _groups(robot: Robot, joints, loads) -> tuple[_Group, ...]:
    joint_groups = [joints] if isinstance(joints, Joints) else list(joints)
    if isinstance(loads, Loads) or loads is None:
        load_groups = [loads] * len(joint_groups)
    else:
        load_groups = list(loads)
        if len(load_groups) != len(joint_groups):
            raise ValueError(f"loads: got {len(load_groups)} groups of loads for {len(joint_groups)} groups "
                             "of joints")
    groups = []
    for index, (group_joints, group_loads) in enumerate(zip(joint_groups, load_groups)):
        if not isinstance(group_joints, Joints):
            raise TypeError(f"joints[{index}]: expected a ctr.Joints, got {type(group_joints).__name__}")
        if group_joints.translation.ndim != 2:
            raise ValueError(f"joints[{index}]: expected arrays of shape (M, N), got "
                             f"{group_joints.translation.shape}")
        m, n = group_joints.translation.shape
        if not 1 <= n <= robot.num_tubes:
            raise ValueError(f"joints[{index}]: {n} tubes, but the robot has {robot.num_tubes}")
        group_loads = Loads() if group_loads is None else group_loads
        batched = group_loads.tip_force.ndim == 2
        if batched and group_loads.tip_force.shape[0] != m:
            raise ValueError(f"loads[{index}]: batched loads must have a leading axis of length M = {m}, got "
                             f"{group_loads.tip_force.shape[0]}")
        if batched:  # the fields given unbatched apply to every measurement
            group_loads = flatten_loads(group_loads, (m,))
        groups.append(_Group(group_joints, group_loads, batched, n))
    return tuple(groups)


def _check_configurations(robot: Robot, groups) -> None:
    """Raise a ValueError naming the first measurement whose joints or loads `ctr.solve` rejects."""
    for index, group in enumerate(groups):
        sub_robot = Robot(robot.tubes[: group.num_tubes])
        in_axes = (0, 0 if group.loads_batched else None)
        checks = jax.vmap(partial(configuration_flags, sub_robot), in_axes=in_axes)(group.joints, group.loads)
        failing = np.flatnonzero(~np.all(np.asarray(checks), axis=1))
        if failing.size:
            k = int(failing[0])
            loads = jax.tree.map(lambda x: x[k], group.loads) if group.loads_batched else group.loads
            message = first_broken_rule(sub_robot, jax.tree.map(lambda x: x[k], group.joints), loads)
            raise ValueError(f"joints[{index}] (or loads), measurement {k}: {message}")


def calibrate(
    robot: Robot,
    joints: Joints | Sequence[Joints],
    measured_tip_positions,
    loads: Loads | Sequence[Loads] | None = None,
    *,
    fit: Sequence[str] = ("curvature",),
    gravity=None,
    registration: bool = False,
    weights=None,
    sessions=None,
    solver: ShootingSolver = ShootingSolver(num_steps=24),
    guesses=None,
    tip_offset=None,
    tip_mass=0.0,
    optimizer: optx.AbstractLeastSquaresSolver = optx.LevenbergMarquardt(rtol=1e-8, atol=1e-8),
    max_steps: int = 100,
) -> Calibration:
    """Fit robot parameters (and a registration) to measured tip positions by nonlinear least squares.

    **Arguments:**
    - `robot`: the starting robot (its values are the starting point of the fit).
    - `joints`: a `ctr.Joints` with arrays (M, N), or a sequence of groups `ctr.Joints` (M_g, N_g) with
      N_g <= N: a group with fewer tubes is solved with the robot's N_g outermost tubes (the inner ones
      absent), sharing their parameters. Measurements are ordered group after group.
    - `measured_tip_positions` (M, 3) m, in the measurement frame (the robot frame when
      `registration=False`).
    - `fit`: robot parameters to estimate, each `"name"` (one per tube), `"name[i]"` (tube i) or
      `"name[i,j,...]"` (one parameter shared by those tubes, e.g. a common G/E for one material):
      `"curvature"` (a scale on the tube's precurvature profile, fitted as its log),
      `"bending_stiffness"` (EI, log; GJ scales with it unless `"torsion_ratio"` is fitted too),
      `"torsion_ratio"` (GJ/EI, log), `"curved_length"` (length of the distal section, log),
      `"translation_offset"` (m, added to beta_i), `"rotation_offset"` (rad, added to alpha_i),
      `"rotation_gain"` (log; alpha_i becomes gain_i alpha_i + offset_i: an actuator's transmission ratio),
      `"tip_offset"` (3 components, m: the measured point is p_tip + R_tip d_i, with R_tip the innermost
      tube's material frame at the tip; d_i applies to the groups whose innermost tube is tube i, e.g. a
      tracker tool mounted on the tip; `"tip_offset_x"`, `"_y"`, `"_z"` fit one component),
      `"gravity_direction"` (2 angles tilting `gravity`) and `"tip_mass"` (kg, a point mass at the tip,
      e.g. the tracked tool: a tip force tip_mass * gravity). May be empty (fit the registration only).
    - `loads`: `ctr.Loads` shared by all measurements, or with arrays batched over M, or one per
      joint group; world (robot) frame.
    - `gravity`: None, or gravitational acceleration (3,) m/s^2 in the robot frame: the tubes' weight
      (`Tube.linear_density`, recomputed for the fitted robot) is added to the loads.
    - `registration`: also fit a rigid transform robot frame -> measurement frame (started from the
      best rigid fit of the starting model's tips), one per session.
    - `weights`: None, (M,) or (M, 3) non-negative weights w_k of the squared errors.
    - `sessions`: None (one session) or (M,) integer labels; each distinct label gets its own
      registration. Must be concrete (not traced).
    - `solver`: `ctr.ShootingSolver` for the equilibria.
    - `guesses`: where the equilibrium solves start: None (`ctr.solve`'s default guess), or shooting
      unknowns (N m, as `Equilibrium.shooting_unknowns`) per measurement: an array (M_g, N_g + 2) per
      joint group (NaN rows: the default guess). Where a robot has several equilibria (soft tubes,
      large relative rotations) this selects the branch, e.g. from a continuation along the path
      the robot actually took.
    - `tip_offset`: None (zeros) or (N, 3) m, the starting tool offsets (see `"tip_offset"`); the fitted
      ones are added to it.
    - `tip_mass`: kg, the starting tip mass (needs `gravity`; the fitted change is added). Its weight
      tip_mass * gravity is a force at the innermost tube's tip (not at the tool point of
      `tip_offset`, and no moment); the fit does not constrain its sign.
    - `optimizer`: an optimistix least-squares
      solver (its tolerances act on mm-scaled residuals and on the internal parameters);
      `max_steps`: its iteration limit.

    Each measurement's equilibrium is first solved at the starting parameters (from `guesses`); a
    measurement whose solve fails there is left out (`Calibration.used`). Every later solve starts
    from that starting equilibrium, which keeps each measurement on its branch; a solve that fails at
    a trial point (or whose joints the trial offsets make invalid, e.g. an inner tube's end behind its
    outer tube's) gives the measurement a large constant residual, so the step is rejected. Joints or
    loads that `ctr.solve` rejects at the start raise a ValueError naming the measurement.

    **Returns:** a `Calibration`.
    """
    if not isinstance(robot, Robot):
        raise TypeError(f"robot: expected a ctr.Robot, got {type(robot).__name__}")
    groups = _groups(robot, joints, loads)
    measured, weights, labels, num_sessions, gravity, tip_offset, tip_mass = _measurements(
        robot, groups, measured_tip_positions, weights, sessions, gravity, tip_offset, tip_mass)
    spec = _parse_fit(fit, robot, gravity is not None)
    _check_configurations(robot, groups)
    problem = _starting(_Problem(robot, groups, gravity, spec, solver, (), (), tip_offset, tip_mass), guesses)
    y, result, num_steps, covariance, predictions, rotation, translation, usable = _fit(
        problem, measured, jnp.asarray(np.sqrt(weights), measured.dtype), jnp.asarray(labels), num_sessions,
        bool(registration), optimizer, int(max_steps))
    return _summary(problem, y, result, num_steps, covariance, predictions, measured, labels, num_sessions,
                    bool(registration), rotation, translation, usable)


def _measurements(robot: Robot, groups, measured_tip_positions, weights, sessions, gravity, tip_offset, tip_mass):
    """Check and normalise the measurement side of `calibrate`: tips (M, 3), weights (M, 3), session labels
    (M,) 0..S-1 and S, gravity (3,) or None, starting tool offsets (N, 3) and tip mass (); ValueError
    naming the argument otherwise."""
    m = sum(g.joints.translation.shape[0] for g in groups)
    measured = jnp.asarray(measured_tip_positions)
    if measured.shape != (m, 3):
        raise ValueError(f"measured_tip_positions: expected shape ({m}, 3), got {measured.shape}")
    dtype = measured.dtype
    if weights is None:
        weights = np.ones((m, 3))
    weights = np.asarray(weights, float)
    if weights.shape == (m,):
        weights = np.repeat(weights[:, None], 3, axis=1)
    if weights.shape != (m, 3) or np.any(weights < 0) or not np.all(np.isfinite(weights)):
        raise ValueError(f"weights: expected finite non-negative weights of shape ({m},) or ({m}, 3)")
    if sessions is None:
        labels, names = np.zeros(m, int), np.zeros(1, int)
    else:
        sessions = np.asarray(sessions)
        if sessions.shape != (m,) or not np.issubdtype(sessions.dtype, np.integer):
            raise ValueError(f"sessions: expected integer labels of shape ({m},), got {sessions.shape} "
                             f"{sessions.dtype}")
        names, labels = np.unique(sessions, return_inverse=True)
    if gravity is not None:
        gravity = jnp.asarray(gravity, dtype)
        if gravity.shape != (3,):
            raise ValueError(f"gravity: expected shape (3,), got {gravity.shape}")
    if tip_offset is None:
        tip_offset = np.zeros((robot.num_tubes, 3))
    tip_offset = jnp.asarray(tip_offset, dtype)
    if tip_offset.shape != (robot.num_tubes, 3):
        raise ValueError(f"tip_offset: expected shape ({robot.num_tubes}, 3), got {tip_offset.shape}")
    tip_mass = jnp.asarray(tip_mass, dtype)
    if tip_mass.shape != () or not np.isfinite(float(tip_mass)):
        raise ValueError(f"tip_mass: expected a finite scalar (kg), got {tip_mass!r}")
    if gravity is None and float(tip_mass) != 0.0:
        raise ValueError("tip_mass: a tip mass needs gravity= (its weight is tip_mass * gravity)")
    return measured, weights, labels, len(names), gravity, tip_offset, tip_mass


def _summary(problem: _Problem, y, result, num_steps, covariance, predictions, measured, labels, num_sessions: int,
             registration: bool, rotation, translation, usable) -> Calibration:
    """The `Calibration` of a finished fit: the fitted robot and parameters in natural units, their
    standard errors, the residual statistics (overall and per session)."""
    robot, spec, gravity, tip_offset, tip_mass = (problem.robot, problem.spec, problem.gravity, problem.tip_offset,
                                                   problem.tip_mass)
    values = _apply(y["robot"], spec, robot)
    fitted_robot = values.robot
    residuals = predictions - measured
    solve_converged = jnp.all(jnp.isfinite(residuals), axis=1)
    squared = jnp.where(solve_converged, jnp.sum(residuals**2, axis=1), 0.0)
    count = jnp.maximum(jnp.sum(solve_converged), 1)
    session_rms = jnp.stack([
        jnp.sqrt(jnp.sum(jnp.where(labels == s, squared, 0.0))
                 / jnp.maximum(jnp.sum((labels == s) & solve_converged), 1)) for s in range(num_sessions)])
    parameters = {
        "curvature": jnp.stack([jnp.linalg.norm(t.section_curvatures[-1]) for t in fitted_robot.tubes]),
        "bending_stiffness": fitted_robot.bending_stiffness,
        "torsional_stiffness": fitted_robot.torsional_stiffness,
        "torsion_ratio": fitted_robot.torsional_stiffness / fitted_robot.bending_stiffness,
        "curved_length": jnp.stack([t.length - t.section_starts[-1] for t in fitted_robot.tubes]),
        "translation_offset": values.translation_offset,
        "rotation_offset": values.rotation_offset,
        "rotation_gain": values.rotation_gain,
        "tip_offset": tip_offset + values.tip_offset,
    }
    if gravity is not None:
        parameters["gravity"] = _gravity(gravity, values.gravity_angles)
        parameters["tip_mass"] = tip_mass + values.tip_mass
    names_all = _names(spec, num_sessions, registration)
    standard_errors = _standard_errors(covariance, names_all, spec, parameters, num_sessions, robot.num_tubes)
    return Calibration(
        robot=fitted_robot,
        parameters=parameters,
        standard_errors=standard_errors,
        registration_rotation=rotation,
        registration_translation=translation,
        predictions=predictions,
        residuals=residuals,
        rms=jnp.sqrt(jnp.sum(squared) / count),
        max_error=jnp.max(jnp.sqrt(squared)),
        session_rms=session_rms,
        covariance=covariance,
        solve_converged=solve_converged,
        used=usable,
        converged=(result == optx.RESULTS.successful) & jnp.all(solve_converged | ~usable),
        result=result,
        num_steps=num_steps,
        parameter_names=names_all,
    )


def _standard_errors(covariance, names, spec: _Spec, parameters, num_sessions: int, n: int):
    std = jnp.sqrt(jnp.clip(jnp.diag(covariance), 0.0))
    offset = len(names) - spec.size
    errors = {key: jnp.zeros_like(value) for key, value in parameters.items()}
    for index, (kind, tubes) in enumerate(spec.entries):
        sigma = std[offset + index]
        if kind == GRAVITY_DIRECTION:
            continue
        if kind == TIP_MASS:
            errors["tip_mass"] = sigma
            continue
        tubes = jnp.array(tubes)
        if kind in _TIP_OFFSET:
            errors["tip_offset"] = errors["tip_offset"].at[tubes, _TIP_OFFSET.index(kind)].set(sigma)
        elif kind in _LOG_PARAMETERS + _LOG_JOINT_PARAMETERS:  # delta method: d value = value d log
            errors[kind] = errors[kind].at[tubes].set(parameters[kind][tubes] * sigma)
            if kind in ("bending_stiffness", "torsion_ratio"):
                errors["torsional_stiffness"] = errors["torsional_stiffness"].at[tubes].set(jnp.nan)
        else:
            errors[kind] = errors[kind].at[tubes].set(sigma)
    if "gravity" in parameters:
        fitted = any(k == GRAVITY_DIRECTION for k, _ in spec.entries)
        errors["gravity"] = jnp.full(3, jnp.nan) if fitted else jnp.zeros(3)
    registration = std[:offset].reshape(-1, 6) if offset else jnp.zeros((num_sessions, 6))
    errors["registration_rotation"] = registration[:, :3]
    errors["registration_translation"] = registration[:, 3:]
    return errors


def predict_tip_positions(
    calibration: Calibration,
    joints: Joints | Sequence[Joints],
    loads: Loads | Sequence[Loads] | None = None,
    *,
    session: int = 0,
    gravity=None,
    solver: ShootingSolver = ShootingSolver(num_steps=24),
    guesses=None,
) -> Float[Array, "M 3"]:
    """Tip positions (M, 3) m in the measurement frame of `session` (index into the calibration's
    sorted session labels) predicted by a calibration for joints (M, N_g) (or groups of them, as in
    `calibrate`), with its fitted joint offsets and rotation gains, tip offsets, tip mass and
    registration. `gravity`: the acceleration in the robot frame (default: the fitted
    `parameters["gravity"]` if the calibration had gravity, else none; it also weighs the fitted
    `tip_mass`). `guesses`: as in `calibrate`. NaN where a solve failed (or, with the solver's default
    `stability="ensure"`, found no stable equilibrium)."""
    robot = calibration.robot
    n = robot.num_tubes
    if gravity is None:
        gravity = calibration.parameters.get("gravity")
    kinds = ("translation_offset", "rotation_offset", "rotation_gain")
    spec = _Spec(tuple((kind, (i,)) for kind in kinds for i in range(n)))
    p = calibration.parameters
    z = jnp.concatenate([p["translation_offset"] / _LENGTH_UNIT, p["rotation_offset"], jnp.log(p["rotation_gain"])])
    problem = _starting(_Problem(robot, _groups(robot, joints, loads), None if gravity is None else
                                 jnp.asarray(gravity), spec, solver, (), (), p["tip_offset"],
                                 jnp.asarray(p.get("tip_mass", 0.0), robot.lengths.dtype)), guesses)
    tips = _tip_positions_impl(z, problem)[0]
    return tips @ calibration.registration_rotation[session].T + calibration.registration_translation[session]


def rigid_registration(model_points, measured_points, weights=None):
    """The rigid transform that best maps model points onto measured ones (Kabsch): the rotation R
    (3, 3) and translation t (3,) minimising sum_k w_k |R p_k + t - m_k|^2.

    **Arguments:** `model_points`, `measured_points` (K, 3) in any length unit (t is in the same one);
    `weights` None or (K,) >= 0. Rows with a NaN get weight 0. Needs 3 non-collinear points.

    **Returns:** `(R, t)`. This is the exact solution of `calibrate(..., fit=(), registration=True)`.
    """
    points = jnp.asarray(model_points)
    targets = jnp.asarray(measured_points)
    w = jnp.ones(points.shape[0], points.dtype) if weights is None else jnp.asarray(weights, points.dtype)
    valid = jnp.all(jnp.isfinite(points), axis=1) & jnp.all(jnp.isfinite(targets), axis=1)
    w = jnp.where(valid, w, 0.0)
    return _kabsch(jnp.where(valid[:, None], points, 0.0), jnp.where(valid[:, None], targets, 0.0), w)
