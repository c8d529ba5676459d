"""A workspace grid of a preset robot swept by every process of a multi-process job (one process per
GPU or per host) and written block by block to a folder all processes see (`ctr.sweep_grid(...,
output=...)`; open it with `ctr.open_sweep`). Every process runs this same script.

On a SLURM cluster (JAX reads the job's environment), e.g. 2 nodes with 4 GPUs each:

    srun --nodes=2 --ntasks-per-node=4 --gpus-per-task=1 \\
        python experiments/cluster_sweep.py --out /shared/scratch/workspace --rotations 361 --forces 21

Elsewhere give the coordinator and the process numbers (here 2 processes on one machine, CPU):

    python experiments/cluster_sweep.py --out /tmp/ws --coordinator localhost:12345 --num-processes 2 \\
        --process-id 0 --cpu-collectives &
    python experiments/cluster_sweep.py --out /tmp/ws --coordinator localhost:12345 --num-processes 2 \\
        --process-id 1 --cpu-collectives

The grid: outer-tube rotation x inner-tube rotation (degrees, `--rotations` values each over
[-180, 180]) x tip force along y (`--forces` values over [0, `--max-force`] N). Process 0 prints the
time and the share of converged, stable equilibria.
"""

from __future__ import annotations

import argparse
import time


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", required=True, help="folder for the block files (on a filesystem all processes see)")
    parser.add_argument("--robot", default="huang2017", help="a preset or a TOML robot file")
    parser.add_argument("--rotations", type=int, default=73, help="values of each tube's rotation")
    parser.add_argument("--forces", type=int, default=5, help="values of the tip force along y")
    parser.add_argument("--max-force", type=float, default=2.0, help="largest tip force (N)")
    parser.add_argument("--block-size", type=int, default=None, help="elements per block file")
    parser.add_argument("--coordinator", default=None, help="host:port of process 0 (default: from the environment)")
    parser.add_argument("--num-processes", type=int, default=None)
    parser.add_argument("--process-id", type=int, default=None)
    parser.add_argument("--cpu-collectives", action="store_true", help="Gloo collectives (processes on CPUs)")
    parser.add_argument("--float32", action="store_true")
    args = parser.parse_args()

    import jax

    jax.config.update("jax_enable_x64", not args.float32)
    if args.cpu_collectives:
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(coordinator_address=args.coordinator, num_processes=args.num_processes,
                               process_id=args.process_id)

    import numpy as np

    import ctr_jax as ctr

    robot = ctr.load_robot(args.robot)
    if robot.num_tubes != 2:
        raise SystemExit("cluster_sweep.py: this grid is written for 2-tube robots (rotation of tubes 0 and 1)")
    angles = np.linspace(-180.0, 180.0, args.rotations)
    axes = {"rotation_deg[0]": angles, "rotation_deg[1]": angles,
            "tip_force[y]": np.linspace(0.0, args.max_force, args.forces)}
    start = time.perf_counter()
    folder = ctr.sweep_grid(robot, axes, output=args.out, block_size=args.block_size)
    seconds = time.perf_counter() - start
    if jax.process_index() == 0:
        data = ctr.open_sweep(folder)
        total = data["converged"].size
        print(f"{total:,} equilibria on {jax.process_count()} processes ({len(jax.devices())} devices) in "
              f"{seconds:.1f} s ({total / seconds:,.0f}/s, compilation included): "
              f"{float(data['converged'].mean()) * 100:.2f}% converged, {float(data['stable'].mean()) * 100:.2f}% "
              f"stable; blocks in {folder}")


if __name__ == "__main__":
    main()
