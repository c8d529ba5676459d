"""Tip-force estimation with hidden truth: how large the error is, and whether the covariance says so.

    python experiments/force_estimation.py [--count 500] [--noise-mm 0.05] [--largest-force 1.0]

For the paper's robot (Huang et al. 2017, Table 1) and a 3-tube robot (outer to inner 150 / 200 /
250 mm, curved 50 / 70 / 90 mm, staggered): random joint values at which the unloaded robot is
stable, random tip forces (uniform direction, magnitude uniform in [0.1, 1] x the largest), the
equilibrium's tip position plus Gaussian noise; `ctr.estimate_tip_force` from that position. Prints
the converged and observable fractions, the median force error and the median predicted standard
deviation, the Mahalanobis distance d^2 = e^T C^-1 e (chi-squared with 3 degrees of freedom if the
covariance is calibrated: mean 3, 95% below 7.81), and the time (first call, then a second call).
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

import ctr_jax as ctr

jax.config.update("jax_enable_x64", True)

CHI2_3_95 = 7.815


def paper_robot() -> ctr.Robot:
    tube = ctr.Tube(length=0.084, curved_length=0.084, curvature=1 / 0.060, bending_stiffness=0.0202,
                    torsional_stiffness=0.0156)
    return ctr.Robot((tube, tube))


def three_tube_robot() -> ctr.Robot:
    sections = ((0.15, 0.05, 0.12, 0.08, 0.06), (0.20, 0.07, 0.09, 0.03, 0.023), (0.25, 0.09, 0.07, 0.012, 0.009))
    return ctr.Robot([ctr.Tube(length=length, curved_length=curved, curvature=1 / radius, bending_stiffness=ei,
                               torsional_stiffness=gj) for length, curved, radius, ei, gj in sections])


def random_joints(rng, robot: ctr.Robot, count: int) -> ctr.Joints:
    if robot.num_tubes == 2:
        return ctr.Joints(jnp.zeros((count, 2)), jnp.asarray(rng.uniform(-np.pi, np.pi, (count, 2))))
    translation = np.stack([np.zeros(count), rng.uniform(-0.03, -0.01, count), rng.uniform(-0.07, -0.04, count)], 1)
    outer = rng.uniform(-np.pi, np.pi, count)
    rotation = outer[:, None] + np.deg2rad(np.stack([np.zeros(count), rng.uniform(-60, 60, count),
                                                     rng.uniform(-60, 60, count)], 1))
    return ctr.Joints(jnp.asarray(translation), jnp.asarray(rotation))


def run(name: str, robot: ctr.Robot, args, rng) -> None:
    solver = ctr.ShootingSolver(num_steps=32)
    # joint values whose unloaded and loaded equilibria are stable (the force acts on a shape the robot holds)
    joints = random_joints(rng, robot, 2 * args.count)
    direction = rng.normal(size=(2 * args.count, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    forces = direction * rng.uniform(0.1, 1.0, (2 * args.count, 1)) * args.largest_force
    truth = ctr.sweep(robot, joints, ctr.Loads(tip_force=jnp.asarray(forces)), solver=solver, progress=False)
    keep = np.flatnonzero(np.asarray(truth.stable))[: args.count]
    joints = jax.tree_util.tree_map(lambda x: x[keep], joints)
    forces = forces[keep]
    tips = np.asarray(truth.equilibrium.tip_position)[keep]
    noise = args.noise_mm * 1e-3
    measured = tips + rng.normal(scale=noise, size=tips.shape)

    start = time.perf_counter()
    est = jax.block_until_ready(ctr.estimate_tip_force(robot, joints, measured, position_std=noise, solver=solver))
    first = time.perf_counter() - start
    start = time.perf_counter()
    jax.block_until_ready(ctr.estimate_tip_force(robot, joints, measured, position_std=noise, solver=solver))
    second = time.perf_counter() - start

    converged = np.asarray(est.converged)
    observable = np.asarray(est.observable) & converged
    error = np.asarray(est.force) - forces
    covariance = np.asarray(est.covariance)
    d2 = np.array([e @ np.linalg.solve(c, e) for e, c in zip(error[observable], covariance[observable])])
    sigma = np.sqrt(np.trace(covariance[observable], axis1=1, axis2=2))
    print(f"{name}: {len(keep)} stable configurations (of {2 * args.count} drawn), forces up to "
          f"{args.largest_force} N, noise {args.noise_mm} mm per coordinate")
    print(f"  converged {converged.mean():.1%}, observable {observable.sum() / max(converged.sum(), 1):.1%} "
          "of the converged")
    print(f"  |force error|: median {np.median(np.linalg.norm(error[converged], axis=1)):.4f} N, "
          f"90th percentile {np.percentile(np.linalg.norm(error[converged], axis=1), 90):.4f} N; "
          f"predicted sqrt(trace C): median {np.median(sigma):.4f} N")
    print(f"  Mahalanobis d^2 (observable): mean {d2.mean():.2f} (chi^2_3: 3), "
          f"{np.mean(d2 < CHI2_3_95):.1%} below the 95% quantile 7.81")
    print(f"  time: first call {first:.1f} s (compile + run), second call {second:.2f} s "
          f"({len(keep) / second:,.0f} estimates/s)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--count", type=int, default=500)
    parser.add_argument("--noise-mm", type=float, default=0.05)
    parser.add_argument("--largest-force", type=float, default=1.0)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    rng = np.random.default_rng(args.seed)
    print(f"jax {jax.__version__}, float64, {jax.devices()[0].platform}")
    run("paper robot (Table 1)", paper_robot(), args, rng)
    run("3-tube robot", three_tube_robot(), args, rng)


if __name__ == "__main__":
    main()
