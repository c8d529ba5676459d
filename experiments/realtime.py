"""Real-time latencies (issue 13, part 2) and a closed-loop demo: the tip follows a circle at 1 kHz
under a tip force that changes during the run, with `ctr.ik_step` (load-aware) against the same
controller that ignores the load.

Latencies are per call of a `jax.jit`-compiled function driven from Python the way a control loop
drives it: the joints change a little each call (the closed loop's trajectory) and each call starts
from the previous call's shooting unknowns; the arguments are the plain arrays that change between calls
(joints (2N,), tip force (3,), unknowns (N + 2,), target (3,)), with `ctr.Joints` / `ctr.Loads` built
inside the jitted function, so that the loads that stay zero are constants XLA removes (a `ctr.Loads`
argument makes every field an input: the last row); outputs are blocked (`jax.block_until_ready`). Reported:
p50 / p99 / max over `--calls` calls, after compilation, for
- the per-call dispatch overhead (a jitted function that returns its input, same arguments),
- warm solve (tip position + shooting unknowns; stability "off" and "check"; and "off" with
  `root_finder=ctr.Broyden()`),
- warm solve + 6 x 2N tip Jacobian (`ctr.solve_with_jacobian`, stability "off" and "check"; and
  `ctr.solve` then `ctr.jacobian`, the differentiable pair),
- one `ctr.ik_step` (stability "off" and "check"; and "check" with `ctr.Joints` / `ctr.Loads` arguments).
The accuracy setting: the fewest RK4 steps whose tip is within 1e-3 mm of a 512-step solve on the
same branch, worst case over random joints under the demo's largest load; Newton tolerance 1e-6.

Run on one core, as the issue's targets are stated (XLA's own thread pool off):

    taskset -c 0 python experiments/realtime.py                # huang2017 and nitinol3, 1000 calls
    taskset -c 0 python experiments/realtime.py --robot nitinol3 --plot realtime_nitinol3.png
"""

from __future__ import annotations

import os

os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1")

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import time  # noqa: E402

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import ctr_jax as ctr  # noqa: E402

ACCURACY = 1e-6  # m: the 1e-3 mm accuracy setting
RATE = 1000.0  # Hz
DURATION = 2.0  # s
RADIUS = 5e-3  # m: a circle of 10 mm diameter, one turn per DURATION
# the demo's start joints (translations: fractions of each tube's length, backwards; huang2017's tubes are
# equally long, so their translations must be equal) and the
# largest tip force (N, world -y; its magnitude follows sin^2: 0 at t = 0 and 2 s, largest at 1 s)
DEMO = {
    "huang2017": dict(setback=(0.1, 0.1), rotation_deg=(0.0, 60.0), force=2.0),
    "nitinol3": dict(setback=(0.0, 0.2, 0.4), rotation_deg=(0.0, 60.0, 120.0), force=0.3),
}


def percentiles(seconds):
    us = np.asarray(seconds) * 1e6
    return f"p50 {np.percentile(us, 50):7.1f} us  p99 {np.percentile(us, 99):7.1f} us  max {us.max():8.1f} us"


def start_joints(robot, setup):
    lengths = np.asarray(robot.lengths)
    translation = -np.asarray(setup["setback"]) * lengths
    return ctr.Joints(jnp.asarray(translation), jnp.deg2rad(jnp.asarray(setup["rotation_deg"], float)))


def tip_force(t, largest):
    return jnp.stack([0.0 * t, -largest * jnp.sin(jnp.pi * t / DURATION) ** 2, 0.0 * t], axis=-1)


