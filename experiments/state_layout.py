"""The rod state's layout in the integrator: its six leaves against one flat vector (`RodState.flat`).

The same numbers either way; XLA compiles different CPU programs. Measured here, in one process, on the
same configurations, for the two robots of `experiments/realtime.py` (8 RK4 steps, tolerance 1e-6):
- a vmapped batch of cold `ctr.solve`s (stability "check"), steady state (fastest of 3 calls, blocked)
  and first call, with the leaves (`solver`) and with the flat state (`solver.for_batches()`, what
  `ctr.sweep`'s programs use), and the largest tip difference between the two;
- a single warm `ctr.solve` (stability "off"), jitted on plain arrays, p50 / p99 over `--calls` calls
  along a random walk of the joints, each call warm from the root of the previous configuration.

    python experiments/state_layout.py                      # batch 2048, 1000 calls
    taskset -c 0 python experiments/state_layout.py         # one core
"""

from __future__ import annotations

import argparse
import os
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import ctr_jax as ctr  # noqa: E402
from ctr_jax._inverse._joint_limits import feasible_joints  # noqa: E402


def batch_rows(robot, solver, count):
    n = robot.num_tubes
    q = feasible_joints(robot, None).from_unit_box(jnp.asarray(np.random.default_rng(0).uniform(size=(count, 2 * n))))
    joints = ctr.Joints(q[:, :n], q[:, n:])
    loads = ctr.Loads(tip_force=jnp.array([0.0, -0.2, 0.0]))
    tips = {}
    for label, layout in (("leaves", solver), ("flat", solver.for_batches())):
        batch = jax.jit(jax.vmap(lambda j, s=layout: (lambda eq: (eq.tip_position, eq.converged, eq.stable))(
            ctr.solve(robot, j, loads, solver=s, samples="tip"))))
        start = time.perf_counter()
        tips[label] = [np.asarray(x) for x in jax.block_until_ready(batch(joints))]
        first = time.perf_counter() - start
        best = np.inf
        for _ in range(3):
            start = time.perf_counter()
            jax.block_until_ready(batch(joints))
            best = min(best, time.perf_counter() - start)
        print(f"  batch of {count} cold solves, {label:6s}: first call {first:5.1f} s, steady state {best:6.3f} s "
              f"= {count / best:8,.0f} equilibria/s")
    (tip_a, converged_a, stable_a), (tip_b, converged_b, stable_b) = tips["leaves"], tips["flat"]
    both = converged_a & converged_b
    difference = np.abs(tip_a - tip_b).max(axis=-1)[both]
    print(f"  converged leaves / flat {converged_a.sum()} / {converged_b.sum()}, stable {stable_a.sum()} / "
          f"{stable_b.sum()} of {count}; tips where both converged: largest difference {difference.max():.1e} m")


def latency_rows(robot, solver, calls):
    n = robot.num_tubes
    rng = np.random.default_rng(1)
    feasible = feasible_joints(robot, None)
    unit = np.clip(0.5 + np.cumsum(rng.normal(scale=2e-3, size=(calls + 1, 2 * n)), axis=0), 0.05, 0.95)
    path = feasible.from_unit_box(jnp.asarray(unit))
    force = jnp.array([0.0, -0.2, 0.0])
    off = ctr.ShootingSolver(num_steps=solver.num_steps, rtol=solver.rtol, atol=solver.atol, stability="off")
    roots = jax.jit(jax.vmap(lambda q: ctr.solve(robot, ctr.Joints(q[:n], q[n:]), ctr.Loads(tip_force=force),
                                                 solver=off, samples="tip").shooting_unknowns))(path)
    for label, layout in (("leaves", off), ("flat", off.for_batches())):
        @jax.jit
        def warm(q, f, u, s=layout):
            eq = ctr.solve(robot, ctr.Joints(q[:n], q[n:]), ctr.Loads(tip_force=f), solver=s, guess=u, samples="tip")
            return eq.tip_position, eq.shooting_unknowns

        jax.block_until_ready(warm(path[1], force, roots[0]))
        seconds = []
        for k in range(calls):
            args = jax.block_until_ready((path[k + 1], force, roots[k]))
            start = time.perf_counter()
            jax.block_until_ready(warm(*args))
            seconds.append(time.perf_counter() - start)
        us = np.asarray(seconds) * 1e6
        print(f"  single warm solve, {label:6s}: p50 {np.percentile(us, 50):6.1f} us, "
              f"p99 {np.percentile(us, 99):6.1f} us")


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=2048)
    parser.add_argument("--calls", type=int, default=1000)
    args = parser.parse_args()
    print(f"float64, {jax.devices()[0].platform}, CPUs available {len(os.sched_getaffinity(0))}")
    solver = ctr.ShootingSolver(num_steps=8, rtol=1e-6, atol=1e-6, stability="check")
    for name in ("huang2017", "nitinol3"):
        robot = ctr.load_robot(name)
        print(f"\n{name} ({robot.num_tubes} tubes, 8 RK4 steps)")
        batch_rows(robot, solver, args.batch)
        latency_rows(robot, solver, args.calls)


if __name__ == "__main__":
    main()
