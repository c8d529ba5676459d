"""Tube design by gradient: a 3-tube robot that reaches 24 targets under 0.2 N tip loads, inside
approach cones, on stable equilibria, snap-free.

The task is made reachable on purpose: its targets are tips of a hidden design (the `nitinol3` preset)
at random joints under random 0.2 N tip forces, kept where the tip tangent lies within 15 deg of +z,
the approach axis (cone 20 deg), spread over a box of at least 30 x 30 x 20 mm at 60-120 mm from the
base. The design starts from other tubes (curvatures and curved lengths changed) that reach fewer
than half of the targets, and designs the six curvatures and curved lengths.

    python experiments/design.py [--targets 24] [--out experiments/results/design]

Prints the task, the start, the design (compile time of the first model evaluation reported apart),
and writes the designed robot's TOML and a report under --out.
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import ctr_jax as ctr  # noqa: E402

FREE = ["curvature", "curved_length"]
BOUNDS = {"curvature": (2.0, 30.0), "curved_length": (0.01, 0.09)}
SOLVER = ctr.ShootingSolver(num_steps=24)
CURVATURE_FACTOR, CURVED_FACTOR = 0.75, 0.85  # the start: the hidden design's curvatures and curved lengths times these
APPROACH_DEG = 17.0  # the hidden design's tip tangents at the targets: within this of +z (the cone is 20 deg)


def make_targets(robot: ctr.Robot, count: int, seed: int = 0):
    """Tips of `robot` at random joints under random 0.2 N forces with the tip tangent within 15 deg of
    +z (`APPROACH_DEG`), 60-120 mm from the base, stable with margin >= 0.05; `count` of them by
    farthest-point sampling."""
    rng = np.random.default_rng(seed)
    m = 16384
    lengths = np.asarray(robot.lengths)
    beta = np.empty((m, 3))  # uniform over the nesting rules' range, the outer tube retracted up to 60 mm
    beta[:, 0] = rng.uniform(-0.06, 0.0, m)
    beta[:, 1] = beta[:, 0] + rng.uniform(lengths[0] - lengths[1], 0.0, m)
    beta[:, 2] = beta[:, 1] + rng.uniform(lengths[1] - lengths[2], 0.0, m)
    alpha = rng.uniform(-np.pi, np.pi, (m, 3))
    direction = rng.normal(size=(m, 3))
    forces = 0.2 * direction / np.linalg.norm(direction, axis=1, keepdims=True)
    eqs = jax.vmap(lambda b, a, f: ctr.solve(robot, ctr.Joints(b, a), ctr.Loads(tip_force=f), solver=SOLVER,
                                             samples="tip"))(jnp.asarray(beta), jnp.asarray(alpha), jnp.asarray(forces))
    tips = np.asarray(eqs.tip_position)
    tangent = np.asarray(eqs.tip_rotation)[:, :, 2]
    distance = np.linalg.norm(tips, axis=1)
    keep = (np.asarray(eqs.stable) & (np.asarray(eqs.margin) >= 0.05)
            & (tangent[:, 2] >= np.cos(np.radians(APPROACH_DEG)))
            & (distance >= 0.06) & (distance <= 0.12))
    index = np.flatnonzero(keep)
    chosen = [index[np.argmax(tips[index, 2])]]
    for _ in range(count - 1):
        gaps = np.min(np.linalg.norm(tips[index, None] - tips[chosen][None], axis=2), axis=1)
        chosen.append(index[np.argmax(gaps)])
    chosen = np.array(chosen)
    return tips[chosen], forces[chosen], ctr.Joints(beta[chosen], alpha[chosen])


def start_robot(hidden: ctr.Robot) -> ctr.Robot:
    """Other tubes: the hidden design's curvatures and curved lengths times `CURVATURE_FACTOR`, `CURVED_FACTOR`."""
    tubes = []
    for tube in hidden.tubes:
        curved = float(tube.curved_length) * CURVED_FACTOR
        tubes.append(ctr.Tube.from_geometry(float(tube.length), curved, float(tube.curvature) * CURVATURE_FACTOR,
                                            float(tube.outer_diameter), float(tube.inner_diameter), 55e9,
                                            poisson_ratio=0.33, name=tube.name))
    return ctr.Robot(tubes)


def reached_by(robot, task):
    ik = ctr.inverse_kinematics(robot, jnp.asarray(task.targets), ctr.Loads(tip_force=jnp.asarray(task.tip_forces)),
                                limits=ctr.JointLimits(translation_min=task.translation_min,
                                                       translation_max=task.translation_max), solver=SOLVER)
    tangent = np.asarray(ik.equilibrium.tip_rotation)[:, :, 2]
    cone = np.degrees(np.arccos(np.clip(tangent @ np.array([0.0, 0.0, 1.0]), -1, 1)))
    return np.asarray(ik.position_error), cone, np.asarray(ik.stable), ik.joints


