"""Seed tables for inverse kinematics: the stable equilibria of a sweep over quasi-random feasible joints,
searched for the entries nearest a target (tip space)."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .._batch._batching import (
    load_batch_shape,
)
from .._batch._sweep import sweep
from .._joints import Joints
from .._loads import Loads
from .._robot import Robot
from .._shooting._settings import ShootingSolver
from ._joint_limits import JointLimits, feasible_joints


class SeedTable(eqx.Module):
    """Stable equilibria of quasi-random feasible joints (`ctr.ik_seed_table`): the starts of
    `ctr.inverse_kinematics` for targets without a guess (nearest entries in tip space).

    - `joints` (T, 2N): (beta, alpha), m and rad; `tip_position` (T, 3) m and `tip_rotation`
      (T, 3, 3), world frame; `unknowns` (T, N + 2) N m: the shooting unknowns of the equilibria;
    - `loads`: the loads they were solved under (unbatched). Only stable entries are kept.
    """

    joints: Float[Array, "T 2N"]
    tip_position: Float[Array, "T 3"]
    tip_rotation: Float[Array, "T 3 3"]
    unknowns: Float[Array, "T M"]
    loads: Loads


def ik_seed_table(robot: Robot, loads: Loads | None = None, *, limits: JointLimits | None = None, count: int = 512,
                  solver: ShootingSolver = ShootingSolver(), seed: int = 0, chunk_size: int | None = None,
                  progress: bool = False, devices=None) -> SeedTable:
    """Sweep `count` random feasible joint values (within `limits`; rotations uniform in [-pi, pi]
    where unbounded) under `loads` (unbatched) and keep the stable equilibria as IK starts
    (`chunk_size`, `progress`, `devices`: as `ctr.sweep`)."""
    loads = Loads() if loads is None else loads
    if load_batch_shape(loads) != ():
        raise ValueError("ik_seed_table: loads must be unbatched (one load case per table)")
    if count < 1:
        raise ValueError(f"ik_seed_table: count must be >= 1, got {count}")
    feasible = feasible_joints(robot, limits)
    n = robot.num_tubes
    unit = np.random.default_rng(seed).uniform(size=(count, 2 * n))
    q = feasible.from_unit_box(jnp.asarray(unit, jnp.result_type(float)))
    result = sweep(robot, Joints(q[:, :n], q[:, n:]), loads, solver=solver, samples="tip", chunk_size=chunk_size,
                   progress=progress, devices=devices)
    keep = np.flatnonzero(np.asarray(result.stable) & np.asarray(result.valid))
    if keep.size == 0:
        raise ValueError("ik_seed_table: no stable equilibrium among the sampled joints (more count, other loads?)")
    eq = result.equilibrium
    return SeedTable(joints=q[keep], tip_position=jnp.asarray(eq.tip_position)[keep],
                     tip_rotation=jnp.asarray(eq.tip_rotation)[keep], unknowns=jnp.asarray(eq.shooting_unknowns)[keep],
                     loads=loads)


def nearest_seeds(table: SeedTable, positions, rotations, orientation_weight: float, count: int) -> np.ndarray:
    """Indices (B, count) of the table entries nearest each target (tip distance, plus the weighted
    orientation distance when orientations are given), nearest first."""
    tips = np.asarray(table.tip_position)
    frames = np.asarray(table.tip_rotation).reshape(-1, 9)
    count = min(count, tips.shape[0])
    out = []
    for start in range(0, positions.shape[0], 4096):
        p = positions[start:start + 4096]
        d = np.sum((p[:, None, :] - tips[None]) ** 2, axis=-1)
        if rotations is not None:
            r = rotations[start:start + 4096].reshape(-1, 9)
            d = d + 0.5 * orientation_weight**2 * np.sum((r[:, None, :] - frames[None]) ** 2, axis=-1)
        order = np.argpartition(d, count - 1, axis=1)[:, :count] if count < d.shape[1] else np.argsort(d, axis=1)
        order = np.take_along_axis(order, np.argsort(np.take_along_axis(d, order, axis=1), axis=1), axis=1)
        out.append(order)
    return np.concatenate(out)
