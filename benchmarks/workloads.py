"""The headline sweep workloads, built the same way for any version of ctr_jax.

Each workload is a robot, a batch of joints and loads, solver settings and sweep options, made from a
fixed random seed so that two checkouts solve exactly the same problems. The module imports only what
`ctr_jax` has exposed since its first sweeps (`Tube`, `Robot`, `Joints`, `Loads`, `ShootingSolver`,
`sweep`, `load_robot`; `Broyden` where it exists), so the asv suite (`benchmarks/benchmarks.py`) and
`experiments/physical_sweeps.py` can time old commits with it.

- `table1`: the paper's Table 1 robot (two identical tubes), random base rotations with a relative angle
  within +-120 deg, random tip forces up to 2 N, cold starts; 8 RK4 steps, step tolerance 1e-6, Broyden.
- `three_tube`: the staggered 3-tube robot of the benchmark (outer to inner 150 / 200 / 250 mm, curved
  50 / 70 / 90 mm), random staggered translations, outer rotation random and the others within +-120 deg
  of it, the same forces; 24 steps, Broyden, Newton steps limited to `max_step=0.3`.
- `comet_nylon`: the soft preset at random joints (rotations over the full circle, translations within
  the COMET dataset's range), unloaded, 32 steps, default tolerances.
- `continuation`: lines of 64 inner-tube rotations (-120..120 deg) of the Table 1 robot under a random
  tip force per line, solved along the line (`continuation_axis=0`), fast setting.
"""

from __future__ import annotations

import dataclasses
import inspect

import numpy as np

SIZES = {"table1": 8192, "three_tube": 2048, "comet_nylon": 400, "continuation": 64 * 64}


@dataclasses.dataclass
class Workload:
    name: str
    robot: object
    joints: object
    loads: object
    solver: object
    options: dict

    @property
    def size(self) -> int:
        return int(np.prod(self.joints.translation.shape[:-1]))

    def run(self, ctr):
        return ctr.sweep(self.robot, self.joints, self.loads, solver=self.solver, progress=False, **self.options)


def _solver(ctr, stability, broyden=False, **settings):
    """`ctr.ShootingSolver(**settings)` with `stability` where this version has the setting (None: its
    default), and Broyden's iteration from a guess if `broyden` (`root_finder=ctr.Broyden()`, or
    `method="broyden"` in versions that chose it by name)."""
    parameters = inspect.signature(ctr.ShootingSolver).parameters
    if stability is not None and "stability" in parameters:
        settings["stability"] = stability
    if broyden and "root_finder" in parameters:
        settings["root_finder"] = ctr.Broyden()
    elif broyden:
        settings["method"] = "broyden"
    return ctr.ShootingSolver(**settings)


def _forces(rng, count):
    direction = rng.normal(size=(count, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    return direction * rng.uniform(0, 2.0, (count, 1))


def table1(ctr, jnp, size=None, stability=None) -> Workload:
    size = size or SIZES["table1"]
    rng = np.random.default_rng(0)
    base = rng.uniform(-np.pi, np.pi, size)
    relative = rng.uniform(-np.deg2rad(120), np.deg2rad(120), size)
    rotation = np.stack([base, base + relative], 1)
    forces = _forces(rng, size)
    tube = ctr.Tube(length=0.084, curved_length=0.084, curvature=1 / 0.060, bending_stiffness=0.0202,
                    torsional_stiffness=0.0156)
    return Workload("table1", ctr.Robot(tubes=(tube, tube)),
                    ctr.Joints(jnp.zeros(rotation.shape), jnp.asarray(rotation)),
                    ctr.Loads(tip_force=jnp.asarray(forces)),
                    _solver(ctr, stability, num_steps=8, rtol=1e-6, atol=1e-6, broyden=True), {})


def three_tube_robot(ctr):
    return ctr.Robot(tubes=(
        ctr.Tube(length=0.15, curved_length=0.05, curvature=1 / 0.12, bending_stiffness=0.08, torsional_stiffness=0.06),
        ctr.Tube(length=0.20, curved_length=0.07, curvature=1 / 0.09, bending_stiffness=0.03,
                 torsional_stiffness=0.023),
        ctr.Tube(length=0.25, curved_length=0.09, curvature=1 / 0.07, bending_stiffness=0.012,
                 torsional_stiffness=0.009),
    ))


def three_tube(ctr, jnp, size=None, stability=None) -> Workload:
    size = size or SIZES["three_tube"]
    rng = np.random.default_rng(3)
    beta1 = rng.uniform(-0.03, 0.0, size)
    beta2 = beta1 - rng.uniform(0.0, 0.04, size)
    beta3 = beta2 - rng.uniform(0.0, 0.04, size)
    outer = rng.uniform(-np.pi, np.pi, (size, 1))
    rotation = np.concatenate([outer, outer + rng.uniform(-1, 1, (size, 2)) * np.deg2rad(120)], 1)
    forces = _forces(rng, size)
    return Workload("three_tube", three_tube_robot(ctr),
                    ctr.Joints(jnp.asarray(np.stack([beta1, beta2, beta3], 1)), jnp.asarray(rotation)),
                    ctr.Loads(tip_force=jnp.asarray(forces)),
                    _solver(ctr, stability, num_steps=24, rtol=1e-6, atol=1e-6, broyden=True, max_step=0.3),
                    {})


def comet_nylon(ctr, jnp, size=None, stability=None) -> Workload:
    size = size or SIZES["comet_nylon"]
    rng = np.random.default_rng(1)
    middle = rng.uniform(-0.080, -0.060, size)
    inner = np.maximum(rng.uniform(-0.160, -0.110, size), middle - 0.080)
    joints = ctr.Joints(jnp.asarray(np.stack([np.zeros(size), middle, inner], 1)),
                        jnp.asarray(rng.uniform(-np.pi, np.pi, (size, 3))))
    return Workload("comet_nylon", ctr.load_robot("comet_nylon"), joints, ctr.Loads(),
                    _solver(ctr, stability, num_steps=32), {})


def continuation(ctr, jnp, size=None, stability=None) -> Workload:
    lines = (size or SIZES["continuation"]) // 64
    rng = np.random.default_rng(2)
    angle = np.deg2rad(np.linspace(-120, 120, 64))
    outer = rng.uniform(-np.pi, np.pi, lines)
    rotation = np.stack([np.broadcast_to(outer, (64, lines)), outer[None, :] + angle[:, None]], -1)
    force = np.broadcast_to(_forces(rng, lines), (64, lines, 3))
    tube = ctr.Tube(length=0.084, curved_length=0.084, curvature=1 / 0.060, bending_stiffness=0.0202,
                    torsional_stiffness=0.0156)
    return Workload("continuation", ctr.Robot(tubes=(tube, tube)),
                    ctr.Joints(jnp.zeros(rotation.shape), jnp.asarray(rotation)),
                    ctr.Loads(tip_force=jnp.asarray(force)),
                    _solver(ctr, stability, num_steps=8, rtol=1e-6, atol=1e-6, broyden=True),
                    {"continuation_axis": 0})


WORKLOADS = {"table1": table1, "three_tube": three_tube, "comet_nylon": comet_nylon, "continuation": continuation}
