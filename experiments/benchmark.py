"""Throughput, compile time and memory of batched equilibria (the figures of docs/benchmarks.md).

Workload (issue 7): the paper's Table 1 robot, random base rotations with relative angle within +/-120
deg, random tip forces up to 2 N, cold starts; the same with continuation along a grid axis; a 3-tube
robot with staggered transitions (and whether Broyden and Newton end on the same stable equilibrium
there, with the default `cold_root_finder` and with Broyden's iteration from cold too), and inverse
kinematics there under a 0.5 N tip force next to the forward sweep of the same joints; one solve; the
SciPy implementation of the same model (`tests/scipy_reference.py`) as the baseline, measured in the
same run. Compile time and steady state are timed separately, outputs blocked with
`jax.block_until_ready`; the 2-tube steady-state figures are the fastest of `--repeats` (5) identical
calls, the 3-tube and IK ones a single call each.

Every row names its `ShootingSolver(stability=...)` setting (the default is "ensure"). The cost of
the stability verdict (issue 15): the Table 1 cold batch with stability "off", "check" and "ensure",
and the `comet_nylon` preset at `--soft` random joints (rotations over the full circle, translations
within the COMET dataset's range as in `experiments/stability_cost.py`), unloaded, "off" against
"ensure".

    python experiments/benchmark.py                   # float64, CPU, all figures
    python experiments/benchmark.py --devices 2       # shard batches over 2 host devices (cores)
    python experiments/benchmark.py --processes 2     # only: the cold sweep on 1 and 2 processes (jax.distributed)
    python experiments/benchmark.py --batch 1000000 --chunk 262144   # on a GPU
    python experiments/benchmark.py --batch 256 --soft 32 --scipy-count 1 --ik 32 --ik-table 64   # smoke run
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import pathlib
import platform
import time

REFERENCE = [  # tip force (N), alpha outer/inner (deg), tip (mm)
    ((0, 0, 0), (-30, 30), (0, -47.2835, 61.9023)),
    ((0, 1, 0), (-30, 30), (0, -45.0012, 64.1778)),
    ((0, 5, 0), (-30, 30), (0, -31.4903, 74.2967)),
    ((0, -5, 0), (-30, 30), (0, -54.7977, 52.7715)),
    ((1, 0, 0), (-30, 30), (4.7566, -47.1497, 61.7974)),
    ((5, 0, 0), (-30, 30), (21.9861, -44.3630, 59.5975)),
    ((0, 0, -1), (0, 90), (32.6364, -32.6364, 62.9299)),
]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=20000, help="equilibria per throughput figure")
    parser.add_argument("--chunk", type=int, default=None,
                        help="equilibria per compiled call (default: ctr.sweep's, 1024 on CPU)")
    parser.add_argument("--num-steps", type=int, default=8, help="RK4 steps over the robot (fast setting)")
    parser.add_argument("--tol", type=float, default=1e-6, help="Newton step tolerance (fast setting)")
    parser.add_argument("--method", choices=("broyden", "newton"), default="broyden",
                        help="shooting iteration of the fast setting (the other one is measured too, cold)")
    parser.add_argument("--devices", type=int, default=1, help="host devices to shard over (CPU cores)")
    parser.add_argument("--float32", action="store_true")
    parser.add_argument("--scipy-count", type=int, default=5)
    parser.add_argument("--soft", type=int, default=200,
                        help="comet_nylon random configurations for the stability-cost rows")
    parser.add_argument("--ik", type=int, default=200, help="random joints whose stable tips are the IK targets")
    parser.add_argument("--ik-table", type=int, default=256, help="IK seed table entries")
    parser.add_argument("--repeats", type=int, default=5,
                        help="timed calls per 2-tube steady-state figure (the fastest is reported)")
    parser.add_argument("--processes", type=int, default=None,
                        help="only the multi-process figures: the cold sweep on 1 and on K processes of this "
                        "machine (jax.distributed; experiments/distributed_sweep.py)")
    args = parser.parse_args()
    if args.processes:
        import subprocess
        import sys

        script = pathlib.Path(__file__).with_name("distributed_sweep.py")
        counts = ["1"] if args.processes == 1 else ["1", str(args.processes)]
        subprocess.run([sys.executable, str(script), "--processes", *counts, "--batch", str(args.batch)], check=True)
        return
    if args.devices > 1:
        os.environ["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={args.devices}"

    import jax

    jax.config.update("jax_enable_x64", not args.float32)
    import sys

    import jax.numpy as jnp
    import numpy as np

    import ctr_jax as ctr

    # the SciPy reference solver is a test oracle, not part of the package: it lives in tests/
    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "tests"))
    from scipy_reference import TubeSpec, solve_equilibrium

    dtype = jnp.float32 if args.float32 else jnp.float64
    chunk = args.chunk or (1024 if jax.devices()[0].platform == "cpu" else 65536)  # ctr.sweep's default
    devices = jax.devices()[: args.devices] if args.devices > 1 else None
    tube = ctr.Tube(length=0.084, curved_length=0.084, curvature=1 / 0.060, bending_stiffness=0.0202,
                    torsional_stiffness=0.0156)
    robot = ctr.Robot(tubes=(tube, tube))
    # every solver names its stability setting ("ensure" is ctr.ShootingSolver's default)
    root_finders = {"newton": ctr.Newton(), "broyden": ctr.Broyden()}
    fast = ctr.ShootingSolver(num_steps=args.num_steps, rtol=args.tol, atol=args.tol,
                              root_finder=root_finders[args.method], stability="ensure")
    other_method = "newton" if args.method == "broyden" else "broyden"
    # the fine reference solves: tolerance 1e-12 in float64; float32 cannot reach it (its default, 1e-4)
    fine_tol = None if args.float32 else 1e-12
    fine = ctr.ShootingSolver(num_steps=256, rtol=fine_tol, atol=fine_tol, stability="ensure")
    print(f"machine: {platform.machine()} {os.cpu_count()} cores, {jax.devices()[0].device_kind} x "
          f"{len(devices or jax.devices()[:1])}, jax {jax.__version__}, ctr_jax {ctr.__version__}, "
          f"{jnp.dtype(dtype).name}; fast setting: {args.num_steps} RK4 steps, {args.method}, step tol {args.tol:g}, "
          f"stability={fast.stability}")

    def solve_one(rotation, force, solver=fast):
        return ctr.solve(robot, ctr.Joints(jnp.zeros(2, dtype), rotation), ctr.Loads(tip_force=force),
                         solver=solver, samples="tip")

    # one solve, default settings, compile and steady state
    single = jax.jit(lambda r, f: solve_one(r, f, ctr.ShootingSolver(stability="ensure")))
    r0, f0 = jnp.deg2rad(jnp.asarray([-30.0, 30.0], dtype)), jnp.asarray([0.0, 1.0, 0.0], dtype)
    start = time.perf_counter()
    jax.block_until_ready(single(r0, f0))
    compile_single = time.perf_counter() - start
    times = []
    for _ in range(20):
        start = time.perf_counter()
        jax.block_until_ready(single(r0, f0))
        times.append(time.perf_counter() - start)
    default_tol = "1e-4" if args.float32 else "1e-8"
    print(f"one solve (default: 32 steps, tol {default_tol}, stability=ensure): first call {compile_single:.2f} s, "
          f"steady state {min(times) * 1e3:.3f} ms")

    # cost of the compliance (6 implicit tangents) against one solve, batched, default settings
    default = ctr.ShootingSolver(stability="ensure")
    rot_batch = jnp.deg2rad(jnp.asarray(np.random.default_rng(5).uniform(-60, 60, (1000, 2)), dtype))
    joints_batch = ctr.Joints(jnp.zeros_like(rot_batch), rot_batch)
    loads_one = ctr.Loads(tip_force=jnp.asarray([0.0, 1.0, 0.0], dtype))
    timings = {}
    for name, fn in [("solve", lambda j: ctr.solve(robot, j, loads_one, solver=default, samples="tip").tip_position),
                     ("compliance", lambda j: ctr.compliance(robot, j, loads_one, solver=default)),
                     ("jacobian", lambda j: ctr.jacobian(robot, j, loads_one, solver=default))]:
        batched_fn = jax.jit(jax.vmap(fn))
        jax.block_until_ready(batched_fn(joints_batch))
        calls = []
        for _ in range(args.repeats):
            start = time.perf_counter()
            jax.block_until_ready(batched_fn(joints_batch))
            calls.append(time.perf_counter() - start)
        timings[name] = min(calls)
    print(f"batch of 1000, default settings (stability=ensure): solve {timings['solve']:.3f} s "
          f"({1000 / timings['solve']:,.0f}/s), "
          f"compliance {timings['compliance']:.3f} s = {timings['compliance'] / timings['solve']:.2f} solves, "
          f"jacobian {timings['jacobian']:.3f} s = {timings['jacobian'] / timings['solve']:.2f} solves")

    # accuracy of the fast setting against the reference table
    worst = 0.0
    for force, alpha, tip_mm in REFERENCE:
        eq = jax.jit(solve_one)(jnp.deg2rad(jnp.asarray(alpha, dtype)), jnp.asarray(force, dtype))
        worst = max(worst, float(np.max(np.abs(np.asarray(eq.tip_position, float) * 1e3 - tip_mm))))
    print(f"fast setting (stability={fast.stability}) vs reference table (loads up to 5 N): max tip error "
          f"{worst:.2e} mm")

    rng = np.random.default_rng(0)
    base = rng.uniform(-np.pi, np.pi, args.batch)
    relative = rng.uniform(-np.deg2rad(120), np.deg2rad(120), args.batch)
    rotations = jnp.asarray(np.stack([base, base + relative], 1), dtype)
    direction = rng.normal(size=(args.batch, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    forces = jnp.asarray(direction * rng.uniform(0, 2.0, (args.batch, 1)), dtype)
    joints = ctr.Joints(jnp.zeros_like(rotations), rotations)
    loads = ctr.Loads(tip_force=forces)

    def run_sweep(solver=fast, **kwargs):
        # first call compiles; the steady state is the fastest of `--repeats` identical calls after it
        def call():
            return ctr.sweep(robot, joints, loads, solver=solver, chunk_size=chunk, progress=False,
                             devices=devices, retry_with_load_steps=0, retry_from_zero_guess=False, **kwargs)

        first = call()
        return first, min((call() for _ in range(args.repeats)), key=lambda result: result.seconds)

    first, second = run_sweep()
    reference = jax.jit(jax.vmap(lambda r, f: solve_one(r, f, fine)))(rotations[:500], forces[:500])
    error = np.max(np.linalg.norm(np.asarray(second.equilibrium.tip_position[:500] - reference.tip_position),
                                  axis=1)) * 1e3
    reference_count = min(500, args.batch)

    def memory_per_equilibrium(solver):
        # XLA buffers of one compiled chunk of vmapped ctr.solve calls (compiled, not run), bytes per element
        rows = min(chunk, args.batch)
        chunk_fn = jax.jit(jax.vmap(lambda r, f: solve_one(r, f, solver))).lower(
            rotations[:rows], forces[:rows]).compile()
        memory = chunk_fn.memory_analysis()
        return None if memory is None else (memory.temp_size_in_bytes + memory.output_size_in_bytes
                                            + memory.argument_size_in_bytes) / rows

    per_equilibrium = memory_per_equilibrium(fast)
    print(f"cold batch of {args.batch} in chunks of {chunk}, stability={fast.stability}: first call "
          f"{first.seconds:.2f} s, steady state {second.seconds:.3f} s = {args.batch / second.seconds:,.0f} "
          f"equilibria/s; converged {float(np.mean(second.converged)):.2%}; max tip error vs 256-step solve "
          f"{error:.2e} mm ({reference_count} samples); iterations mean "
          f"{float(np.mean(second.equilibrium.num_newton_steps)):.2f}")
    cold_rate = args.batch / second.seconds
    # the other method, and Broyden's iteration from the default guess too (cold_root_finder: faster
    # from cold, but the equilibrium found may then depend on the method)
    broyden_everywhere = dict(root_finder=ctr.Broyden(), cold_root_finder=ctr.Broyden())
    for label, variant in ((other_method, dataclasses.replace(fast, root_finder=root_finders[other_method])),
                           ("broyden, also from cold", dataclasses.replace(fast, **broyden_everywhere))):
        other = run_sweep(variant)[1]
        error = np.max(np.linalg.norm(np.asarray(other.equilibrium.tip_position[:500] - reference.tip_position),
                                      axis=1)) * 1e3
        print(f"  same with {label} (stability={fast.stability}): {args.batch / other.seconds:,.0f} "
              f"equilibria/s; converged {float(np.mean(other.converged)):.2%}; max tip error {error:.2e} mm; "
              f"iterations mean {float(np.mean(other.equilibrium.num_newton_steps)):.2f}")
    if per_equilibrium is not None:
        # a sweep's chunks run the search and the test only ("check"); the descent is a later pass
        searched, unchecked = (memory_per_equilibrium(dataclasses.replace(fast, stability=mode))
                               for mode in ("check", "off"))
        print(f"memory per equilibrium in a chunk of {min(chunk, args.batch)} (XLA buffers, tip samples; a vmapped "
              f"ctr.solve): stability={fast.stability} (descent compiled in) {per_equilibrium / 1024:.1f} KiB, "
              f"check (what a sweep's chunks run) {searched / 1024:.1f} KiB, off {unchecked / 1024:.1f} KiB")

    # cost of the stability verdict (issue 15): the same cold batch, "off" / "check" / "ensure"
    def stability_rows(label, count, sweeps, base_mode="off"):
        print(label)
        base = sweeps[base_mode][1].seconds
        for mode, (first_mode, second_mode) in sweeps.items():
            print(f"  stability={mode:6s}: first call {first_mode.seconds:6.2f} s, steady state "
                  f"{second_mode.seconds:7.3f} s = {count / second_mode.seconds:9,.0f} equilibria/s "
                  f"({second_mode.seconds / base:.2f}x the time of {base_mode}); converged "
                  f"{float(np.mean(second_mode.converged)):.2%}, stable {float(np.mean(second_mode.stable)):.2%}, "
                  f"start STABILISED {float(np.mean(second_mode.start == ctr.Start.STABILISED)):.2%}")

    modes = {mode: run_sweep(dataclasses.replace(fast, stability=mode)) for mode in ("off", "check")}
    modes["ensure"] = (first, second) if fast.stability == "ensure" else run_sweep(
        dataclasses.replace(fast, stability="ensure"))
    stability_rows(f"stability cost, cold batch of {args.batch} ({args.method}, {args.num_steps} steps, "
                   "no retries):", args.batch, modes)

    # continuation along a grid axis: lines of 64 inner-tube rotations
    lines = max(1, args.batch // 64)
    angle = np.deg2rad(np.linspace(-120, 120, 64))
    outer = rng.uniform(-np.pi, np.pi, lines)
    grid_rotation = np.stack([np.broadcast_to(outer, (64, lines)), outer[None, :] + angle[:, None]], -1)
    grid_force = np.broadcast_to(direction[:lines] * rng.uniform(0, 2.0, (lines, 1)), (64, lines, 3))
    joints = ctr.Joints(jnp.zeros(grid_rotation.shape, dtype), jnp.asarray(grid_rotation, dtype))
    loads = ctr.Loads(tip_force=jnp.asarray(grid_force, dtype))
    first, second = run_sweep(continuation_axis=0)
    count = 64 * lines
    print(f"continuation along a 64-point axis, {count} equilibria, stability={fast.stability}: first call "
          f"{first.seconds:.2f} s, steady state {second.seconds:.3f} s = {count / second.seconds:,.0f} equilibria/s; "
          f"converged {float(np.mean(second.converged)):.2%}; iterations mean "
          f"{float(np.mean(second.equilibrium.num_newton_steps)):.2f}")
    cold = ctr.sweep(robot, joints, loads, solver=fast, chunk_size=chunk, progress=False, devices=devices,
                     retry_with_load_steps=0, retry_from_zero_guess=False)
    print(f"  same grid cold: {count / cold.seconds:,.0f} equilibria/s (compile included)")

    # 3-tube robot with staggered transitions
    three = ctr.Robot(tubes=(
        ctr.Tube(length=0.15, curved_length=0.05, curvature=1 / 0.12, bending_stiffness=0.08, torsional_stiffness=0.06),
        ctr.Tube(length=0.20, curved_length=0.07, curvature=1 / 0.09, bending_stiffness=0.03,
                 torsional_stiffness=0.023),
        ctr.Tube(length=0.25, curved_length=0.09, curvature=1 / 0.07, bending_stiffness=0.012,
                 torsional_stiffness=0.009),
    ))
    beta1 = rng.uniform(-0.03, 0.0, args.batch)
    beta2 = beta1 - rng.uniform(0.0, 0.04, args.batch)
    beta3 = beta2 - rng.uniform(0.0, 0.04, args.batch)
    translation = jnp.asarray(np.stack([beta1, beta2, beta3], 1), dtype)
    # as for 2 tubes: random base rotation, the others within +/-120 deg of the outer tube's
    outer3 = rng.uniform(-np.pi, np.pi, (args.batch, 1))
    rotation3 = jnp.asarray(np.concatenate([outer3, outer3 + rng.uniform(-1, 1, (args.batch, 2)) * np.deg2rad(120)], 1),
                            dtype)
    joints3, loads3 = ctr.Joints(translation, rotation3), ctr.Loads(tip_force=forces)
    # 3 RK4 steps per segment of the 2-tube setting's 8; Newton steps limited to 0.3 (1 + |y|): from the
    # default guess, larger steps run away for some of these configurations
    three_fast = dataclasses.replace(fast, num_steps=3 * args.num_steps, max_step=0.3)
    three_fine = ctr.ShootingSolver(num_steps=384, rtol=fine_tol, atol=fine_tol, max_step=0.3, max_steps=100,
                                    stability="ensure")
    count3 = min(500, args.batch)
    reference3 = jax.jit(jax.vmap(lambda t, r, f: ctr.solve(three, ctr.Joints(t, r), ctr.Loads(tip_force=f),
                                                           solver=three_fine, samples="tip")))(
        translation[:count3], rotation3[:count3], forces[:count3])
    results3 = {}
    variants3 = {args.method: three_fast,
                 other_method: dataclasses.replace(three_fast, root_finder=root_finders[other_method]),
                 "broyden, also from cold": dataclasses.replace(three_fast, **broyden_everywhere)}
    for label, solver3 in variants3.items():
        first_seconds = ctr.sweep(three, joints3, loads3, solver=solver3, chunk_size=chunk, progress=False,
                                  devices=devices).seconds
        result = results3[label] = ctr.sweep(three, joints3, loads3, solver=solver3, chunk_size=chunk,
                                             progress=False, devices=devices)
        both = np.asarray(reference3.converged) & np.asarray(result.converged[:count3])
        distance = np.linalg.norm(np.asarray(result.equilibrium.tip_position[:count3] - reference3.tip_position),
                                  axis=1)[both] * 1e3
        print(f"3 tubes, staggered ({3 * args.num_steps} steps over 7 segments), {label}, stability="
              f"{solver3.stability}: first call "
              f"{first_seconds:.2f} s, steady state {result.seconds:.2f} s = {args.batch / result.seconds:,.0f} "
              f"equilibria/s; converged {float(np.mean(result.converged)):.2%} "
              f"({int(np.sum(result.start == ctr.Start.RAMPED))} after load-ramping retries, "
              f"{int(np.sum(result.start == ctr.Start.ZERO_GUESS))} after zero-guess retries, "
              f"{int(np.sum(result.start == ctr.Start.STABILISED))} stabilised); stable "
              f"{float(np.mean(result.stable)):.2%}; against a 384-step "
              f"Newton solve ({count3} samples, {np.mean(reference3.converged):.1%} of them converged): the same "
              f"equilibrium (<= 1e-3 mm) for {np.mean(distance <= 1e-3):.2%}, median error "
              f"{np.median(distance):.1e} mm")
    # do Broyden and Newton end on the same (stable) equilibrium? The sweeps above, default retries
    newton3 = results3["newton"]
    for label in ("broyden", "broyden, also from cold"):
        broyden3 = results3[label]
        both3 = np.asarray(broyden3.converged) & np.asarray(newton3.converged)
        apart = np.linalg.norm(np.asarray(broyden3.equilibrium.tip_position - newton3.equilibrium.tip_position),
                               axis=1)
        same3 = both3 & (apart <= 1e-6)
        stable3 = np.asarray(broyden3.stable) & np.asarray(newton3.stable)
        differ3 = both3 & ~same3
        print(f"  {label} vs newton, 3 tubes, stability={three_fast.stability}: both converged for "
              f"{np.mean(both3):.2%}; of those, the same equilibrium (tips within 1e-6 m) for "
              f"{np.sum(same3) / max(1, np.sum(both3)):.2%}, and the same and both stable for "
              f"{np.sum(same3 & stable3) / max(1, np.sum(both3)):.2%} ({np.mean(same3 & stable3):.2%} of all); "
              f"{int(np.sum(differ3))} on different equilibria ({int(np.sum(differ3 & stable3))} of them both "
              f"stable; tips apart median {np.median(apart[differ3]) * 1e3 if differ3.any() else 0.0:.2f} mm)")

    # inverse kinematics (issue 13) on the same robot, against the forward sweep of the same joints
    ik_solver = dataclasses.replace(three_fast, root_finder=ctr.Newton())
    ik_count = min(args.ik, args.batch)
    ik_loads = ctr.Loads(tip_force=jnp.asarray([0.0, 0.5, 0.0], dtype))
    ik_joints = jax.tree_util.tree_map(lambda x: x[:ik_count], joints3)
    forward = [ctr.sweep(three, ik_joints, ik_loads, solver=ik_solver, chunk_size=chunk, progress=False,
                         devices=devices) for _ in range(2)][1]
    targets = np.asarray(forward.equilibrium.tip_position)[np.asarray(forward.stable)]
    limits = ctr.JointLimits(translation_min=-0.8 * np.asarray(three.lengths))
    table = ctr.ik_seed_table(three, ik_loads, limits=limits, count=args.ik_table, solver=ik_solver, seed=1)
    ik_seconds = []
    for _ in range(2):
        start = time.perf_counter()
        ik = jax.block_until_ready(ctr.inverse_kinematics(three, targets, ik_loads, limits=limits, solver=ik_solver,
                                                          table=table))
        ik_seconds.append(time.perf_counter() - start)
    ik_rate, forward_rate = targets.shape[0] / ik_seconds[1], ik_count / forward.seconds
    reached = np.asarray(ik.converged) & (np.asarray(ik.position_error) <= 1e-5) & np.asarray(ik.stable)
    print(f"inverse kinematics, 3 tubes, 0.5 N tip force ({ik_solver.num_steps} steps, newton, stability="
          f"{ik_solver.stability}): {targets.shape[0]} targets (tips of the stable ones of {ik_count} random joints), "
          f"seed table {table.joints.shape[0]} entries: first call {ik_seconds[0]:.1f} s, steady state "
          f"{ik_seconds[1]:.1f} s = {ik_rate:,.1f} targets/s; forward sweep of the same joints {forward_rate:,.0f} "
          f"equilibria/s; ratio {ik_rate / forward_rate:.3f} (issue 13 asks >= 0.05); within 0.01 mm on stable "
          f"equilibria {reached.mean():.2%}")

    # cost of the stability verdict on a soft robot (issue 15): comet_nylon at random joints, unloaded
    soft = ctr.load_robot("comet_nylon")
    soft_rng = np.random.default_rng(1)
    n = args.soft
    # translations within the COMET dataset's range (home to extended), nesting order kept; rotations
    # uniform over the full circle (as experiments/stability_cost.py)
    middle = soft_rng.uniform(-0.080, -0.060, n)
    inner = np.maximum(soft_rng.uniform(-0.160, -0.110, n), middle - 0.080)
    soft_joints = ctr.Joints(jnp.asarray(np.stack([np.zeros(n), middle, inner], 1), dtype),
                             jnp.asarray(soft_rng.uniform(-np.pi, np.pi, (n, 3)), dtype))
    soft_solver = ctr.ShootingSolver(num_steps=32, stability="ensure")
    soft_sweeps = {}
    for mode in ("off", "ensure"):
        settings = dataclasses.replace(soft_solver, stability=mode)
        soft_sweeps[mode] = tuple(ctr.sweep(soft, soft_joints, ctr.Loads(), solver=settings, chunk_size=chunk,
                                            progress=False, devices=devices) for _ in range(2))
    stability_rows(f"stability cost, comet_nylon, {n} random joints (unloaded, 32 steps, Newton, tol 1e-8, "
                   "default retries):", n, soft_sweeps)
    spec = TubeSpec(length=0.084, bending_stiffness=0.0202, torsional_stiffness=0.0156,
                    section_starts=(0.0, 0.0), section_curvatures=((0.0, 0.0), (1 / 0.060, 0.0)))
    start = time.perf_counter()
    for i in range(args.scipy_count):
        solve_equilibrium(tubes=[spec, spec], translation=[0.0, 0.0], rotation=np.asarray(rotations[i]),
                          tip_force=np.asarray(forces[i], float), rtol=1e-8, atol=1e-10, root_tol=1e-10)
    scipy_time = (time.perf_counter() - start) / args.scipy_count
    print(f"SciPy baseline (solve_ivp DOP853 rtol 1e-8 + scipy.optimize.root), same model: "
          f"{scipy_time * 1e3:.1f} ms per equilibrium = {1 / scipy_time:.1f} equilibria/s; cold batched JAX is "
          f"{scipy_time * cold_rate:,.0f}x faster")


if __name__ == "__main__":
    main()