def accuracy_setting(robot, joints0, largest_force, seed=0):
    """Fewest RK4 steps within ACCURACY of a 512-step solve (same branch), worst over random joints."""
    rng = np.random.default_rng(seed)
    n = robot.num_tubes
    count = 16
    translation = np.broadcast_to(np.asarray(joints0.translation), (count, n))
    rotation = np.asarray(joints0.rotation) + rng.uniform(-np.pi, np.pi, (count, n))
    joints = ctr.Joints(jnp.asarray(translation), jnp.asarray(rotation))
    loads = ctr.Loads(tip_force=jnp.array([0.0, -largest_force, 0.0]))
    fine = ctr.ShootingSolver(num_steps=512, rtol=1e-12, atol=1e-12, stability="off")
    reference = ctr.sweep(robot, joints, loads, solver=fine, progress=False)
    ok = np.asarray(reference.converged)
    for steps in (4, 6, 8, 10, 12, 16, 24, 32):
        coarse = ctr.ShootingSolver(num_steps=steps, rtol=1e-10, atol=1e-10, stability="off")
        try:
            ctr.solve(robot, joints0, loads, solver=coarse, samples="tip")
        except ValueError:  # fewer steps than the robot has segments
            continue
        tips = jax.vmap(lambda j, u: ctr.solve(robot, j, loads, solver=coarse, guess=u, samples="tip").tip_position)(
            joints, reference.equilibrium.shooting_unknowns)
        error = np.linalg.norm(np.asarray(tips) - np.asarray(reference.equilibrium.tip_position), axis=-1)[ok]
        if np.nanmax(error) <= ACCURACY:
            return steps, float(np.nanmax(error)), int(ok.sum())
    return 32, float(np.nanmax(error)), int(ok.sum())


def closed_loop(robot, joints0, largest_force, solver):
    """2 s at 1 kHz: ik_step with the true load, and ik_step that ignores it (its tip is the loaded
    robot's). Returns times, targets, the tips of both, the aware controller's joints and loads."""
    n = robot.num_tubes
    center = ctr.solve(robot, joints0, solver=solver, samples="tip").tip_position
    times = jnp.arange(int(DURATION * RATE)) / RATE
    angle = 2 * jnp.pi * times / DURATION
    targets = center + RADIUS * jnp.stack([jnp.cos(angle) - 1.0, jnp.sin(angle), 0.0 * angle], axis=-1)
    forces = tip_force(times, largest_force)
    zero = ctr.Loads()

    def step(carry, inputs):
        # at tick k the robot sits at the joints commanded at tick k - 1; the command computed now is
        # for tick k + 1, so it aims at the next target (under the load seen now)
        q_aware, u_aware, q_blind, u_model, u_plant = carry
        next_target, force = inputs
        loads = ctr.Loads(tip_force=force)
        aware = ctr.ik_step(robot, ctr.Joints(q_aware[:n], q_aware[n:]), next_target, loads, guess=u_aware,
                            solver=solver)
        blind = ctr.ik_step(robot, ctr.Joints(q_blind[:n], q_blind[n:]), next_target, zero, guess=u_model,
                            solver=solver)
        plant = ctr.solve(robot, ctr.Joints(q_blind[:n], q_blind[n:]), loads, guess=u_plant, solver=solver,
                          samples="tip")
        carry = (jnp.concatenate([aware.joints.translation, aware.joints.rotation]),
                 aware.equilibrium.shooting_unknowns,
                 jnp.concatenate([blind.joints.translation, blind.joints.rotation]),
                 blind.equilibrium.shooting_unknowns, plant.shooting_unknowns)
        out = (aware.equilibrium.tip_position, plant.tip_position, carry[0], aware.equilibrium.converged,
               plant.converged)
        return carry, out

    q0 = jnp.concatenate([joints0.translation, joints0.rotation])
    u0 = ctr.solve(robot, joints0, solver=solver, samples="tip").shooting_unknowns
    carry = (q0, u0, q0, u0, u0)
    # settle on the circle's first point (unloaded: the force is 0 at t = 0) before the clock starts
    carry, _ = jax.lax.scan(step, carry, (jnp.broadcast_to(targets[0], (30, 3)), jnp.zeros((30, 3))))
    next_targets = jnp.concatenate([targets[1:], targets[-1:]])
    _, (tip_aware, tip_blind, q_aware, ok_aware, ok_blind) = jax.jit(
        lambda c: jax.lax.scan(step, c, (next_targets, forces)))(carry)
    return dict(times=np.asarray(times), targets=np.asarray(targets), forces=np.asarray(forces),
                tip_aware=np.asarray(tip_aware), tip_blind=np.asarray(tip_blind), joints=np.asarray(q_aware),
                converged=bool(np.all(ok_aware) & np.all(ok_blind)))


