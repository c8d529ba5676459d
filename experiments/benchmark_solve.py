"""Time one equilibrium and a batch of equilibria of the paper's Table 1 robot.

Prints compile time and steady-state time separately (outputs blocked with
`jax.block_until_ready`), the accuracy against shared/reference/huang2017-table1.md, and the same
solve with the SciPy implementation in `ctr_jax.scipy_reference` for scale.

    python experiments/benchmark_solve.py                # float64, batch of 1,000
    python experiments/benchmark_solve.py --float32
    python experiments/benchmark_solve.py --batch 10000 --num-steps 16
"""

from __future__ import annotations

import argparse
import platform
import time

import jax
import numpy as np

REFERENCE = [  # tip force (N), alpha outer/inner (deg), tip (mm)
    ((0, 0, 0), (-30, 30), (0, -47.2835, 61.9023)),
    ((0, 1, 0), (-30, 30), (0, -45.0012, 64.1778)),
    ((0, 5, 0), (-30, 30), (0, -31.4903, 74.2967)),
    ((0, -5, 0), (-30, 30), (0, -54.7977, 52.7715)),
    ((1, 0, 0), (-30, 30), (4.7566, -47.1497, 61.7974)),
    ((5, 0, 0), (-30, 30), (21.9861, -44.3630, 59.5975)),
    ((0, 0, -1), (0, 90), (32.6364, -32.6364, 62.9299)),
]


def timed(fn, *args):
    start = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    return out, time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=1000)
    parser.add_argument("--num-steps", type=int, default=32)
    parser.add_argument("--float32", action="store_true")
    parser.add_argument("--max-force", type=float, default=2.0, help="N, random tip forces up to this")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    jax.config.update("jax_enable_x64", not args.float32)

    import jax.numpy as jnp

    import ctr_jax as ctr
    from ctr_jax.scipy_reference import TubeSpec, solve_equilibrium

    tube = ctr.Tube(length=0.084, curved_length=0.084, curvature=1 / 0.060, bending_stiffness=0.0202,
                    torsional_stiffness=0.0156)
    robot = ctr.Robot(tubes=(tube, tube))
    solver = ctr.ShootingSolver(num_steps=args.num_steps)
    dtype = jnp.float32 if args.float32 else jnp.float64
    print(f"machine: {platform.processor() or platform.machine()}, {jax.devices()[0].device_kind}, "
          f"jax {jax.__version__}, ctr_jax {ctr.__version__}, {jnp.dtype(dtype).name}, "
          f"{args.num_steps} RK4 steps")

    def solve_one(rotation, force):
        return ctr.solve(robot, ctr.Joints(jnp.zeros(2, dtype), rotation), ctr.Loads(tip_force=force),
                         solver=solver, samples="tip")

    rotation = jnp.deg2rad(jnp.asarray([-30.0, 30.0], dtype))
    force = jnp.asarray([0.0, 1.0, 0.0], dtype)
    single = jax.jit(solve_one)
    _, first = timed(single, rotation, force)
    steady = min(timed(single, rotation, force)[1] for _ in range(20))
    print(f"single solve: first call (compile) {first:.2f} s, steady state {steady * 1e3:.3f} ms")

    # accuracy against the reference table
    single = jax.jit(solve_one)
    worst = 0.0
    for force, alpha, tip_mm in REFERENCE:
        eq = single(jnp.deg2rad(jnp.asarray(alpha, dtype)), jnp.asarray(force, dtype))
        worst = max(worst, float(np.max(np.abs(np.asarray(eq.tip_position, float) * 1e3 - tip_mm))))
    print(f"reference table: max tip error {worst:.2e} mm over {len(REFERENCE)} cases")

    rng = np.random.default_rng(0)
    base = rng.uniform(-np.pi, np.pi, args.batch)
    relative = rng.uniform(-np.deg2rad(120), np.deg2rad(120), args.batch)
    rotations = jnp.asarray(np.stack([base, base + relative], 1), dtype)
    direction = rng.normal(size=(args.batch, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    forces = jnp.asarray(direction * rng.uniform(0, args.max_force, (args.batch, 1)), dtype)
    batched = jax.jit(jax.vmap(solve_one))
    out, first = timed(batched, rotations, forces)
    steady = min(timed(batched, rotations, forces)[1] for _ in range(args.repeats))
    print(f"batch of {args.batch}: first call (compile + run) {first:.2f} s, steady state {steady:.3f} s "
          f"= {args.batch / steady:,.0f} equilibria/s; converged {float(np.mean(out.converged)):.1%}, "
          f"Newton steps max {int(np.max(out.num_newton_steps))}")

    spec = TubeSpec(length=0.084, bending_stiffness=0.0202, torsional_stiffness=0.0156,
                    section_starts=(0.0, 0.0), section_curvatures=((0.0, 0.0), (1 / 0.060, 0.0)))
    count = 5
    start = time.perf_counter()
    for i in range(count):
        solve_equilibrium(tubes=[spec, spec], translation=[0.0, 0.0], rotation=np.asarray(rotations[i]),
                          tip_force=np.asarray(forces[i], float), rtol=1e-10, atol=1e-10, root_tol=1e-10)
    scipy_time = (time.perf_counter() - start) / count
    print(f"SciPy reference solver (solve_ivp DOP853 + root, rtol 1e-10): {scipy_time * 1e3:.1f} ms per "
          f"equilibrium; batched JAX is {scipy_time * args.batch / steady:,.0f}x faster")


if __name__ == "__main__":
    main()
