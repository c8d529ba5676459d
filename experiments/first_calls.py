"""First-call (trace + compile + one run) and steady-state times of the library's main entry points, at
the library's defaults (stability "ensure", XLA's default flags, no persistent compilation cache),
in one fresh process, in this order:

- `ctr.sweep` of 4,000 random 2-tube configurations (the paper's Table 1 robot) at the fast setting
  (8 RK4 steps, Broyden, tolerance 1e-6), and of 400 staggered 3-tube ones at 32 steps (Newton);
- one `ctr.solve` and one `ctr.jacobian` of the Table 1 robot under a 0.5 N tip force.

Steady state: the fastest of 3 further sweeps, outputs blocked. The sum of the tips is printed so that
two versions of the code can be compared for equal results.

    python experiments/first_calls.py
"""

from __future__ import annotations

import pathlib
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent / "tests"))

import ctr_jax as ctr  # noqa: E402
from helpers import reference_robot, three_tube_robot  # noqa: E402


def timed(fn):
    start = time.perf_counter()
    out = jax.block_until_ready(fn())
    return out, time.perf_counter() - start


def main() -> None:
    rng = np.random.default_rng(0)
    for name, robot, n, count in (("2 tubes", reference_robot(), 2, 4000), ("3 tubes", three_tube_robot(), 3, 400)):
        tol = 1e-6 if n == 2 else None
        solver = ctr.ShootingSolver(num_steps=8 if n == 2 else 32, rtol=tol, atol=tol,
                                    root_finder=ctr.Broyden() if n == 2 else ctr.Newton())
        rotation = rng.uniform(-np.pi, np.pi, (count, n))
        translation = np.zeros((count, n))
        if n == 3:
            translation = np.stack([translation[:, 0], rng.uniform(-0.03, -0.02, count),
                                    rng.uniform(-0.06, -0.045, count)], 1)
        joints = ctr.Joints(jnp.asarray(translation), jnp.asarray(rotation))

        def run():
            return ctr.sweep(robot, joints, solver=solver, progress=False).equilibrium.tip_position

        _, first = timed(run)
        tips, steady = min((timed(run) for _ in range(3)), key=lambda pair: pair[1])
        print(f"sweep, {name}: first call {first:.1f} s, steady state {count / steady:,.0f} equilibria/s "
              f"(tip sum {float(np.nansum(tips)):.15e} m)", flush=True)
    joints = ctr.Joints(jnp.zeros(2), jnp.array([0.0, 1.0]))
    loads = ctr.Loads(tip_force=jnp.array([0.0, 0.5, 0.0]))
    _, first = timed(lambda: ctr.solve(reference_robot(), joints, loads).tip_position)
    print(f"one solve: first call {first:.1f} s")
    _, first = timed(lambda: ctr.jacobian(reference_robot(), joints, loads))
    print(f"one jacobian: first call {first:.1f} s")


if __name__ == "__main__":
    main()
