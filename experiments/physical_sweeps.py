"""The headline sweep workloads (`benchmarks/workloads.py`) on this checkout and, optionally, on others,
each in its own process, one after the other in one run (this machine's speed drifts between hours:
only ratios from one run count).

    python experiments/physical_sweeps.py                              # this checkout, every workload
    git worktree add /tmp/ctr-abf1fb7 abf1fb7
    python experiments/physical_sweeps.py --baseline /tmp/ctr-abf1fb7  # the same workloads there too
    python experiments/physical_sweeps.py --workloads table1 three_tube --stability off check ensure
    python experiments/physical_sweeps.py --baseline /tmp/ctr-abf1fb7 --devices 2   # both cores (sharded)

With a baseline, each workload runs there first and here right after it (the machine's speed drifts
within minutes too). Per workload and stability setting: the first call (compile + one run) and the
steady state (the fastest of `--repeats` calls after it; with `--rounds K` the best of K alternations of the
two checkouts), equilibria per second, the share converged and
stable, how many were stabilised. With `--baseline`, the ratio of the throughputs and how many answers
moved: tips of elements converged in both that differ by more than 1e-9 m (and by more than 1 um), and of
those the ones this checkout did not stabilise (start codes other than STABILISED: the same equilibrium
is expected there).
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import subprocess
import sys
import tempfile

ROOT = pathlib.Path(__file__).resolve().parents[1]


def measure(repo: str, names, stabilities, repeats: int, out: str, devices: int) -> None:
    """In this process: import ctr_jax from `repo`, run the workloads, write figures and tips to `out`."""
    sys.path.insert(0, repo)
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import time

    import jax

    jax.config.update("jax_enable_x64", True)
    if devices > 1:  # one XLA CPU device per core, each chunk sharded over them
        jax.config.update("jax_num_cpu_devices", devices)
    import jax.numpy as jnp
    import numpy as np
    import workloads

    import ctr_jax as ctr

    assert pathlib.Path(ctr.__file__).resolve().is_relative_to(pathlib.Path(repo).resolve()), ctr.__file__
    rows, tips = [], {}
    for name in names:
        for stability in stabilities:
            work = workloads.WORKLOADS[name](ctr, jnp, stability=stability)
            if devices > 1:
                work.options["devices"] = jax.devices()
            start = time.perf_counter()
            first = jax.block_until_ready(work.run(ctr))
            first_seconds = time.perf_counter() - start
            best = None
            for _ in range(repeats):
                start = time.perf_counter()
                result = jax.block_until_ready(work.run(ctr))
                seconds = time.perf_counter() - start
                best = seconds if best is None else min(best, seconds)
            eq = result.equilibrium
            stable = getattr(result, "stable", None)
            start_codes = np.asarray(result.start).reshape(-1)
            rows.append({
                "workload": name, "stability": stability, "size": work.size, "first_call_s": first_seconds,
                "steady_s": best, "per_s": work.size / best,
                "converged": float(np.mean(eq.converged)),
                "stable": None if stable is None else float(np.mean(stable)),
                "stabilised": int(np.sum(start_codes == 4)) if stable is not None else 0,
            })
            key = f"{name}/{stability}"
            tips[key + "/tip"] = np.asarray(eq.tip_position).reshape(-1, 3)
            tips[key + "/converged"] = np.asarray(eq.converged).reshape(-1)
            tips[key + "/stabilised"] = start_codes == 4
            print(json.dumps(rows[-1]), flush=True)
            del first
    np.savez(out + ".npz", **tips)
    pathlib.Path(out + ".json").write_text(json.dumps(rows))


def run_in_process(repo, names, stabilities, repeats, devices=1):
    out = tempfile.mktemp(prefix="physical_sweeps_")
    env = dict(os.environ, PYTHONPATH="")
    subprocess.run([sys.executable, __file__, "--measure", str(repo), "--out", out, "--repeats", str(repeats),
                    "--devices", str(devices), "--workloads", *names, "--stability", *stabilities],
                   check=True, env=env, cwd=repo)
    return json.loads(pathlib.Path(out + ".json").read_text()), out + ".npz"


def _best(kept, rows):
    """Per row, the faster steady state and the shorter first call of `kept` (earlier rounds) and `rows`."""
    if not kept:
        return rows
    return [dict(old, per_s=max(old["per_s"], new["per_s"]), steady_s=min(old["steady_s"], new["steady_s"]),
                 first_call_s=min(old["first_call_s"], new["first_call_s"])) for old, new in zip(kept, rows)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workloads", nargs="+", default=["table1", "three_tube", "comet_nylon", "continuation"])
    parser.add_argument("--stability", nargs="+", default=["ensure"],
                        help="stability settings to run (a version without the setting runs its only one)")
    parser.add_argument("--baseline", default=None, help="a checkout (git worktree) to run the same workloads on")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--rounds", type=int, default=1,
                        help="with --baseline: alternate the two checkouts this many times per workload and keep "
                             "each one's best figures (the machine's speed drifts within minutes)")
    parser.add_argument("--devices", type=int, default=1,
                        help="CPU devices (jax_num_cpu_devices) to shard each chunk over (ctr.sweep's devices=)")
    parser.add_argument("--measure", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--out", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.measure:
        measure(args.measure, args.workloads, args.stability, args.repeats, args.out, args.devices)
        return
    import numpy as np

    if args.baseline is None:
        run_in_process(ROOT, args.workloads, args.stability, args.repeats, args.devices)
        return
    # workload by workload, the baseline then this checkout, so that both see the machine of the same minutes
    head_rows, base_rows, head, ref = [], [], {}, {}
    for name in args.workloads:
        best_base, best_head = [], []
        for _ in range(args.rounds):
            rows, tips = run_in_process(pathlib.Path(args.baseline).resolve(), [name], ["ensure"], args.repeats,
                                        args.devices)
            best_base = _best(best_base, rows)
            ref.update(np.load(tips))
            rows, tips = run_in_process(ROOT, [name], args.stability, args.repeats, args.devices)
            best_head = _best(best_head, rows)
            head.update(np.load(tips))
        base_rows += best_base
        head_rows += best_head
    base = {row["workload"]: row for row in base_rows}
    print(f"\n{'workload':14s} {'stability':9s} {'baseline/s':>11s} {'this/s':>9s} {'ratio':>6s} "
          f"{'first call (base, this)':>24s} {'stable':>7s} {'moved >1e-9 m':>14s} {'>1 um':>6s} "
          f"{'not stabilised, moved >1e-9 m':>30s}")
    for row in head_rows:
        other = base[row["workload"]]
        key = f"{row['workload']}/{row['stability']}"
        both = head[key + "/converged"] & ref[f"{row['workload']}/ensure/converged"]
        apart = np.linalg.norm(head[key + "/tip"] - ref[f"{row['workload']}/ensure/tip"], axis=1)[both]
        kept = ~head[key + "/stabilised"][both]
        stable = "-" if row["stable"] is None else f"{row['stable']:.2%}"
        print(f"{row['workload']:14s} {row['stability']:9s} {other['per_s']:11,.0f} {row['per_s']:9,.0f} "
              f"{row['per_s'] / other['per_s']:6.2f} {other['first_call_s']:11.1f} s {row['first_call_s']:8.1f} s "
              f"{stable:>7s} {int(np.sum(apart > 1e-9)):14d} {int(np.sum(apart > 1e-6)):6d} "
              f"{int(np.sum(kept & (apart > 1e-9))):30d}")


if __name__ == "__main__":
    main()
