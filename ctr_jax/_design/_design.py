"""`ctr.design`: tube parameters and the joints of every target, solved together as one constrained
problem with exact derivatives through the loaded equilibria.

Unknowns: the free tube parameters x (scaled onto [0, 1] by their bounds) and the joints q_k of every
target k. Constraints (scaled so that 1 is about a unit violation):
- reach: tip(x, q_k) - target_k = 0 (in mm; an objective where no other is given, see below);
- approach: the tip tangent within the cone: cos(cone) - t . d_k <= 0 (about degrees beyond the cone);
- stability at every target: min_margin - margin(x, q_k) <= 0 (in 0.1 of the margin);
- keep-out: the backbone outside every region (in mm);
- snap-free surrogate: at sampled translations x relative rotations (pi included), the root that a
  cold search finds (the branch through the half-turn, where a design that snaps has its unstable
  equilibrium) has margin >= snap_margin;
- manufacturing (`ParameterMap.constraints`): recoverable strain, wall, nesting with clearance;
- bounds on x and the joint range with the nesting rules: by projection after every step.
Objective: without `maximise` / `minimise`, the squared reach errors (so that where the task is
feasible every target is reached exactly, and where it is not the closest design that meets every
other constraint is returned); with one, that free parameter subject to reaching every target.
Solved by an
augmented Lagrangian with Levenberg-Marquardt inner iterations (`_optimise.py`); afterwards the
design is checked independently: every target solved again from the default guess's branch search of
`ctr.solve` warm-started at the answer, and the snap-free certificate (`_certificate.py`).
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._inverse._inverse_kinematics import inverse_kinematics
from .._inverse._joint_limits import JointLimits, feasible_joints
from .._joints import Joints
from .._loads import Loads
from .._robot import Robot
from .._shooting._settings import ShootingSolver
from .._shooting._solve import solve
from ._certificate import SnapCertificate, rotation_samples, snap_free_certificate, translation_samples
from ._evaluate import evaluate
from ._optimise import Evaluation, solve_augmented_lagrangian
from ._space import NITINOL, DesignSpace, Material, design_space
from ._task import DesignTask

_MM = 1e-3  # m: the unit of the reach and keep-out constraints
_MARGIN_UNIT = 0.1  # the unit of the margin constraints


class Design(eqx.Module):
    """Result of `ctr.design` (SI units, base frame).

    - `robot`: the designed robot; `parameters`: the free parameters' values by name.
    - `joints`: the joints (K, N) that reach each target under its load.
    - `position_error` (K,) m, `orientation_error` (K,) deg (angle between the tip tangent and the
      approach direction; NaN without one), `margin` (K,), `stable` (K,) bool: from solving every target
      again at the designed robot; `reached` (K,) bool: stable, within `position_tolerance`, inside the
      cone and with margin >= the task's.
    - `constraints`: each manufacturing constraint's scaled value by name (<= 0: satisfied);
      `violated`: the names of every constraint not met (empty when the design meets the task).
    - `certificate`: the `SnapCertificate` (None when not asked for); `snap_free`: certified at its
      resolution (False when not checked).
    - `feasible`: every target reached, every constraint met (and certified snap-free where checked).
    - `converged`: the optimiser ended stationary with every constraint met (a local solution: where
      reach is the objective, a stationary point can still miss targets; `reached` says);
      `message` says why it stopped.
    - `history`: one dict per outer iteration (objective, violation, penalty, evaluations);
      `model_evaluations`: evaluations of the whole model (every target's equilibrium and derivatives);
      `seconds`: wall time of the optimisation, compilation included; `compile_seconds`: of the first
      evaluation.
    """

    robot: Robot
    parameters: dict
    joints: Joints
    position_error: np.ndarray
    orientation_error: np.ndarray
    margin: np.ndarray
    stable: np.ndarray
    reached: np.ndarray
    constraints: dict
    violated: tuple
    certificate: SnapCertificate | None
    snap_free: bool
    feasible: bool
    converged: bool
    message: str
    history: list
    model_evaluations: int
    seconds: float
    compile_seconds: float


class _Layout(eqx.Module):
    """Where things are in the optimiser's vector y = (x scaled (P,), q_1 (2N,), ..., q_K (2N,))."""

    num_parameters: int
    num_targets: int
    num_tubes: int

    @property
    def size(self) -> int:
        return self.num_parameters + 2 * self.num_tubes * self.num_targets

    def split(self, y, space: DesignSpace):
        p = self.num_parameters
        x = space.lower + (space.upper - space.lower) * y[:p]
        return x, y[p:].reshape(self.num_targets, 2 * self.num_tubes)

    def per_target(self, d_x, d_q, space: DesignSpace):
        """The Jacobian (K * R, size) of per-target rows with derivatives d_x (K, R, P), d_q (K, R, 2N)."""
        k, r = d_x.shape[:2]
        p, w = self.num_parameters, 2 * self.num_tubes
        out = np.zeros((k, r, self.size))
        out[:, :, :p] = d_x * (space.upper - space.lower)
        for i in range(k):
            out[i, :, p + i * w:p + (i + 1) * w] = d_q[i]
        return out.reshape(k * r, self.size)


@eqx.filter_jit
def _clamp(robot, limits, joints):
    return jax.vmap(feasible_joints(robot, limits).clamp)(joints)


def _objective_entry(space: DesignSpace, maximise, minimise):
    if maximise is not None and minimise is not None:
        raise ValueError("design: give at most one of maximise and minimise")
    name = maximise if maximise is not None else minimise
    if name is None:
        return None
    names = space.names()
    normalised = name.replace(" ", "")
    for k, (kind, tubes) in enumerate(space.entries):
        if normalised in (names[k], kind) and (normalised != kind or len(space.entries) == 1 or
                                               sum(e[0] == kind for e in space.entries) == 1):
            return k, maximise is not None
    raise ValueError(f"{'maximise' if maximise is not None else 'minimise'}: {name!r} is not one free parameter "
                     f"(free: {list(names)})")


def design(
    robot: Robot,
    task: DesignTask,
    *,
    free: Sequence[str],
    bounds: Mapping[str, tuple[float, float]],
    maximise: str | None = None,
    minimise: str | None = None,
    materials: Material | Sequence[Material] = NITINOL,
    clearance: float = 0.0,
    min_wall: float = 0.1e-3,
    joints: Joints | None = None,
    solver: ShootingSolver = ShootingSolver(num_steps=24),
    snap_translations: int = 2,
    snap_rotations: int = 4,
    certify: bool = True,
    certificate_translations: int = 3,
    certificate_rotations: int = 24,
    certificate_starts: int = 16,
    tolerance: float = 1e-3,
    max_evaluations: int = 300,
    reseed_joints: int = 4,
    progress: bool = False,
) -> Design:
    """Design the tubes of `robot` for `task`: the free parameters and every target's joints together.

    **Arguments:**
    - `free`: the parameters to design (names as in `ctr.calibrate`: `curvature`, `curved_length`, `length`,
      `outer_diameter`, `inner_diameter`, each alone, `[i]` or shared `[i,j]`), e.g.
      `("curvature", "curved_length[1]")`;
      `bounds`: (lower, upper) for each of them by the same name (1/m or m).
    - `maximise` / `minimise`: one free parameter's name to optimise (default: any design that meets
      the task, found from the starting one).
    - `materials` (a `ctr.Material` or one per tube): the stiffness where diameters are free and the
      strain limit; `clearance` (m) between nested tubes and `min_wall` (m): the nesting rules.
    - `joints`: starting joints (K, N) for the targets (default: `ctr.inverse_kinematics` on the
      starting robot under each target's load).
    - `solver`: the shooting settings of every equilibrium (inside the optimisation the roots are tested,
      not stabilised: the margin constraint keeps every target on a stable equilibrium).
    - `snap_translations`, `snap_rotations`: the surrogate's grid per tube (translations over the task's
      range; relative rotations over the circle, pi included when even); `certify`: run the certificate
      afterwards on `certificate_*` points per tube with `certificate_starts` starts each.
    - `tolerance`: the largest scaled violation accepted (1e-3: 1 um of reach, 1e-4 of margin);
      `max_evaluations`: of the whole model.
    - `reseed_joints`: how many times the joints of the targets still missed may be started afresh by
      `ctr.inverse_kinematics` on the current design (its seed table searches the whole joint range:
      the local steps cannot leave a branch of the joints that no longer reaches the target).

    **Returns:** a `Design`. A design that does not meet the task says so (`feasible`, `violated`).
    """
    if not isinstance(task, DesignTask):
        raise TypeError(f"design.task: expected a ctr.DesignTask, got {type(task).__name__}")
    n = robot.num_tubes
    if task.num_tubes != n:
        raise ValueError(f"DesignTask.translation_min: has {task.num_tubes} entries for a robot of {n} tubes")
    if not (isinstance(tolerance, (int, float)) and tolerance > 0):
        raise ValueError(f"design.tolerance: expected a number > 0, got {tolerance!r}")
    for name, value, least in (("snap_translations", snap_translations, 1), ("snap_rotations", snap_rotations, 1),
                               ("certificate_translations", certificate_translations, 1),
                               ("certificate_rotations", certificate_rotations, 1),
                               ("certificate_starts", certificate_starts, 1), ("max_evaluations", max_evaluations, 1),
                               ("reseed_joints", reseed_joints, 0)):
        if not isinstance(value, int) or isinstance(value, bool) or value < least:
            raise ValueError(f"design.{name}: expected an int >= {least}, got {value!r}")
    space = design_space(robot, free, bounds, materials=materials, clearance=clearance, min_wall=min_wall)
    objective = _objective_entry(space, maximise, minimise)
    limits = JointLimits(translation_min=jnp.asarray(task.translation_min),
                         translation_max=jnp.asarray(task.translation_max))
    k_targets = task.num_targets
    layout = _Layout(space.size, k_targets, n)
    forces = jnp.asarray(task.tip_forces)
    started = time.perf_counter()
    if joints is None and k_targets:
        ik = inverse_kinematics(robot, jnp.asarray(task.targets), Loads(tip_force=forces), limits=limits,
                                solver=solver)
        joints = ik.joints
    if k_targets:
        q0 = np.concatenate([np.asarray(joints.translation, float).reshape(k_targets, n),
                             np.asarray(joints.rotation, float).reshape(k_targets, n)], axis=1)
    else:
        q0 = np.zeros((0, 2 * n))
    y0 = np.concatenate([(space.start - space.lower) / (space.upper - space.lower), q0.ravel()])
    snap_beta = translation_samples(robot, task.translation_min, task.translation_max, snap_translations)
    snap_alpha = rotation_samples(n, snap_rotations)
    snap_q = np.concatenate([np.repeat(snap_beta, snap_alpha.shape[0], axis=0),
                             np.tile(snap_alpha, (snap_beta.shape[0], 1))], axis=1)
    keep = (jnp.asarray(np.array([r.start for r in task.keep_out]).reshape(-1, 3)),
            jnp.asarray(np.array([r.end for r in task.keep_out]).reshape(-1, 3)),
            jnp.asarray(np.array([r.radius for r in task.keep_out], float)))
    base = robot
    guesses = [np.full((k_targets, n + 2), np.nan)]  # warm starts: the last accepted point's roots
    pending = [None]
    cos_cone, sin_cone = math.cos(math.radians(task.cone_deg)), math.sin(math.radians(task.cone_deg))
    approach = task.approach
    timing = {}
    names_of_g = []

    def project(y):
        y = y.copy()
        y[:layout.num_parameters] = np.clip(y[:layout.num_parameters], 0.0, 1.0)
        if k_targets:
            x, q = layout.split(y, space)
            y[layout.num_parameters:] = np.asarray(_clamp(space.map.robot(jnp.asarray(x), base), limits,
                                                          jnp.asarray(q))).ravel()
        return y

    def model(y) -> Evaluation:
        x, q = layout.split(y, space)
        x_j = jnp.asarray(x)
        current = space.map.robot(x_j, base)
        sq = np.asarray(_clamp(current, limits, jnp.asarray(snap_q)))
        tic = time.perf_counter()
        warm = guesses[0] if pending[0] is None else pending[0]
        pending[0] = None
        targets, snaps, manufacturing, d_manufacturing = jax.tree_util.tree_map(np.asarray, evaluate(
            x_j, jnp.asarray(q), jnp.asarray(warm), forces, keep, jnp.asarray(sq), Loads(), space.map, base,
            solver))
        timing.setdefault("first", time.perf_counter() - tic)
        p = layout.num_parameters
        scale = space.upper - space.lower
        reach = ((targets.position - task.targets) / _MM).ravel()
        d_reach = layout.per_target(targets.d_position[..., :p] / _MM, targets.d_position[..., p:] / _MM, space)
        if objective is None:  # reach as well as the constraints allow: exactly where the task is feasible
            r, dr = reach, d_reach
            h, dh = np.zeros(0), np.zeros((0, layout.size))
        else:  # the objective subject to reaching every target
            index, up = objective
            r = np.array([1.0 - y[index] if up else y[index]])
            dr = np.zeros((1, layout.size))
            dr[0, index] = -1.0 if up else 1.0
            h, dh = reach, d_reach
        g_parts, dg_parts, names = [], [], []
        if k_targets and approach is not None:
            unit = 1.0 / (sin_cone * math.pi / 180)
            g_parts.append((cos_cone - np.sum(targets.tangent * approach, axis=1)) * unit)
            d = -np.einsum("ki,kiz->kz", approach, targets.d_tangent)[:, None] * unit
            dg_parts.append(layout.per_target(d[..., :p], d[..., p:], space))
            names += [f"approach[{i}]" for i in range(k_targets)]
        if k_targets:
            g_parts.append((task.min_margin - targets.margin) / _MARGIN_UNIT)
            d = -targets.d_margin[:, None] / _MARGIN_UNIT
            dg_parts.append(layout.per_target(d[..., :p], d[..., p:], space))
            names += [f"margin[{i}]" for i in range(k_targets)]
        if k_targets and task.keep_out:
            g_parts.append((targets.keep_out / _MM).ravel())
            d = targets.d_keep_out / _MM
            dg_parts.append(layout.per_target(d[..., :p], d[..., p:], space))
            names += [f"keep_out[{i}][{c}]" for i in range(k_targets) for c in range(len(task.keep_out))]
        if sq.shape[0]:
            ok_snap = snaps.converged & np.isfinite(snaps.margin)
            g_parts.append(np.where(ok_snap, (task.snap_margin - snaps.margin) / _MARGIN_UNIT, 0.0))
            d = np.zeros((sq.shape[0], layout.size))
            d[:, :p] = np.where(ok_snap[:, None], -snaps.d_margin / _MARGIN_UNIT, 0.0) * scale
            dg_parts.append(d)
            names += [f"snap[{j}]" for j in range(sq.shape[0])]
        g_parts.append(manufacturing)
        d = np.zeros((manufacturing.shape[0], layout.size))
        d[:, :p] = d_manufacturing * scale
        dg_parts.append(d)
        names += list(space.map.constraint_names())
        names_of_g[:] = names
        g = np.concatenate(g_parts)
        dg = np.concatenate(dg_parts, axis=0)
        failed = np.flatnonzero(~np.asarray(targets.converged, bool))
        finite = all(np.all(np.isfinite(a)) for a in (r, dr, h, dh, g, dg))
        reason = (f"the equilibrium did not converge at target(s) {failed.tolist()}" if failed.size else
                  "" if finite else "a constraint or its derivative is not finite")
        return Evaluation(r=r, dr=dr, h=h, dh=dh, g=g, dg=dg, ok=not reason, extra=(targets.unknowns, targets.position),
                          reason=reason)

    def accept(ev: Evaluation):
        guesses[0] = ev.extra[0]

    reseeds = [reseed_joints]

    def reseed(y, ev: Evaluation):
        errors = np.linalg.norm(ev.extra[1] - task.targets, axis=1) if k_targets else np.zeros(0)
        missed = errors > task.position_tolerance
        if reseeds[0] <= 0 or not np.any(missed):
            return None
        reseeds[0] -= 1
        x, q = layout.split(y, space)
        ik = inverse_kinematics(space.map.robot(jnp.asarray(x), base), jnp.asarray(task.targets),
                                Loads(tip_force=forces), limits=limits, solver=solver)
        better = missed & (np.asarray(ik.position_error) < errors) & np.asarray(ik.stable)
        if not np.any(better):
            return None
        q = q.copy()
        q[better] = np.concatenate([np.asarray(ik.joints.translation), np.asarray(ik.joints.rotation)], axis=1)[better]
        start = np.array(guesses[0])
        start[better] = np.asarray(ik.equilibrium.shooting_unknowns)[better]
        pending[0] = start  # the warm starts of the proposal's evaluation, which follows at once
        return np.concatenate([y[:layout.num_parameters], q.ravel()])

    def report(entry):
        if progress:
            print(f"design: iteration {entry['iteration']:3d}  objective {entry['objective']:.4g}  "
                  f"violation {entry['violation']:.3g}  penalty {entry['penalty']:.0e}  "
                  f"evaluations {entry['evaluations']}", flush=True)

    outcome = solve_augmented_lagrangian(model, y0, project, tolerance=tolerance, max_evaluations=max_evaluations,
                                         callback=report, on_accept=accept, reseed=reseed)
    seconds = time.perf_counter() - started
    x, q = layout.split(outcome.y, space)
    designed = _concrete_robot(space.map.robot(jnp.asarray(x), base))
    final_joints = Joints(jnp.asarray(q[:, :n]), jnp.asarray(q[:, n:]))
    check = _check_targets(designed, final_joints, task, solver, guesses[0])
    violated = tuple(name for name, value in zip(names_of_g, outcome.evaluation.g) if value > tolerance
                     and not name.startswith(("approach", "margin", "keep_out")))
    violated += tuple(f"reach[{i}]" for i in np.flatnonzero(~check["reached"]))
    manufacturing_values, manufacturing_names = space.map.constraints(designed), space.map.constraint_names()
    constraints = dict(zip(manufacturing_names, np.asarray(manufacturing_values).tolist()))
    certificate = None
    if certify:
        certificate = snap_free_certificate(designed, task.translation_min, task.translation_max,
                                            translations_per_tube=certificate_translations,
                                            rotations_per_tube=certificate_rotations, num_starts=certificate_starts)
        if not certificate.snap_free:
            violated += ("snap_free",)
    return Design(
        robot=designed,
        parameters=dict(zip(space.names(), x.tolist())),
        joints=final_joints,
        position_error=check["position_error"],
        orientation_error=check["orientation_error"],
        margin=check["margin"],
        stable=check["stable"],
        reached=check["reached"],
        constraints=constraints,
        violated=violated,
        certificate=certificate,
        snap_free=bool(certificate is not None and certificate.snap_free),
        feasible=not violated,
        converged=outcome.converged,
        message=outcome.message,
        history=outcome.history,
        model_evaluations=outcome.num_evaluations,
        seconds=seconds,
        compile_seconds=timing.get("first", math.nan),
    )


def _concrete_robot(robot: Robot) -> Robot:
    return jax.tree_util.tree_map(lambda v: jax.device_put(np.asarray(v)) if eqx.is_array(v) else v, robot)


def _check_targets(robot: Robot, joints: Joints, task: DesignTask, solver: ShootingSolver, unknowns):
    """Every target solved again at the designed robot (`ctr.solve` warm-started at the design's
    equilibrium, its stability tested): errors, margins, verdicts."""
    k = task.num_targets
    if k == 0:
        empty = np.zeros(0)
        return {"position_error": empty, "orientation_error": empty, "margin": empty, "stable": empty.astype(bool),
                "reached": empty.astype(bool)}
    check = solver.for_search()  # a warm start from a tested root: "ensure" would only add a program
    eqs = jax.vmap(lambda j, f, u: solve(robot, j, Loads(tip_force=f), solver=check, guess=u, samples="tip"))(
        joints, jnp.asarray(task.tip_forces), jnp.asarray(unknowns))
    position_error = np.linalg.norm(np.asarray(eqs.tip_position) - task.targets, axis=1)
    tangent = np.asarray(eqs.tip_rotation)[:, :, 2]
    if task.approach is None:
        orientation_error = np.full(k, np.nan)
        in_cone = np.ones(k, bool)
    else:
        orientation_error = np.degrees(np.arccos(np.clip(np.sum(tangent * task.approach, axis=1), -1, 1)))
        in_cone = orientation_error <= task.cone_deg * (1 + 1e-6)
    margin = np.asarray(eqs.margin)
    stable = np.asarray(eqs.stable) & np.asarray(eqs.converged)
    reached = stable & (position_error <= task.position_tolerance) & in_cone & (margin >= task.min_margin * (1 - 1e-6))
    return {"position_error": position_error, "orientation_error": orientation_error, "margin": margin,
            "stable": stable, "reached": reached}


def design_report(result: Design, task: DesignTask) -> str:
    """A plain-text report of `result` for `task`: the verdict, the parameters, the constraints, each target."""
    reached = int(np.sum(result.reached))
    lines = [f"design {'meets' if result.feasible else 'does NOT meet'} the task: {reached} / {task.num_targets} "
             f"targets reached; snap-free {'certified' if result.snap_free else 'NOT certified'}"
             + (f" ({result.certificate.fraction:.4f} of {result.certificate.resolution})" if result.certificate else
                " (certificate not run)"),
             f"violated: {', '.join(result.violated) if result.violated else 'none'}",
             f"optimiser: {result.message}; {result.model_evaluations} model evaluations, {result.seconds:.1f} s "
             f"(first evaluation, compilation included, {result.compile_seconds:.1f} s)", "", "parameters:"]
    lines += [f"  {name:24s} {value:.6g}" for name, value in result.parameters.items()]
    lines += ["", "manufacturing constraints (<= 0 met; strain in % of the limit, lengths in 0.1 mm):"]
    lines += [f"  {name:34s} {value:+.4g}" for name, value in result.constraints.items()]
    lines += ["", "target  error (mm)  cone (deg)  margin   stable  reached"]
    for k in range(task.num_targets):
        lines.append(f"{k:6d}  {result.position_error[k] * 1e3:10.4f}  {result.orientation_error[k]:10.2f}  "
                     f"{result.margin[k]:7.4f}  {str(bool(result.stable[k])):6s}  {bool(result.reached[k])}")
    return "\n".join(lines) + "\n"
