"""Inverse kinematics under load on reachable random targets: success rate, accuracy, limits, stability,
and the IK batch's throughput next to the forward sweep's on the same robot (issue 13's done-when).

Targets are the tips of random feasible joint values whose equilibria are stable, with and without a
tip force; every IK answer is checked: position error <= 0.01 mm, joints within the limits and nesting
rules, stable equilibrium. Throughput is measured on a second call (compiled), blocked.

    python experiments/inverse_kinematics.py --count 500            # the 3-tube robot of the tests
    python experiments/inverse_kinematics.py --count 100 --robot huang2017
    python experiments/inverse_kinematics.py --count 100 --float32   # the same in single precision
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import time

import jax

jax.config.update("jax_enable_x64", "--float32" not in sys.argv)  # before any array exists

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import ctr_jax as ctr  # noqa: E402
from ctr_jax._inverse._joint_limits import feasible_joints  # noqa: E402

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "tests"))
from helpers import three_tube_robot  # noqa: E402

ACCURACY = 1e-5  # m: 0.01 mm


def timed(fn):
    start = time.perf_counter()
    out = jax.block_until_ready(fn())
    return out, time.perf_counter() - start


def run(robot, count, force, table_size, solver, seed):
    n = robot.num_tubes
    limits = ctr.JointLimits(translation_min=-0.8 * np.asarray(robot.lengths))
    feasible = feasible_joints(robot, limits)
    q = feasible.from_unit_box(jnp.asarray(np.random.default_rng(seed).uniform(size=(count, 2 * n))))
    loads = ctr.Loads(tip_force=jnp.array([0.0, force, 0.0]))
    joints = ctr.Joints(q[:, :n], q[:, n:])
    truth, first = timed(lambda: ctr.sweep(robot, joints, loads, solver=solver, progress=False))
    truth, forward = timed(lambda: ctr.sweep(robot, joints, loads, solver=solver, progress=False))
    stable = np.asarray(truth.stable)
    targets = np.asarray(truth.equilibrium.tip_position)[stable]
    # the table's joints are drawn independently of the targets' (another seed)
    table, table_seconds = timed(lambda: ctr.ik_seed_table(robot, loads, limits=limits, count=table_size,
                                                           solver=solver, seed=seed + 1000))
    ik, ik_first = timed(lambda: ctr.inverse_kinematics(robot, targets, loads, limits=limits, solver=solver,
                                                        table=table))
    ik, ik_seconds = timed(lambda: ctr.inverse_kinematics(robot, targets, loads, limits=limits, solver=solver,
                                                          table=table))
    error = np.asarray(ik.position_error)
    q_ik = jnp.concatenate([ik.joints.translation, ik.joints.rotation], -1)
    within = np.asarray(feasible.contains(q_ik))
    good = np.asarray(ik.converged) & (error <= ACCURACY) & within & np.asarray(ik.stable)
    print(f"tip force {force:g} N: {stable.sum()} of {count} random joints stable -> targets")
    print(f"  forward sweep: {count / forward:,.0f} equilibria/s (first call {first:.1f} s)")
    print(f"  seed table: {table.joints.shape[0]} stable of {table_size}, {table_seconds:.1f} s")
    print(f"  IK: {targets.shape[0] / ik_seconds:,.1f} targets/s (first call {ik_first:.1f} s), "
          f"ratio to forward {targets.shape[0] / ik_seconds / (count / forward):.3f} (target >= 0.05)")
    print(f"  converged <= 0.01 mm, within limits, stable: {good.mean():.2%} ({good.sum()} of {good.size}); "
          f"converged flag {np.mean(ik.converged):.2%}")
    print(f"  error median {np.nanmedian(error) * 1e3:.2e} mm, max {np.nanmax(error) * 1e3:.2e} mm; "
          f"all within limits {within.all()}; LM steps p50/p90/max "
          f"{np.percentile(np.asarray(ik.num_steps), [50, 90, 100]).astype(int).tolist()}; attempts used "
          f"{np.bincount(np.asarray(ik.attempt) + 1).tolist()} (-1, 0, 1, ...)")


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--count", type=int, default=500)
    parser.add_argument("--robot", default="three_tube", help="three_tube (tests' robot) or a preset name")
    parser.add_argument("--table-size", type=int, default=512)
    parser.add_argument("--num-steps", type=int, default=32)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--forces", type=float, nargs="+", default=[0.0, 0.5], help="tip forces (N, world y)")
    parser.add_argument("--float32", action="store_true", help="single precision (the solver's float32 "
                                                               "tolerances; the accuracy check stays 0.01 mm)")
    args = parser.parse_args()
    robot = three_tube_robot() if args.robot == "three_tube" else ctr.load_robot(args.robot)
    solver = ctr.ShootingSolver(num_steps=args.num_steps)
    precision = "float32" if args.float32 else "float64"
    print(f"robot {args.robot}, {args.count} targets per load, {precision}, {jax.devices()[0].platform}")
    for force in args.forces:
        run(robot, args.count, force, args.table_size, solver, args.seed)


if __name__ == "__main__":
    main()
