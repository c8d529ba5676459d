"""Do Broyden's and Newton's iterations from the default guess end on the same equilibrium? The
benchmark's 3-tube workload, and what it would take to make them agree. (They need not: by default
`ShootingSolver(cold_root_finder=ctr.Newton())` searches from the default guess with Newton's iteration
whatever `root_finder` is; this script measures Broyden's own iteration from cold too,
`cold_root_finder=ctr.Broyden()`.)

1. `ctr.sweep` of the benchmark's 3-tube workload (`experiments/benchmark.py`: same seed, 24 RK4
   steps, step tolerance 1e-6, max_step 0.3, default retries, stability="ensure") with
   Broyden's and Newton's iteration (`root_finder` and `cold_root_finder` both): where both converged
   and their tips differ by more than 1e-6 m, each such element is listed (relative rotations,
   translations, force, start codes, iterations, which one was stabilised, tip distance) with the
   verdict of both results.
2. The raw root search (no retries, no stability) from the default guess on those elements and on
   the first 1,000 others: Newton, Broyden, and Broyden after k = 1, 2, 3 exact Newton steps, with
   the share of roots equal to Newton's (max |difference| of the scaled unknowns < 1e-4) and the
   steady-state time of each program on that batch (fastest of 3 calls, outputs blocked).

    python experiments/broyden_vs_newton.py [--batch 4000]
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import optimistix as optx  # noqa: E402

import ctr_jax as ctr  # noqa: E402
from ctr_jax._rod._integrate import RK4  # noqa: E402
from ctr_jax._rod._problem import rigid_guess, shooting_problem, shooting_residual  # noqa: E402
from ctr_jax._shooting._root_finders import ShootingBroyden, ShootingNewton  # noqa: E402

TOL, MAX_STEP, NUM_STEPS = 1e-6, 0.3, 24


def workload(batch: int):
    """The 3-tube robot, joints and tip forces of experiments/benchmark.py (its random draws, in order)."""
    rng = np.random.default_rng(0)
    rng.uniform(-np.pi, np.pi, batch)  # the 2-tube rows' draws, kept so that the 3-tube ones match
    rng.uniform(-np.deg2rad(120), np.deg2rad(120), batch)
    direction = rng.normal(size=(batch, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    forces = direction * rng.uniform(0, 2.0, (batch, 1))
    lines = max(1, batch // 64)
    rng.uniform(-np.pi, np.pi, lines)
    rng.uniform(0, 2.0, (lines, 1))
    robot = ctr.Robot(tubes=(
        ctr.Tube(length=0.15, curved_length=0.05, curvature=1 / 0.12, bending_stiffness=0.08, torsional_stiffness=0.06),
        ctr.Tube(length=0.20, curved_length=0.07, curvature=1 / 0.09, bending_stiffness=0.03,
                 torsional_stiffness=0.023),
        ctr.Tube(length=0.25, curved_length=0.09, curvature=1 / 0.07, bending_stiffness=0.012,
                 torsional_stiffness=0.009)))
    beta1 = rng.uniform(-0.03, 0.0, batch)
    beta2 = beta1 - rng.uniform(0.0, 0.04, batch)
    beta3 = beta2 - rng.uniform(0.0, 0.04, batch)
    translation = np.stack([beta1, beta2, beta3], 1)
    outer = rng.uniform(-np.pi, np.pi, (batch, 1))
    rotation = np.concatenate([outer, outer + rng.uniform(-1, 1, (batch, 2)) * np.deg2rad(120)], 1)
    return robot, translation, rotation, forces


def raw_search(robot, newton_steps: int, method: str):
    """jit(vmap) of the root search from the default guess: `newton_steps` exact Newton steps, then `method`."""
    def one(translation, rotation, force):
        problem = shooting_problem(robot, ctr.Joints(translation, rotation), ctr.Loads(tip_force=force), NUM_STEPS)
        args, unknowns, steps = (problem, RK4()), rigid_guess(problem), 0
        newton = ShootingNewton(rtol=TOL, atol=TOL, max_step=MAX_STEP)
        if newton_steps:
            first = optx.root_find(shooting_residual, newton, unknowns, args=args, max_steps=newton_steps, throw=False)
            unknowns, steps = first.value, first.stats["num_steps"]
        finder = newton if method == "newton" else ShootingBroyden(rtol=TOL, atol=TOL, max_step=MAX_STEP)
        found = optx.root_find(shooting_residual, finder, unknowns, args=args, max_steps=30, throw=False)
        return found.value, found.result == optx.RESULTS.successful, steps + found.stats["num_steps"]
    return jax.jit(jax.vmap(one))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=4000)
    args = parser.parse_args()
    robot, translation, rotation, forces = workload(args.batch)
    joints = ctr.Joints(jnp.asarray(translation), jnp.asarray(rotation))
    loads = ctr.Loads(tip_force=jnp.asarray(forces))
    fast = ctr.ShootingSolver(num_steps=NUM_STEPS, rtol=TOL, atol=TOL, max_step=MAX_STEP, stability="ensure")
    results = {}
    for method, root_finder in (("broyden", ctr.Broyden()), ("newton", ctr.Newton())):
        results[method] = ctr.sweep(robot, joints, loads, progress=False,
                                    solver=dataclasses.replace(fast, root_finder=root_finder,
                                                               cold_root_finder=root_finder))
        r = results[method]
        print(f"sweep, {method}: {r.seconds:.1f} s (compile included), converged {np.mean(r.converged):.2%}, "
              f"stable {np.mean(r.stable):.2%}", flush=True)
    b, n = results["broyden"], results["newton"]
    apart = np.linalg.norm(np.asarray(b.equilibrium.tip_position - n.equilibrium.tip_position), axis=1)
    both = np.asarray(b.converged) & np.asarray(n.converged)
    differ = np.flatnonzero(both & (apart > 1e-6))
    both_stable = np.asarray(b.stable)[differ] & np.asarray(n.stable)[differ]
    print(f"both converged {both.sum()} of {args.batch}; different equilibria {differ.size} "
          f"({differ.size / max(1, both.sum()):.2%}), both stable in {both_stable.sum()}; tips apart median "
          f"{np.median(apart[differ]) * 1e3 if differ.size else 0:.1f} mm")
    print("element: rotations of tubes 2, 3 relative to tube 1 (deg); translations (mm); |F| (N); "
          "start codes B/N; iterations B/N; stabilised B/N; tips apart (mm)")
    for i in differ:
        relative = np.rad2deg(rotation[i, 1:] - rotation[i, 0])
        print(f"  {i:5d}: {relative.round(0)}; {(translation[i] * 1e3).round(1)}; {np.linalg.norm(forces[i]):.2f}; "
              f"{int(b.start[i])}/{int(n.start[i])}; {int(b.equilibrium.num_newton_steps[i])}/"
              f"{int(n.equilibrium.num_newton_steps[i])}; {bool(b.equilibrium.stabilised[i])}/"
              f"{bool(n.equilibrium.stabilised[i])}; {apart[i] * 1e3:.1f}")

    sample = np.concatenate([differ, np.setdiff1d(np.arange(min(1000, args.batch)), differ)])
    inputs = [jnp.asarray(x[sample]) for x in (translation, rotation, forces)]
    reference, reference_ok, _ = raw_search(robot, 0, "newton")(*inputs)
    for newton_steps, method in ((0, "newton"), (0, "broyden"), (1, "broyden"), (2, "broyden"), (3, "broyden")):
        fn = raw_search(robot, newton_steps, method)
        jax.block_until_ready(fn(*inputs))
        times = []
        for _ in range(3):
            start = time.perf_counter()
            roots, ok, steps = jax.block_until_ready(fn(*inputs))
            times.append(time.perf_counter() - start)
        same = (np.max(np.abs(np.asarray(roots - reference)), axis=1) < 1e-4) & np.asarray(ok & reference_ok)
        print(f"raw search, {newton_steps} Newton steps then {method}: converged {np.mean(ok):.2%}, iterations mean "
              f"{np.mean(steps):.2f}; Newton's root on {same[:differ.size].sum()} of the {differ.size} listed and on "
              f"{same[differ.size:].sum()} of {np.sum(np.asarray(ok & reference_ok)[differ.size:])} others; "
              f"{min(times):.3f} s for {sample.size}")


if __name__ == "__main__":
    main()
