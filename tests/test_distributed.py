"""`ctr.sweep` in a job of several processes (`jax.distributed.initialize()`, JAX's multi-controller
runtime): processes started here on localhost, CPU devices, Gloo collectives. Every process calls the
sweep with the same arguments; each solves the shards of its own devices and gets the whole result.
Compared element by element with the single-process sweep of the same inputs."""

import os
import socket
import subprocess
import sys
import textwrap
import time

WORKER = textwrap.dedent("""
    import sys
    process_id, num_processes, port, fail = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3], sys.argv[4] == "1"
    import jax
    jax.config.update("jax_enable_x64", True)
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(coordinator_address=f"localhost:{port}", num_processes=num_processes,
                               process_id=process_id, initialization_timeout=60, heartbeat_timeout_seconds=10,
                               shutdown_timeout_seconds=10)
    if fail and process_id == num_processes - 1:
        raise SystemExit("this process fails on purpose")
    import jax.numpy as jnp
    import numpy as np
    import ctr_jax as ctr
    assert jax.process_count() == num_processes and len(jax.local_devices()) == 1
    # a straight cantilever under tip forces up to 60 EI / L^2: larger ones fail from the default guess
    # and are retried with load ramping (RAMPED), some fail even then (few Newton steps: 3 of 42 measured)
    ei, length = 0.02, 0.1
    robot = ctr.Robot(tubes=(ctr.Tube(length=length, curved_length=0.0, curvature=0.0, bending_stiffness=ei,
                                      torsional_stiffness=0.015),))
    magnitude = np.linspace(0.0, 60.0, 14) * ei / length**2
    angle = np.linspace(0.0, np.pi, 3)
    forces = np.stack([np.cos(angle)[:, None] * magnitude, np.sin(angle)[:, None] * magnitude,
                       np.zeros((3, 14))], -1)  # (3 directions, 14 magnitudes, 3)
    joints = ctr.Joints(jnp.zeros(1), jnp.zeros(1))
    loads = ctr.Loads(tip_force=jnp.asarray(forces))
    solver = ctr.ShootingSolver(num_steps=16, max_newton_steps=8, stability="check")
    runs = {}
    # cold: the refilling slots (3 iterations per call; their NaN guesses mark fresh slots), then the
    # retries in chunks; continuation: lines sharded
    for label, options in (("cold", {"steps_per_call": 3}), ("continuation", {"continuation_axis": 1})):
        spread = ctr.sweep(robot, joints, loads, solver=solver, progress=False, chunk_size=8, **options)
        local = ctr.sweep(robot, joints, loads, solver=solver, progress=False, chunk_size=8,
                          devices=jax.local_devices(), **options)
        assert spread.shape == (3, 14)
        np.testing.assert_array_equal(spread.start, local.start)
        np.testing.assert_array_equal(spread.converged, local.converged)
        np.testing.assert_array_equal(spread.equilibrium.num_newton_steps, local.equilibrium.num_newton_steps)
        ok = np.asarray(local.converged)
        np.testing.assert_allclose(np.asarray(spread.equilibrium.tip_position)[ok],
                                   np.asarray(local.equilibrium.tip_position)[ok], rtol=0, atol=1e-12)
        runs[label] = local
    cold = runs["cold"]
    print("starts", sorted(set(np.asarray(cold.start).ravel().tolist())), "failed",
          int(np.sum(~np.asarray(cold.converged))), flush=True)
    print("ok", process_id, flush=True)
""")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def _run_job(num_processes: int, fail: bool = False, timeout: float = 420.0):
    port = _free_port()
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    # one device per process (the test suite's XLA_FLAGS stay, without a forced device count)
    env["XLA_FLAGS"] = " ".join(f for f in env.get("XLA_FLAGS", "").split()
                                if not f.startswith("--xla_force_host_platform_device_count"))
    processes = [subprocess.Popen([sys.executable, "-c", WORKER, str(i), str(num_processes), str(port),
                                   "1" if fail else "0"], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                  text=True) for i in range(num_processes)]
    outputs = []
    try:
        for process in processes:
            out, err = process.communicate(timeout=timeout)
            outputs.append((process.returncode, out, err))
    finally:
        for process in processes:
            process.kill()
    return outputs


def test_a_sweep_over_two_processes_equals_the_single_process_sweep():
    outputs = _run_job(2)
    for i, (code, out, err) in enumerate(outputs):
        assert code == 0, err[-3000:]
        assert f"ok {i}" in out, out
    # the workload has retried (RAMPED = 2) and failed elements, so those paths are compared too
    line = next(line for line in outputs[0][1].splitlines() if line.startswith("starts"))
    assert "2" in line.split("failed")[0] and int(line.split("failed")[1]) > 0, line


def test_a_failing_process_stops_the_job_with_an_error_instead_of_hanging():
    """Process 1 exits before the sweep: process 0, waiting for its shards, is stopped by JAX's
    coordination service (missed heartbeats / failed shutdown barrier: 10 s each here), with a message,
    within a bounded time (measured: 12 s)."""
    start = time.perf_counter()
    outputs = _run_job(2, fail=True, timeout=180.0)
    seconds = time.perf_counter() - start
    codes = [code for code, _, _ in outputs]
    assert codes[1] != 0 and codes[0] != 0, [(code, err[-500:]) for code, _, err in outputs]
    assert "fatal" in outputs[0][2].lower() or "died" in outputs[0][2].lower(), outputs[0][2][-2000:]
    assert seconds < 150, seconds