def timed_calls(fn, first_args, advance, calls):
    """Per-call seconds of fn driven as a loop: args of call k+1 = advance(k, output of call k)."""
    args = first_args
    out = jax.block_until_ready(fn(*args))  # compile
    seconds = []
    for k in range(calls):
        # the next arguments are built (eagerly, asynchronously) before the clock starts, and are ready
        args = jax.block_until_ready(advance(k, out, args))
        start = time.perf_counter()
        out = jax.block_until_ready(fn(*args))
        seconds.append(time.perf_counter() - start)
    return seconds


def latencies(robot, loop, steps, calls):
    """The latency rows. Calls take what a control loop changes between calls as plain arrays: the joints
    q (2N,), the tip force (3,), the previous shooting unknowns (N + 2,) (and the target (3,)); `ctr.Joints`
    and `ctr.Loads` are built inside the jitted function, so the loads that stay zero are constants XLA
    removes. The last row passes `ctr.Joints` / `ctr.Loads` arguments instead, for comparison."""
    n = robot.num_tubes
    q_path = loop["joints"]
    forces = loop["forces"]
    targets = loop["targets"]
    length = len(q_path)
    base = ctr.ShootingSolver(num_steps=steps, rtol=1e-6, atol=1e-6)

    def q_at(k):
        return jnp.asarray(q_path[k % length])

    def force_at(k):
        return jnp.asarray(forces[k % length])

    def joints(q):
        return ctr.Joints(q[:n], q[n:])

    def loads(force):
        return ctr.Loads(tip_force=force)

    def along_path(k, out, args):
        return q_at(k + 1), force_at(k + 1), out[1]

    u0 = ctr.solve(robot, joints(q_at(0)), loads(force_at(0)), solver=dataclasses.replace(base, stability="off"),
                   samples="tip").shooting_unknowns
    first = (q_at(0), force_at(0), u0)
    rows = []

    identity = jax.jit(lambda q, force, unknowns: (q, unknowns))
    rows.append(("dispatch overhead (jit identity)", timed_calls(identity, first, along_path, calls)))

    def make_warm_solve(solver):
        def warm_solve(q, force, unknowns):
            eq = ctr.solve(robot, joints(q), loads(force), solver=solver, guess=unknowns, samples="tip")
            return eq.tip_position, eq.shooting_unknowns, eq.converged, eq.stable
        return jax.jit(warm_solve)

    for stability in ("off", "check"):
        rows.append((f"warm solve, stability {stability}", timed_calls(
            make_warm_solve(dataclasses.replace(base, stability=stability)), first, along_path, calls)))
    # Broyden from the warm start: the exact Jacobian once, then one integration per iteration
    rows.append(("warm solve, off, Broyden", timed_calls(
        make_warm_solve(dataclasses.replace(base, stability="off", root_finder=ctr.Broyden())), first, along_path,
        calls)))

    def make_solve_with_jacobian(solver):
        def warm_solve_jacobian(q, force, unknowns):
            eq, jacobian = ctr.solve_with_jacobian(robot, joints(q), loads(force), solver=solver, guess=unknowns)
            return eq.tip_position, eq.shooting_unknowns, jacobian, eq.converged, eq.stable
        return jax.jit(warm_solve_jacobian)

    for stability in ("off", "check"):
        rows.append((f"warm solve + tip Jacobian, {stability}", timed_calls(
            make_solve_with_jacobian(dataclasses.replace(base, stability=stability)), first, along_path, calls)))

    solver = dataclasses.replace(base, stability="off")

    @jax.jit
    def solve_then_jacobian(q, force, unknowns):
        # the same outputs from the differentiable functions: ctr.jacobian solves again from the root
        eq = ctr.solve(robot, joints(q), loads(force), solver=solver, guess=unknowns, samples="tip")
        jacobian = ctr.jacobian(robot, joints(q), loads(force), solver=solver, guess=eq.shooting_unknowns)
        return eq.tip_position, eq.shooting_unknowns, jacobian, eq.converged

    rows.append(("ctr.solve + ctr.jacobian, off", timed_calls(solve_then_jacobian, first, along_path, calls)))

    def make_step(solver):
        def step(q, target, force, unknowns):
            s = ctr.ik_step(robot, joints(q), target, loads(force), guess=unknowns, solver=solver)
            return jnp.concatenate([s.joints.translation, s.joints.rotation]), s.equilibrium.shooting_unknowns, \
                s.position_error
        return jax.jit(step)

    def along_loop(k, out, args):
        return out[0], jnp.asarray(targets[(k + 1) % length]), force_at(k + 1), out[1]

    first_step = (q_at(0), jnp.asarray(targets[0]), force_at(0), u0)
    for stability in ("off", "check"):
        rows.append((f"ik_step, stability {stability}", timed_calls(
            make_step(dataclasses.replace(base, stability=stability)), first_step, along_loop, calls)))

    check = dataclasses.replace(base, stability="check")

    @jax.jit
    def step_of_pytrees(joints_in, target, loads_in, unknowns):
        # every field of `ctr.Loads` is then an input of the program, zero or not: nothing folds away
        s = ctr.ik_step(robot, joints_in, target, loads_in, guess=unknowns, solver=check)
        return s.joints, s.equilibrium.shooting_unknowns, s.position_error

    rows.append(("ik_step, check, Joints/Loads args", timed_calls(
        step_of_pytrees, (joints(q_at(0)), jnp.asarray(targets[0]), loads(force_at(0)), u0),
        lambda k, out, args: (out[0], jnp.asarray(targets[(k + 1) % length]), loads(force_at(k + 1)), out[1]),
        calls)))
    return rows


