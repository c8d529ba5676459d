"""The rules that joint and load values must satisfy for a robot, in one table, applied eagerly
(concrete values: `ValueError` at once) or inside traced code (`eqx.error_if`, raised at run time).

`ctr.solve`, `ctr.solve_energy`, `ctr.sweep`, `ctr.calibrate`, robot files and the CLI all use this
table, so that their checks cannot drift apart.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ._joints import Joints
from ._loads import Loads
from ._robot import Robot
from ._segments import distal_ends
from ._validation import branched_error_if, is_concrete, namespace, on_host

# Nesting checks allow this much rounding (m), so that tube ends meant to coincide may differ by an ulp.
NESTING_TOLERANCE = 1e-9


def configuration_checks(robot: Robot, joints: Joints, loads: Loads):
    """(condition that must hold, message) pairs that involve joint and load values."""
    # concrete values are checked in NumPy (no small JAX programs to compile), traced ones in JAX
    xp = namespace(robot, joints, loads)
    beta = on_host(joints.translation)
    ends = distal_ends(robot, joints, xp)
    slack = NESTING_TOLERANCE
    base_detail = end_detail = ""
    if xp is np:  # name the first offending pair of tubes with their values
        b, e = np.asarray(beta, float), np.asarray(ends, float)
        base_detail = _first_broken_pair(robot, b[:-1] < b[1:] - slack, "has beta =", b, "in front of", "at beta =")
        end_detail = _first_broken_pair(robot, e[:-1] > e[1:] + slack, "ends at beta + L =", e, "behind", "at")
    checks = [
        (xp.all(xp.isfinite(beta)), "Joints.translation: must be finite (no NaN or infinity)"),
        (xp.all(xp.isfinite(on_host(joints.rotation))), "Joints.rotation: must be finite (no NaN or infinity)"),
        (xp.all(beta <= 0), "Joints.translation: every beta_i must be <= 0"),
        (xp.all(beta[:-1] >= beta[1:] - slack),
         "Joints.translation: nesting order broken, need beta_outer >= beta_inner (an inner "
         "tube's base cannot be in front of its outer tube's base)" + base_detail),
        (xp.all(ends > 0),
         "Joints.translation: a tube's distal end beta_i + L_i lies at or behind s = 0"),
        (xp.all(ends[:-1] <= ends[1:] + slack),
         "Joints.translation: nesting order broken, every inner tube's distal end beta_i + L_i "
         "must be at or beyond its outer tube's (1 nm rounding allowed)" + end_detail),
        (xp.all(on_host(loads.point_force_positions) <= ends[-1]),
         "Loads.point_force_positions: must be <= the robot tip arc length beta_N + L_N"),
    ]
    for name in ("tip_force", "tip_moment", "point_forces", "point_force_positions",
                 "distributed_force", "distributed_moment"):
        checks.append((xp.all(xp.isfinite(on_host(getattr(loads, name)))),
                       f"Loads.{name}: must be finite (no NaN or infinity)"))
    if loads.tube_distributed_force is not None:
        checks.append((xp.all(xp.isfinite(on_host(loads.tube_distributed_force))),
                       "Loads.tube_distributed_force: must be finite (no NaN or infinity)"))
    return checks


def _first_broken_pair(robot: Robot, broken, inner_says: str, values, relation: str, outer_says: str) -> str:
    """": inner (tubes[i+1]) <inner_says> v mm, <relation> outer (tubes[i]) <outer_says> v mm" for the
    first pair (outer i, inner i + 1) where `broken` (N - 1,) holds, values in m; "" if none."""
    bad = np.flatnonzero(broken)
    if not bad.size:
        return ""
    i, names = int(bad[0]), robot.tube_names
    return (f": {names[i + 1]} (tubes[{i + 1}]) {inner_says} {values[i + 1] * 1e3:.6g} mm, {relation} "
            f"{names[i]} (tubes[{i}]) {outer_says} {values[i] * 1e3:.6g} mm")


def configuration_flags(robot: Robot, joints: Joints, loads: Loads) -> jax.Array:
    """The conditions of `configuration_checks` stacked into a bool array (one per rule, same order)."""
    return jnp.stack([jnp.asarray(condition) for condition, _ in configuration_checks(robot, joints, loads)])


def first_broken_rule(robot: Robot, joints: Joints, loads: Loads) -> str | None:
    """The message of the first rule that concrete (unbatched) joints and loads break, or None."""
    return next((message for condition, message in configuration_checks(robot, joints, loads)
                 if not bool(condition)), None)


def apply_checks(checks, joints: Joints) -> Joints:
    """Raise the first broken check now when its condition is concrete; else tie every check to the
    joints with `eqx.error_if` (raised when the traced code runs). Returns the (tied) joints."""
    if is_concrete([condition for condition, _ in checks]):
        for condition, message in checks:
            if not bool(condition):
                raise ValueError(message)
        return joints
    # one run-time check for all the rules (one host callback, not one per rule: each callback makes
    # the program slower to compile and keeps it out of JAX's persistent compilation cache); it
    # raises the message of the first broken rule (of the highest-numbered one across a vmapped batch)
    broken = jnp.stack([jnp.logical_not(condition) for condition, _ in checks])
    translation = branched_error_if(joints.translation, jnp.any(broken), jnp.argmax(broken),
                                    [message for _, message in checks])
    return Joints(translation, joints.rotation)


def check_shapes(robot: Robot, joints: Joints, loads: Loads) -> None:
    """Static shape checks of one (unbatched) configuration."""
    n = robot.num_tubes
    if joints.translation.shape != (n,):
        raise ValueError(
            f"Joints.translation: expected shape ({n},) for a robot of {n} tubes, got "
            f"{joints.translation.shape} (batch with jax.vmap)"
        )
    if joints.rotation.shape != (n,):
        raise ValueError(f"Joints.rotation: expected shape ({n},), got {joints.rotation.shape}")
    for name in ("tip_force", "tip_moment", "distributed_force", "distributed_moment"):
        if getattr(loads, name).shape != (3,):
            raise ValueError(f"Loads.{name}: expected shape (3,), got {getattr(loads, name).shape}"
                             " (batch with jax.vmap)")
    k = loads.point_force_positions.shape
    if len(k) != 1 or loads.point_forces.shape != (k[0], 3):
        raise ValueError(f"Loads.point_forces: expected shapes (K,) and (K, 3), got {k} and "
                         f"{loads.point_forces.shape}")
    if loads.tube_distributed_force is not None and loads.tube_distributed_force.shape != (n, 3):
        raise ValueError(f"Loads.tube_distributed_force: expected shape ({n}, 3), got "
                         f"{loads.tube_distributed_force.shape}")
