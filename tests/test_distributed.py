"""`ctr.sweep` in a job of several processes (`jax.distributed.initialize()`, JAX's multi-controller
runtime): processes started here on localhost, with two CPU devices each, Gloo collectives. Every process
calls the sweep with the same arguments; each solves the shards of its own devices and gets the whole
result. Compared element by element with the single-process sweep of the same inputs, run here; a grid
written in blocks by the processes (`sweep_grid(output=...)`) is compared with the in-memory grid."""

import os
import socket
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest
import xarray as xr

import ctr_jax as ctr

WORKLOAD = textwrap.dedent("""
    import jax.numpy as jnp
    import numpy as np
    import ctr_jax as ctr

    ei, length = 0.02, 0.1

    def cantilever():
        # every part of the workload: a straight tube (EI 0.02 N m^2, 0.1 m), 16 RK4 steps, few Newton steps
        # (built when called: a worker creates no JAX array before jax.distributed.initialize and x64)
        robot = ctr.Robot(tubes=(ctr.Tube(length=length, curved_length=0.0, curvature=0.0, bending_stiffness=ei,
                                          torsional_stiffness=0.015),))
        return robot, ctr.ShootingSolver(num_steps=16, max_steps=8, stability="check")

    def sweeps(labels=("cold", "continuation"), **sweep_options):
        robot, solver = cantilever()
        # the cantilever under tip forces up to 60 EI / L^2: larger ones fail from the default guess
        # and are retried with load ramping (RAMPED), some fail even then (few Newton steps: 3 of 42)
        magnitude = np.linspace(0.0, 60.0, 14) * ei / length**2
        angle = np.linspace(0.0, np.pi, 3)
        forces = np.stack([np.cos(angle)[:, None] * magnitude, np.sin(angle)[:, None] * magnitude,
                           np.zeros((3, 14))], -1)  # (3 directions, 14 magnitudes, 3)
        joints = ctr.Joints(jnp.zeros(1), jnp.zeros(1))
        loads = ctr.Loads(tip_force=jnp.asarray(forces))
        # cold: the refilling slots (3 iterations per call; NaN guesses mark fresh slots), then the retries
        # in chunks; continuation: the lines sharded
        out = {}
        for label, options in (("cold", {"steps_per_call": 3}), ("continuation", {"continuation_axis": 1})):
            if label not in labels:
                continue
            result = ctr.sweep(robot, joints, loads, solver=solver, progress=False, chunk_size=8, **options,
                               **sweep_options)
            out.update({f"{label}_start": np.asarray(result.start), f"{label}_converged": np.asarray(result.converged),
                        f"{label}_steps": np.asarray(result.equilibrium.num_newton_steps),
                        f"{label}_tip": np.asarray(result.equilibrium.tip_position)})
        return out

    def grid(**grid_options):
        robot, solver = cantilever()
        # the same chunks on a grid of tip forces (x: 6 magnitudes, y: 2), for the blocks
        axes = {"tip_force[x]": np.linspace(0.0, 60.0, 6) * ei / length**2, "tip_force[y]": [0.0, 0.5]}
        return ctr.sweep_grid(robot, axes, solver=solver, progress=False, chunk_size=8, steps_per_call=3,
                              **grid_options)

    def inverse():
        robot, solver = cantilever()
        # tip forces estimated from tip positions, and the IK that puts the tip back
        # there under the force (4 elements, batches of 8)
        force = np.array([[0.5, 0.0, 0.0], [0.0, 0.8, 0.0], [0.3, -0.3, 0.0], [1.0, 0.0, 0.0]]) * ei / length**2
        joints = ctr.Joints(jnp.asarray([[-0.01], [-0.02], [-0.03], [0.0]]), jnp.zeros((4, 1)))
        loads = ctr.Loads(tip_force=jnp.asarray(force))
        tips = ctr.sweep(robot, joints, loads, solver=solver, chunk_size=8, progress=False).equilibrium.tip_position
        est = ctr.estimate_tip_force(robot, joints, tips, solver=solver, chunk_size=8)
        ik = ctr.inverse_kinematics(robot, tips, loads, solver=solver, table_size=16, chunk_size=8, max_attempts=2)
        return {"force": np.asarray(est.force), "force_converged": np.asarray(est.converged),
                "covariance": np.asarray(est.covariance), "ik_joints": np.asarray(ik.joints.translation),
                "ik_converged": np.asarray(ik.converged), "ik_error": np.asarray(ik.position_error)}
""")