def plot(loop, name, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = loop["times"]
    fig, (ax_force, ax_error) = plt.subplots(2, 1, figsize=(7, 5), sharex=True, constrained_layout=True)
    ax_force.plot(t, np.linalg.norm(loop["forces"], axis=-1), color="k")
    ax_force.set_ylabel("tip force [N]")
    ax_force.set_title(f"{name}: tip on a 10 mm circle at 1 kHz under a changing tip force")
    for key, label in (("tip_aware", "ik_step with the load"), ("tip_blind", "ik_step ignoring the load")):
        error = np.linalg.norm(loop[key] - loop["targets"], axis=-1) * 1e3
        ax_error.semilogy(t, np.maximum(error, 1e-6), label=label)
    ax_error.set_xlabel("time [s]")
    ax_error.set_ylabel("tracking error [mm]")
    ax_error.legend()
    fig.savefig(path, dpi=120)
    print(f"  figure: {path}")


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robot", action="append", choices=sorted(DEMO), help="default: both")
    parser.add_argument("--calls", type=int, default=1000, help="calls per latency figure (0: closed loop only)")
    parser.add_argument("--plot", default=None, help="figure path (with several robots: one per robot, "
                                                     "the robot's name added)")
    args = parser.parse_args()
    print(f"float64, {jax.devices()[0].platform}, XLA_FLAGS={os.environ.get('XLA_FLAGS')!r}, "
          f"CPUs available {len(os.sched_getaffinity(0))}")
    for name in args.robot or sorted(DEMO):
        setup = DEMO[name]
        robot = ctr.load_robot(name)
        joints0 = start_joints(robot, setup)
        steps, worst, count = accuracy_setting(robot, joints0, setup["force"])
        print(f"\n{name} ({robot.num_tubes} tubes): accuracy setting {steps} RK4 steps "
              f"(worst tip difference {worst * 1e3:.1e} mm against 512 steps, {count} joints)")
        solver = ctr.ShootingSolver(num_steps=steps, rtol=1e-6, atol=1e-6, stability="check")
        start = time.perf_counter()
        loop = closed_loop(robot, joints0, setup["force"], solver)
        aware = np.linalg.norm(loop["tip_aware"] - loop["targets"], axis=-1) * 1e3
        blind = np.linalg.norm(loop["tip_blind"] - loop["targets"], axis=-1) * 1e3
        print(f"  closed loop ({time.perf_counter() - start:.1f} s with compilation; all solves converged: "
              f"{loop['converged']}): tracking error with the load median {np.median(aware):.2e} mm, "
              f"max {aware.max():.2e} mm; ignoring it median {np.median(blind):.2e} mm, max {blind.max():.2e} mm "
              f"(largest force {setup['force']} N)")
        for label, seconds in latencies(robot, loop, steps, args.calls) if args.calls else ():
            print(f"  {label:34s} {percentiles(seconds)}")
        if args.plot:
            path = args.plot if len(args.robot or DEMO) == 1 else args.plot.replace(".", f"_{name}.", 1)
            plot(loop, name, path)


if __name__ == "__main__":
    main()