def derivative_free(start: ctr.Robot, task: ctr.DesignTask, joints: ctr.Joints, budget_seconds: float):
    """The anchors' way, for comparison: SciPy's Nelder-Mead over the same free parameters (scaled onto
    [0, 1] by the same bounds, clipped), with inverse kinematics of every target inside (warm-started at
    the previous evaluation's joints), on an exterior penalty of the same constraints in the same units
    (reach in mm, the cone in degrees beyond it, the margin in 0.1, strain in % of the limit). Stops when
    the design meets the task or the budget is spent. **Returns:** a dict of what it reached."""
    from scipy.optimize import minimize

    from ctr_jax._design._space import design_space

    space = design_space(start, FREE, BOUNDS)
    limits = ctr.JointLimits(translation_min=task.translation_min, translation_max=task.translation_max)
    loads = ctr.Loads(tip_force=jnp.asarray(task.tip_forces))
    state = {"joints": joints, "evaluations": 0, "ik_iterations": 0, "best": np.inf, "met_at": None}
    started = time.perf_counter()

    def penalty(y):
        x = space.lower + (space.upper - space.lower) * np.clip(y, 0.0, 1.0)
        robot = space.map.robot(jnp.asarray(x), start)
        ik = ctr.inverse_kinematics(robot, jnp.asarray(task.targets), loads, guess=state["joints"], limits=limits,
                                    solver=SOLVER)
        state["joints"] = ik.joints
        state["evaluations"] += 1
        state["ik_iterations"] += int(np.sum(np.asarray(ik.num_steps)))
        error = np.asarray(ik.position_error) / 1e-3
        tangent = np.asarray(ik.equilibrium.tip_rotation)[:, :, 2]
        cone = np.degrees(np.arccos(np.clip(tangent @ np.array([0.0, 0.0, 1.0]), -1, 1)))
        beyond = np.maximum(0.0, cone - task.cone_deg)
        margin = np.maximum(0.0, (task.min_margin - np.asarray(ik.equilibrium.margin)) / 0.1)
        strain = np.maximum(0.0, np.asarray(space.map.constraints(robot)))
        value = float(np.sum(error**2) + 1e2 * (np.sum(beyond**2) + np.sum(margin**2) + np.sum(strain**2)))
        met = np.all(error <= task.position_tolerance / 1e-3) and not np.any(beyond > 0) and not np.any(margin > 0) \
            and not np.any(strain > 0) and np.all(np.asarray(ik.stable))
        state["best"] = min(state["best"], value)
        if met and state["met_at"] is None:
            state["met_at"] = (state["evaluations"], time.perf_counter() - started)
            raise StopIteration
        if time.perf_counter() - started > budget_seconds:
            raise StopIteration
        return value

    y0 = (space.start - space.lower) / (space.upper - space.lower)
    try:
        minimize(penalty, y0, method="Nelder-Mead", options={"maxfev": 100000, "xatol": 1e-9, "fatol": 1e-12})
    except StopIteration:
        pass
    return {"evaluations": state["evaluations"], "ik_iterations": state["ik_iterations"], "best": state["best"],
            "met_at": state["met_at"], "seconds": time.perf_counter() - started}


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--targets", type=int, default=24)
    parser.add_argument("--out", default="experiments/results/design")
    parser.add_argument("--certify-rotations", type=int, default=8)
    parser.add_argument("--baseline-budget", type=float, default=20.0,
                        help="the derivative-free baseline's wall-time budget, in multiples of the design's (0: skip)")
    args = parser.parse_args()
    sys.stdout.reconfigure(line_buffering=True)
    hidden = ctr.load_robot("nitinol3")
    targets, forces, _ = make_targets(hidden, args.targets)
    extent = np.ptp(targets, axis=0) * 1e3
    print(f"task: {args.targets} targets, box {extent[0]:.1f} x {extent[1]:.1f} x {extent[2]:.1f} mm, "
          f"{np.linalg.norm(targets, axis=1).min() * 1e3:.1f}-{np.linalg.norm(targets, axis=1).max() * 1e3:.1f} mm "
          "from the base; approach +z within 20 deg; 0.2 N tip force in a different direction at each")
    task = ctr.DesignTask(targets, translation_min=[-0.06, -0.13, -0.21], translation_max=[0.0, 0.0, 0.0],
                          approach=[0.0, 0.0, 1.0], cone_deg=20.0, tip_forces=forces, min_margin=0.02)
    start = start_robot(hidden)
    tic = time.perf_counter()
    error, cone, stable, start_joints = reached_by(start, task)
    ok = (error <= task.position_tolerance) & (cone <= task.cone_deg) & stable
    print(f"start design reaches {ok.sum()} / {len(ok)} targets (inverse kinematics, "
          f"{time.perf_counter() - tic:.1f} s)")
    result = ctr.design(start, task, free=FREE, bounds=BOUNDS, solver=SOLVER, progress=True, joints=start_joints,
                        certificate_rotations=args.certify_rotations, max_evaluations=400)
    print(f"design: {result.message}; {result.model_evaluations} model evaluations, {result.seconds:.1f} s "
          f"(first evaluation, compilation included: {result.compile_seconds:.1f} s)")
    print("parameters:", {k: round(v, 5) for k, v in result.parameters.items()})
    print(f"reached {int(result.reached.sum())} / {len(result.reached)}; max position error "
          f"{result.position_error.max() * 1e3:.4f} mm; max cone angle {np.nanmax(result.orientation_error):.2f} deg; "
          f"min margin {result.margin.min():.4f}")
    if result.certificate is not None:
        print(f"snap-free certificate: {result.certificate.fraction:.4f} ({result.certificate.resolution})")
    print("constraints:", {k: round(v, 4) for k, v in result.constraints.items()})
    print("violated:", result.violated or "none", "; feasible:", result.feasible)
    if args.baseline_budget > 0:
        budget = args.baseline_budget * (result.seconds - result.compile_seconds)
        print(f"derivative-free baseline (Nelder-Mead, IK inside), budget {budget:.0f} s ...")
        baseline = derivative_free(start, task, start_joints, budget)
        met = baseline["met_at"]
        print(f"baseline: {baseline['evaluations']} evaluations ({baseline['ik_iterations']} IK iterations in all), "
              f"{baseline['seconds']:.0f} s; best penalty {baseline['best']:.4g}; "
              + (f"met the task after {met[0]} evaluations, {met[1]:.0f} s" if met else "did not meet the task"))
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    ctr.save_robot(result.robot, out / "designed.toml")


if __name__ == "__main__":
    main()