WORKER = WORKLOAD + textwrap.dedent("""
    import sys
    process_id, num_processes, port, fail, path, labels, local = (int(sys.argv[1]), int(sys.argv[2]), sys.argv[3],
                                                                  sys.argv[4] == "1", sys.argv[5],
                                                                  sys.argv[6].split(","), int(sys.argv[7]))
    import jax
    jax.config.update("jax_enable_x64", True)
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(coordinator_address=f"localhost:{port}", num_processes=num_processes,
                               process_id=process_id, initialization_timeout=60, heartbeat_timeout_seconds=10,
                               shutdown_timeout_seconds=10)
    if fail and process_id == num_processes - 1:
        raise SystemExit("this process fails on purpose")
    assert jax.process_count() == num_processes and len(jax.local_devices()) == local
    assert len(jax.devices()) == num_processes * local
    out = sweeps([label for label in labels if label != "inverse"])
    if "inverse" in labels:
        out.update(inverse())
    np.savez(f"{path}-{process_id}.npz", **out)  # every process holds the whole result
    grid(output=f"{path}-grid", block_size=4)  # 3 blocks of 2 x 2, block k written by process k mod P
    print("ok", process_id, flush=True)
""")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def _run_job(num_processes: int, path="", fail: bool = False, timeout: float = 420.0, labels=("cold",),
             local_devices: int = 1):
    port = _free_port()
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    # `local_devices` CPU devices per process (the test suite's XLA_FLAGS stay, with that device count)
    env["XLA_FLAGS"] = " ".join([f for f in env.get("XLA_FLAGS", "").split()
                                 if not f.startswith("--xla_force_host_platform_device_count")]
                                + [f"--xla_force_host_platform_device_count={local_devices}"] * (local_devices > 1))
    processes = [subprocess.Popen([sys.executable, "-c", WORKER, str(i), str(num_processes), str(port),
                                   "1" if fail else "0", str(path), ",".join(labels),
                                   str(local_devices)], env=env, stdout=subprocess.PIPE,
                                  stderr=subprocess.PIPE, text=True) for i in range(num_processes)]
    outputs = []
    try:
        for process in processes:
            out, err = process.communicate(timeout=timeout)
            outputs.append((process.returncode, out, err))
    finally:
        for process in processes:
            process.kill()
    return outputs


@pytest.fixture(scope="module")
def single_process():
    namespace = {}
    exec(compile(WORKLOAD, "WORKLOAD", "exec"), namespace)
    return namespace["sweeps"](), namespace["grid"]()


# one job of 2 processes with 2 CPU devices each (4 devices): several processes and several devices per
# process at once. Every process of a job compiles every program, and this machine has two cores, so
# one job runs everything (cold sweep, continuation, inverse problems, grid blocks). Measured alone: the
# former pair, a 2 x 1-device job with everything and a 2 x 2-device job repeating the cold sweep and the
# grid, 94 + 27 s; this job 84 s
@pytest.mark.parametrize(("num_processes", "local_devices", "labels"),
                         [(2, 2, ("cold", "continuation", "inverse"))], ids=["2-processes-of-2-devices"])
def test_a_sweep_over_several_processes_equals_the_single_process_sweep(num_processes, local_devices, labels,
                                                                        single_process, tmp_path):
    outputs = _run_job(num_processes, tmp_path / "result", labels=labels, local_devices=local_devices)
    for i, (code, out, err) in enumerate(outputs):
        assert code == 0, err[-3000:]
        assert f"ok {i}" in out, out
    expected, expected_grid = single_process
    # the workload has retried and failed elements, so those paths are compared too
    assert np.any(expected["cold_start"] == ctr.Start.RAMPED) and not np.all(expected["cold_converged"])
    for i in range(num_processes):
        with np.load(tmp_path / f"result-{i}.npz") as got:
            for label in set(labels) - {"inverse"}:
                np.testing.assert_array_equal(got[f"{label}_start"], expected[f"{label}_start"])
                np.testing.assert_array_equal(got[f"{label}_converged"], expected[f"{label}_converged"])
                np.testing.assert_array_equal(got[f"{label}_steps"], expected[f"{label}_steps"])
                ok = expected[f"{label}_converged"]
                np.testing.assert_allclose(got[f"{label}_tip"][ok], expected[f"{label}_tip"][ok], rtol=0, atol=1e-12)
            if "inverse" in labels:
                # force estimation and IK over the processes' devices: the hidden truth, on every process
                force = np.array([[0.5, 0.0, 0.0], [0.0, 0.8, 0.0], [0.3, -0.3, 0.0], [1.0, 0.0, 0.0]]) * 2.0
                assert np.all(got["force_converged"]) and np.all(got["ik_converged"])
                np.testing.assert_allclose(got["force"], force, rtol=0, atol=1e-9)
                assert np.all(np.isfinite(got["covariance"][:, :2, :2]))
                assert np.all(got["ik_error"] < 1e-6)
                np.testing.assert_allclose(got["ik_joints"][:, 0], [-0.01, -0.02, -0.03, 0.0], rtol=0, atol=1e-4)
    # the grid written in blocks: each block by one process, together the single-process grid
    blocks = sorted((tmp_path / "result-grid").glob("block-*.nc"))
    assert len(blocks) == 3
    for k, block in enumerate(blocks):
        with xr.open_dataset(block) as data:
            assert data.attrs["block_index"] == k and data.attrs["written_by_process"] == k % num_processes
    got_grid = ctr.open_sweep(tmp_path / "result-grid")
    assert got_grid.sizes == expected_grid.sizes
    ok = expected_grid["converged"].values
    for name, value in expected_grid.data_vars.items():
        got, want = got_grid[name].values, value.values
        if want.dtype.kind == "f":  # the converged elements, to round-off (other programs than the single process's)
            np.testing.assert_allclose(got[ok], want[ok], rtol=1e-9, atol=1e-12, err_msg=name)
        else:
            np.testing.assert_array_equal(got, want, err_msg=name)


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
