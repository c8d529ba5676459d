"""Physical equilibria: what the stability verdict and the descent to stable equilibria cost, and how
many elements of a default sweep end on a stable equilibrium (checked independently).

Cost: the paper's Table 1 robot (random base rotations, relative angle within +/-120 deg, tip
forces up to 2 N; the benchmark's, 8 RK4 steps, Broyden, tol 1e-6) with `ShootingSolver(stability=...)`
"off", "check" and "ensure" (the default); first call (compile + run) and steady state separately.
Physical fraction: soft robots with long transmissions (the `comet_nylon` and `nitinol3` presets, two
tubes of the paper's section with a 50 mm transmission, and a soft 3-tube robot of our own) at random
joints over the full circle, no load, 32 steps: converged and stable fractions of the search alone
and of the default sweep. The independent check: elements that a default sweep calls stable are
re-solved by `ctr.solve_energy` (33 nodes) from it; each must stay (tip within 0.5 mm) with a
positive definite energy Hessian.

    python experiments/stability_cost.py [--batch 20000] [--soft 400] [--independent 200]
"""

from __future__ import annotations

import argparse
import dataclasses
import time


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=20000, help="Table-1 workload size")
    parser.add_argument("--soft", type=int, default=200, help="random configurations per soft robot")
    parser.add_argument("--independent", type=int, default=200, help="elements re-checked by solve_energy")
    parser.add_argument("--skip-cost", action="store_true", help="only the physical fractions of the soft robots")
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
                  f"{int(np.sum(second.start == ctr.Start.STABILISED))}")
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
    fast = ctr.ShootingSolver(num_steps=8, rtol=1e-6, atol=1e-6, root_finder=ctr.Broyden())
    if not args.skip_cost:
        print(f"Table 1 robot, {args.batch} cold solves (8 RK4 steps, Broyden, tol 1e-6), jax {jax.__version__}:")
        timed_sweeps(paper, ctr.Joints(jnp.zeros_like(rotation), rotation), ctr.Loads(tip_force=force), fast,
                     retry_with_load_steps=0, retry_from_zero_guess=False)

    reference = ctr.Tube(length=0.134, curved_length=0.084, curvature=1 / 0.060, bending_stiffness=0.0202,
                         torsional_stiffness=0.0156)  # the paper's section, 50 mm straight transmission
    soft3 = ctr.Robot(tubes=tuple(
        ctr.Tube(length=n, curved_length=c, curvature=k, bending_stiffness=ei, torsional_stiffness=ei / 1.3)
        for n, c, k, ei in [(0.25, 0.06, 8.0, 0.02), (0.35, 0.08, 10.0, 0.008), (0.45, 0.10, 14.0, 0.003)]))
    robots = {"comet_nylon": ctr.load_robot("comet_nylon"), "nitinol3": ctr.load_robot("nitinol3"),
              "twin tubes + 50 mm transmission": ctr.Robot(tubes=(reference, reference)),
              "soft3 (own: long transmissions, GJ = EI / 1.3)": soft3}
    solver = ctr.ShootingSolver(num_steps=32)
    total_stable = total = 0
    for name, robot in robots.items():
        n = args.soft
        joints = ctr.Joints(jnp.asarray(random_translations(robot, n, rng, name)),
                            jnp.asarray(rng.uniform(-np.pi, np.pi, (n, robot.num_tubes))))
        plain = ctr.sweep(robot, joints, solver=dataclasses.replace(solver, stability="check"), progress=False)
        result = ctr.sweep(robot, joints, solver=solver, progress=False, samples="backbone")
        stable = np.asarray(result.stable)
        picked = np.flatnonzero(stable)[: args.independent]
        eqs = jax.tree_util.tree_map(lambda x: jnp.asarray(x)[picked], result.equilibrium)
        check = jax.jit(jax.vmap(lambda j, eq, robot=robot: ctr.solve_energy(robot, j, ctr.Loads(), num_nodes=33,
                                                                            guess=eq)))
        start = time.perf_counter()
        minima = check(ctr.Joints(joints.translation[picked], joints.rotation[picked]), eqs)
        moved = np.linalg.norm(np.asarray(minima.equilibrium.tip_position - eqs.tip_position), axis=1) * 1e3
        confirmed = np.asarray(minima.converged & minima.stable) & (moved < 0.5)
        total_stable += int(stable.sum())
        total += n
        print(f"{name}: {n} random joints (rotations over the full circle), unloaded, 32 steps, default sweep "
              f"{result.seconds:.1f} s (first call):\n"
              f"  search alone (stability='check'): converged {np.mean(plain.converged):.1%}, stable "
              f"{np.mean(plain.stable):.1%}\n"
              f"  default ('ensure'): converged {np.mean(result.converged):.1%}, stable {stable.mean():.1%} "
              f"({int(np.sum(result.start == ctr.Start.STABILISED))} stabilised); not stable and flagged: "
              f"{int(np.sum(~stable))}\n"
              f"  independent check (solve_energy, 33 nodes, Hessian, {time.perf_counter() - start:.1f} s): "
              f"{int(confirmed.sum())}/{picked.size} of the elements called stable confirmed (tip moved "
              f"median {np.median(moved):.3f} mm, max {np.max(moved):.3f} mm)", flush=True)
    print(f"all soft robots: {total_stable}/{total} = {total_stable / total:.1%} of the elements stable")


def random_translations(robot, count, rng, name):
    """Translations (count, N) m that keep the nesting order: for `comet_nylon` within the COMET
    dataset's range (home to extended); else beta_1 in [-0.3 L_1, 0] and each inner tube's base
    behind its outer one's by up to the length difference (so the inner distal end stays beyond)."""
    import numpy as np

    if name == "comet_nylon":
        middle = rng.uniform(-0.080, -0.060, count)
        inner = np.maximum(rng.uniform(-0.160, -0.110, count), middle - 0.080)
        return np.stack([np.zeros(count), middle, inner], 1)
    lengths = np.asarray([float(t.length) for t in robot.tubes])
    beta = [rng.uniform(-0.3 * lengths[0], 0.0, count)]
    for i in range(1, len(lengths)):
        beta.append(beta[-1] - rng.uniform(0.0, 1.0, count) * (lengths[i] - lengths[i - 1]))
    return np.stack(beta, 1)


if __name__ == "__main__":
    main()
