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
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import ctr_jax as ctr  # noqa: E402

FREE = ["curvature", "curved_length"]
BOUNDS = {"curvature": (2.0, 30.0), "curved_length": (0.01, 0.09)}
SOLVER = ctr.ShootingSolver(num_steps=24)
APPROACH_DEG = 17.0  # the hidden design's tip tangents at the targets: within this of +z (the cone is 20 deg)


def make_targets(robot: ctr.Robot, count: int, seed: int = 0):
    """Tips of `robot` at random joints under random 0.2 N forces with the tip tangent within 15 deg of
    +z (`APPROACH_DEG`), 60-120 mm from the base, stable with margin >= 0.05; `count` of them by farthest-point sampling."""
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
    keep = (np.asarray(eqs.stable) & (np.asarray(eqs.margin) >= 0.05) & (tangent[:, 2] >= np.cos(np.radians(APPROACH_DEG)))
            & (distance >= 0.06) & (distance <= 0.12))
    index = np.flatnonzero(keep)
    chosen = [index[np.argmax(tips[index, 2])]]
    for _ in range(count - 1):
        gaps = np.min(np.linalg.norm(tips[index, None] - tips[chosen][None], axis=2), axis=1)
        chosen.append(index[np.argmax(gaps)])
    chosen = np.array(chosen)
    return tips[chosen], forces[chosen], ctr.Joints(beta[chosen], alpha[chosen])


def start_robot(hidden: ctr.Robot) -> ctr.Robot:
    """Other tubes: curvatures 0.55x, curved lengths 0.7x of the hidden design's."""
    tubes = []
    for tube in hidden.tubes:
        curved = float(tube.curved_length) * 0.7
        tubes.append(ctr.Tube.from_geometry(float(tube.length), curved, float(tube.curvature) * 0.55,
                                            float(tube.outer_diameter), float(tube.inner_diameter), 55e9,
                                            poisson_ratio=0.33, name=tube.name))
    return ctr.Robot(tubes)


def reached_by(robot, task):
    ik = ctr.inverse_kinematics(robot, jnp.asarray(task.targets), ctr.Loads(tip_force=jnp.asarray(task.tip_forces)),
                                limits=ctr.JointLimits(translation_min=task.translation_min,
                                                       translation_max=task.translation_max), solver=SOLVER)
    tangent = np.asarray(ik.equilibrium.tip_rotation)[:, :, 2]
    cone = np.degrees(np.arccos(np.clip(tangent @ np.array([0.0, 0.0, 1.0]), -1, 1)))
    return np.asarray(ik.position_error), cone, np.asarray(ik.stable)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--targets", type=int, default=24)
    parser.add_argument("--out", default="experiments/results/design")
    parser.add_argument("--certify-rotations", type=int, default=8)
    args = parser.parse_args()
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
    error, cone, stable = reached_by(start, task)
    ok = (error <= task.position_tolerance) & (cone <= task.cone_deg) & stable
    print(f"start design reaches {ok.sum()} / {len(ok)} targets (inverse kinematics, {time.perf_counter() - tic:.1f} s)")
    result = ctr.design(start, task, free=FREE, bounds=BOUNDS, solver=SOLVER, progress=True,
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
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    ctr.save_robot(result.robot, out / "designed.toml")


if __name__ == "__main__":
    main()
