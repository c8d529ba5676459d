"""A `ctr.sweep` over several processes (issue 14): JAX's multi-controller runtime on this machine.

For each K of `--processes`, starts K processes on localhost (`jax.distributed.initialize` with a
localhost coordinator, one CPU device each, Gloo collectives); every process runs the same cold sweep
of the benchmark's Table 1 workload (random base rotations, relative angle within +/-120 deg, tip forces
up to 2 N; fast setting: 8 RK4 steps, step tolerance 1e-6, default stability "ensure", no retries) and
process 0 prints the first call (compilation and one run) and the steady state (fastest of `--repeats`
calls, results gathered on every process). The K = 1 run is the same program on one process.

    python experiments/distributed_sweep.py                       # 1 and 2 processes, 20,000 equilibria
    python experiments/distributed_sweep.py --processes 1 2 4 --batch 4000

On a cluster the worker part is the whole recipe: start one process per host (or per GPU) with the
environment JAX detects (SLURM, or `coordinator_address`, `num_processes`, `process_id`), call
`jax.distributed.initialize()`, then `ctr.sweep(...)` with the same arguments everywhere.
"""

from __future__ import annotations

import argparse
import os
import socket
import subprocess
import sys
import time


def worker(process_id: int, num_processes: int, port: int, batch: int, repeats: int) -> None:
    import jax

    jax.config.update("jax_enable_x64", True)
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(coordinator_address=f"localhost:{port}", num_processes=num_processes,
                               process_id=process_id, initialization_timeout=120)
    import jax.numpy as jnp
    import numpy as np

    import ctr_jax as ctr

    tube = ctr.Tube(length=0.084, curved_length=0.084, curvature=1 / 0.060, bending_stiffness=0.0202,
                    torsional_stiffness=0.0156)
    robot = ctr.Robot(tubes=(tube, tube))
    rng = np.random.default_rng(0)  # the draws of experiments/benchmark.py's cold batch
    base = rng.uniform(-np.pi, np.pi, batch)
    relative = rng.uniform(-np.deg2rad(120), np.deg2rad(120), batch)
    direction = rng.normal(size=(batch, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    forces = direction * rng.uniform(0, 2.0, (batch, 1))
    joints = ctr.Joints(jnp.zeros((batch, 2)), jnp.asarray(np.stack([base, base + relative], 1)))
    loads = ctr.Loads(tip_force=jnp.asarray(forces))
    solver = ctr.ShootingSolver(num_steps=8, rtol=1e-6, atol=1e-6, root_finder=ctr.Broyden(),
                                stability="ensure")

    def call():
        start = time.perf_counter()
        result = ctr.sweep(robot, joints, loads, solver=solver, progress=False, retry_with_load_steps=0,
                           retry_from_zero_guess=False)
        jax.block_until_ready(result.equilibrium.tip_position)
        return time.perf_counter() - start, result

    first, result = call()
    steady = min(call()[0] for _ in range(repeats))
    if process_id == 0:
        print(f"{num_processes} process(es), {len(jax.devices())} device(s): first call {first:.2f} s, steady state "
              f"{steady:.3f} s = {batch / steady:,.0f} equilibria/s; converged {float(np.mean(result.converged)):.2%}",
              flush=True)
        print(f"RATE {batch / steady}", flush=True)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def run_job(num_processes: int, batch: int, repeats: int) -> float:
    """Start the K worker processes, print process 0's figures, return its steady-state rate (1/s)."""
    port = _free_port()
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    env["XLA_FLAGS"] = " ".join(f for f in env.get("XLA_FLAGS", "").split()
                                if not f.startswith("--xla_force_host_platform_device_count"))
    command = [sys.executable, __file__, "--worker"]
    processes = [subprocess.Popen(command + [str(i), str(num_processes), str(port), str(batch), str(repeats)],
                                  env=env, stdout=subprocess.PIPE, text=True) for i in range(num_processes)]
    outputs = [process.communicate(timeout=3600)[0] for process in processes]
    if any(process.returncode for process in processes):
        raise RuntimeError(f"a process failed: return codes {[p.returncode for p in processes]}")
    rate = None
    for line in outputs[0].splitlines():
        if line.startswith("RATE "):
            rate = float(line.split()[1])
        else:
            print(line)
    return rate


def main() -> None:
    if len(sys.argv) > 1 and sys.argv[1] == "--worker":
        process_id, num_processes, port, batch, repeats = map(int, sys.argv[2:7])
        worker(process_id, num_processes, port, batch, repeats)
        return
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--processes", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--batch", type=int, default=20000)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    print(f"cold sweep of {args.batch} equilibria (Table 1 robot, fast setting, stability=ensure), float64, "
          f"{os.cpu_count()} CPU cores")
    rates = {k: run_job(k, args.batch, args.repeats) for k in args.processes}
    if 1 in rates and len(rates) > 1:
        print("scaling against 1 process: " + ", ".join(f"{k} processes {rate / rates[1]:.2f}x"
                                                        for k, rate in rates.items() if k != 1))


if __name__ == "__main__":
    main()
