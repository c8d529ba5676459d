"""Physical equilibria: what the stability verdict and the descent to stable equilibria cost, and how
many elements of a default sweep end on a stable equilibrium (checked independently).

Workloads: the paper's Table 1 robot (random base rotations, relative angle within +/-120 deg, tip
forces up to 2 N; the benchmark's, 8 RK4 steps, Broyden, tol 1e-6), and the `comet_nylon` preset
(soft nylon tubes with long transmissions) at random joints over the full circle, no load, 32 steps.
Each sweep runs with `ShootingSolver(stability=...)` "off", "check" and "ensure" (the default);
first call (compile + run) and steady state are reported separately. The independent check: every
element that a default sweep calls stable is re-solved by `ctr.solve_energy` (33 nodes) from it; it
must stay (tip within 0.5 mm) with a positive definite energy Hessian.

    python experiments/stability_cost.py [--batch 20000] [--soft 400] [--independent 200]
"""

from __future__ import annotations

import argparse
import dataclasses
import time


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=20000, help="Table-1 workload size")
    parser.add_argument("--soft", type=int, default=400, help="comet_nylon random configurations")
    parser.add_argument("--independent", type=int, default=200, help="elements re-checked by solve_energy")
    args = parser.parse_args()

    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np

    import ctr_jax as ctr

    def timed_sweeps(robot, joints, loads, solver, **kwargs):
        out = {}
        for mode in ("off", "check", "ensure"):
            settings = dataclasses.replace(solver, stability=mode)
            first = ctr.sweep(robot, joints, loads, solver=settings, progress=False, **kwargs)
            second = ctr.sweep(robot, joints, loads, solver=settings, progress=False, **kwargs)
            out[mode] = (first, second)
        base = out["off"][1].seconds
        for mode, (first, second) in out.items():
            count = second.start.size
            print(f"  stability={mode:6s}: first call {first.seconds:6.2f} s, steady {second.seconds:7.3f} s = "
                  f"{count / second.seconds:9,.0f}/s ({second.seconds / base:.2f}x off); converged "
                  f"{np.mean(second.converged):.2%}, stable {np.mean(second.stable):.2%}, stabilised "
                  f"{int(np.sum(second.start == ctr.STABILISED))}")
        return out

    rng = np.random.default_rng(0)
    tube = ctr.Tube(length=0.084, curved_length=0.084, curvature=1 / 0.060, bending_stiffness=0.0202,
                    torsional_stiffness=0.0156)
    paper = ctr.Robot(tubes=(tube, tube))
    base = rng.uniform(-np.pi, np.pi, args.batch)
    relative = rng.uniform(-np.deg2rad(120), np.deg2rad(120), args.batch)
    rotation = jnp.asarray(np.stack([base, base + relative], 1))
    direction = rng.normal(size=(args.batch, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    force = jnp.asarray(direction * rng.uniform(0, 2.0, (args.batch, 1)))
    fast = ctr.ShootingSolver(num_steps=8, rtol=1e-6, atol=1e-6, method="broyden")
    print(f"Table 1 robot, {args.batch} cold solves (8 RK4 steps, Broyden, tol 1e-6), jax {jax.__version__}:")
    timed_sweeps(paper, ctr.Joints(jnp.zeros_like(rotation), rotation), ctr.Loads(tip_force=force), fast,
                 retry_with_load_steps=0, retry_from_zero_guess=False)

    soft = ctr.load_robot("comet_nylon")
    n = args.soft
    # translations within the COMET dataset's range (home to extended), nesting order kept
    middle = rng.uniform(-0.080, -0.060, n)
    inner = np.maximum(rng.uniform(-0.160, -0.110, n), middle - 0.080)
    translation = jnp.asarray(np.stack([np.zeros(n), middle, inner], 1))
    joints = ctr.Joints(translation, jnp.asarray(rng.uniform(-np.pi, np.pi, (n, 3))))
    solver = ctr.ShootingSolver(num_steps=32)
    print(f"comet_nylon, {n} random joints (rotations over the full circle), unloaded, 32 steps, Newton, "
          "default retries:")
    sweeps = timed_sweeps(soft, joints, ctr.Loads(), solver, samples="backbone")
    result = sweeps["ensure"][1]
    stable = np.flatnonzero(np.asarray(result.stable))[: args.independent]
    eqs = jax.tree_util.tree_map(lambda x: jnp.asarray(x)[stable], result.equilibrium)
    picked = ctr.Joints(translation[stable], joints.rotation[stable])
    check = jax.jit(jax.vmap(lambda j, eq: ctr.solve_energy(soft, j, ctr.Loads(), num_nodes=33, guess=eq)))
    start = time.perf_counter()
    minima = check(picked, eqs)
    moved = np.linalg.norm(np.asarray(minima.equilibrium.tip_position - eqs.tip_position), axis=1) * 1e3
    confirmed = np.asarray(minima.converged & minima.stable) & (moved < 0.5)
    print(f"  independent check (solve_energy, 33 nodes, from {stable.size} elements called stable, "
          f"{time.perf_counter() - start:.1f} s): {int(confirmed.sum())} confirmed stable minima "
          f"(tip moved median {np.median(moved):.3f} mm, max {np.max(moved):.3f} mm)")
    print(f"  => {np.mean(result.stable):.2%} of all elements on an equilibrium called stable, "
          f"{np.mean(result.stable) * confirmed.mean():.2%} confirmed independently (extrapolated); "
          f"every other element is flagged (stable False): {int(np.sum(~np.asarray(result.stable)))}")


if __name__ == "__main__":
    main()
