"""First calls of single `ctr.solve`s whose root must be stabilised (default `stability="ensure"`), each case in
a fresh process (so every call compiles), on this checkout and, optionally, on another one in the same run.

    python experiments/first_call.py
    git worktree add /tmp/ctr-base <commit>
    python experiments/first_call.py --baseline /tmp/ctr-base

Cases (32 RK4 steps, float64, XLA's default flags):
- `half_turn`: the Table 1 robot at 0 / 180 deg, unloaded: the default-guess root is the straight, unstable
  shape; the searches around it find a bent minimum.
- `half_turn_across`: the same under a 0.05 N tip force across the half turn: the search from the default guess
  fails, so the energy descent runs (and not the searches around a root).
- `three_tube`: a staggered 3-tube robot (tests/helpers.py's) with its middle tube at 180 deg.

Per case: the first call (tracing, compilation and one run), the fastest of `--repeats` calls after it, and the
tip, whose digits must agree between checkouts where the same equilibrium is found.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]
CASES = ("half_turn", "half_turn_across", "three_tube")


def measure(repo: str, case: str, repeats: int) -> dict:
    """In this process: import ctr_jax from `repo`, solve `case` `1 + repeats` times, return the figures."""
    sys.path.insert(0, repo)
    import time

    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np

    import ctr_jax as ctr

    assert pathlib.Path(ctr.__file__).resolve().is_relative_to(pathlib.Path(repo).resolve()), ctr.__file__
    table1 = ctr.Tube(length=0.084, curved_length=0.084, curvature=1 / 0.060, bending_stiffness=0.0202,
                      torsional_stiffness=0.0156)
    loads = ctr.Loads()
    if case == "three_tube":
        robot = ctr.Robot(tubes=(
            ctr.Tube(length=0.15, curved_length=0.05, curvature=1 / 0.12, bending_stiffness=0.08,
                     torsional_stiffness=0.06),
            ctr.Tube(length=0.20, curved_length=0.07, curvature=1 / 0.09, bending_stiffness=0.03,
                     torsional_stiffness=0.023),
            ctr.Tube(length=0.25, curved_length=0.09, curvature=1 / 0.07, bending_stiffness=0.012,
                     torsional_stiffness=0.009)))
        joints = ctr.Joints(jnp.array([0.0, -0.03, -0.06]), jnp.deg2rad(jnp.array([0.0, 180.0, 0.0])))
    else:
        robot = ctr.Robot(tubes=(table1, table1))
        joints = ctr.Joints(jnp.zeros(2), jnp.deg2rad(jnp.array([0.0, 180.0])))
        if case == "half_turn_across":
            loads = ctr.Loads(tip_force=jnp.array([0.05, 0.0, 0.0]))
    solver = ctr.ShootingSolver(num_steps=32)
    start = time.perf_counter()
    eq = jax.block_until_ready(ctr.solve(robot, joints, loads, solver=solver))
    first = time.perf_counter() - start
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(ctr.solve(robot, joints, loads, solver=solver))
        best = min(best, time.perf_counter() - start)
    return {"case": case, "first_call_s": first, "warm_ms": 1e3 * best, "stable": bool(eq.stable),
            "stabilised": bool(eq.stabilised), "tip_m": np.asarray(eq.tip_position).tolist()}


def run_in_process(repo, case: str, repeats: int) -> dict:
    run = subprocess.run([sys.executable, __file__, "--measure", str(repo), "--case", case, "--repeats", str(repeats)],
                         check=True, env=dict(os.environ, PYTHONPATH=""), cwd=repo, capture_output=True, text=True)
    return json.loads(run.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--baseline", default=None, help="a checkout (git worktree) to run the same cases on")
    parser.add_argument("--cases", nargs="+", default=list(CASES), choices=CASES)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--measure", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--case", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.measure:
        print(json.dumps(measure(args.measure, args.case, args.repeats)))
        return
    print("case               checkout   first call   warm     stable  stabilised  tip (mm)")
    for case in args.cases:
        for name, repo in ([("baseline", args.baseline)] if args.baseline else []) + [("this", ROOT)]:
            row = run_in_process(repo, case, args.repeats)
            tip = " ".join(f"{1e3 * x:+.9f}" for x in row["tip_m"])
            print(f"{case:18s} {name:9s} {row['first_call_s']:9.1f} s {row['warm_ms']:7.1f} ms  "
                  f"{row['stable']!s:6s}  {row['stabilised']!s:10s}  {tip}", flush=True)


if __name__ == "__main__":
    main()
