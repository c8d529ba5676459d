"""What XLA's CPU flags do to the solver's compile time and run time (the test suite's cost is mostly
compilation; tests/conftest.py sets two of the flags measured here).

Programs: a 3-tube robot (`--tubes 2`: the paper's Table 1 robot) under a 1 N tip force, `jax.jit`
of `ctr.solve(..., samples="tip")` with `stability="check"` (one solve), `stability="ensure"` (one
solve with the energy descent compiled in) and `stability="check"` vmapped over 256 base rotations.
Each program in a fresh process (no caches), with the default XLA flags, with
`--xla_cpu_use_fusion_emitters=false`, with that plus `--xla_backend_optimization_level` 1 and 0, and
with level 0 and `--xla_cpu_parallel_codegen_split_count=1` (no parallel LLVM code generation);
trace + lower, compile and the steady-state run time (minimum of 5 calls, outputs blocked) are
printed separately.

    python experiments/compile_flags.py [--programs check ensure check_vmap] [--tubes 3]
    taskset -c 0 python experiments/compile_flags.py    # one core, as each of the test suite's two workers
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time

_NO_FUSION = "--xla_cpu_use_fusion_emitters=false"
FLAGS = {"default": "", "no fusion emitters": _NO_FUSION,
         # LLVM's optimisation level of XLA's CPU backend (default 3): a test suite whose time is
         # compilation might trade run time for it
         "+ backend opt 1": _NO_FUSION + " --xla_backend_optimization_level=1",
         "+ backend opt 0": _NO_FUSION + " --xla_backend_optimization_level=0",
         # XLA splits the LLVM module into this many parts compiled on a thread pool (default: one per
         # core); where every core is busy compiling anyway (pytest-xdist workers), splitting is overhead
         "+ codegen split 1": (_NO_FUSION + " --xla_backend_optimization_level=0"
                               " --xla_cpu_parallel_codegen_split_count=1")}


def measure(program: str, num_tubes: int) -> str:
    """One program, compiled and run in this process: a line of figures."""
    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    import ctr_jax as ctr

    def tube(length, curved, kappa, ei, gj):
        return ctr.Tube(length=length, curved_length=curved, curvature=kappa, bending_stiffness=ei,
                        torsional_stiffness=gj)

    if num_tubes == 2:
        robot = ctr.Robot(tubes=(tube(0.084, 0.084, 1 / 0.060, 0.0202, 0.0156),) * 2)
    else:
        robot = ctr.Robot(tubes=(tube(0.084, 0.084, 1 / 0.060, 0.0202, 0.0156), tube(0.10, 0.06, 10.0, 0.01, 0.008),
                                 tube(0.12, 0.05, 12.0, 0.005, 0.004)))
    loads = ctr.Loads(tip_force=jnp.array([0.0, 1.0, 0.0]))
    translation = jnp.zeros(2) if num_tubes == 2 else jnp.array([0.0, -0.01, -0.02])
    solver = ctr.ShootingSolver(stability="ensure" if program == "ensure" else "check")

    def tip(rotation):
        return ctr.solve(robot, ctr.Joints(translation, rotation), loads, solver=solver, samples="tip").tip_position

    rotation = jnp.array([0.3, -0.5, 0.7])[:num_tubes]
    if program == "check_vmap":
        function, rotation = jax.jit(jax.vmap(tip)), jnp.linspace(-1.0, 1.0, 256)[:, None] * rotation
    else:
        function = jax.jit(tip)
    start = time.perf_counter()
    lowered = function.lower(rotation)
    traced = time.perf_counter()
    compiled = lowered.compile()
    done = time.perf_counter()
    jax.block_until_ready(compiled(rotation))
    runs = []
    for _ in range(5):
        begin = time.perf_counter()
        jax.block_until_ready(compiled(rotation))
        runs.append(time.perf_counter() - begin)
    return (f"trace+lower {traced - start:5.1f} s   compile {done - traced:5.1f} s   "
            f"run {min(runs) * 1e3:7.1f} ms")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--programs", nargs="+", default=["check", "ensure", "check_vmap"])
    parser.add_argument("--tubes", type=int, choices=(2, 3), default=3)
    parser.add_argument("--one", help=argparse.SUPPRESS)  # internal: measure one program here
    args = parser.parse_args()
    if args.one:
        print(measure(args.one, args.tubes), flush=True)
        return
    print(f"{args.tubes}-tube robot, float64, {os.cpu_count()} CPU cores")
    for program in args.programs:
        for name, flags in FLAGS.items():
            environment = dict(os.environ, XLA_FLAGS=(os.environ.get("XLA_FLAGS", "") + " " + flags).strip())
            command = [sys.executable, __file__, "--one", program, "--tubes", str(args.tubes)]
            line = subprocess.run(command, env=environment, check=True, capture_output=True, text=True).stdout.strip()
            print(f"{program:11s} {name:19s} {line}", flush=True)


if __name__ == "__main__":
    main()
