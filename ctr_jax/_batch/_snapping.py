"""Snapping along an actuation path: continuation, stability margin, and the jumps between branches.

Along a path of joint values (e.g. the inner tube rotated from 0 to 360 deg with the outer fixed)
each equilibrium is solved from its predecessor's (continuation), and its stability margin is
computed (`ctr.stability`). A robot above the stability threshold reaches a fold where the tracked
branch loses stability (the margin crosses zero) and ceases to exist; the next solve lands on
another branch: the robot snaps. With `ShootingSolver(stability="ensure")` (the default) the solve
after the fold lands on a stable branch: where the continuation's root is unstable, the energy is
descended from it (as the robot would move). `trace_path` reports every snap with the path parameter
at the fold (the margin's zero, interpolated between samples) and the tip jump.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .._equilibrium import Equilibrium
from .._joints import Joints
from .._loads import Loads
from .._robot import Robot
from .._shooting._settings import ShootingSolver
from .._shooting._solve import solve


class Snap(eqx.Module):
    """One snap: `index` of the first sample on the new branch, `parameter` at the fold (the path
    parameter where the margin reaches zero), and `jump` (3,) m, the tip displacement."""

    index: int = eqx.field(static=True)
    parameter: float = eqx.field(static=True)
    jump: np.ndarray


class PathTrace(eqx.Module):
    """Result of `trace_path`: per-sample `equilibrium` (batched, K), `margin` (K,), `stable` (K,),
    the `parameter` values (K,) and the detected `snaps`."""

    parameter: np.ndarray
    equilibrium: Equilibrium
    margin: np.ndarray
    stable: np.ndarray
    snaps: tuple[Snap, ...]


@eqx.filter_jit
def _follow(robot, path_joints, loads, solver, first):
    """Continuation along the path from its first sample's equilibrium `first` (module-level: compiled
    once). The first sample is solved outside this program, by the eager `solve` whose small programs
    other solves share: here the scan body is the one copy of the (large, with "ensure") solve."""

    def step(previous, joint):
        guess = jnp.where(previous.converged, previous.shooting_unknowns, jnp.nan)
        eq = solve(robot, Joints(*joint), loads, solver=solver, guess=guess)
        # past a fold the neighbour's solution may be a poor start: fall back to the default guess (a
        # real branch: one path is not batched). With "ensure" the solve has already descended the
        # energy from the rigid shape after a failed search.
        if solver.stability != "ensure":
            eq = jax.lax.cond(eq.converged, lambda: eq, lambda: solve(robot, Joints(*joint), loads, solver=solver))
        return eq, eq

    _, rest = jax.lax.scan(step, first, (path_joints.translation[1:], path_joints.rotation[1:]))
    return jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a[None], b]), first, rest)


def trace_path(
    robot: Robot,
    joints: Joints,
    loads: Loads | None = None,
    *,
    parameter: Float[Array, " K"] | None = None,
    solver: ShootingSolver = ShootingSolver(),
    jump_factor: float = 8.0,
) -> PathTrace:
    """Follow the equilibrium along the joint path `joints` (arrays (K, N)) with continuation.

    A snap is reported between consecutive converged samples i < k (a sample whose solve did not
    converge, `equilibrium.converged` False, is stepped over) when the tip moves more than
    `jump_factor` times the median tip step along the path, or the margin goes from positive to
    negative; `Snap.index` is k.
    `parameter` (K,) labels the samples (default: 0..K-1).
    """
    loads = Loads() if loads is None else loads
    count = joints.translation.shape[0]
    parameter = np.arange(count, dtype=float) if parameter is None else np.asarray(parameter, float)

    if solver.stability == "off":
        raise ValueError("trace_path: ShootingSolver.stability must be 'ensure' or 'check' (snaps are found "
                         "from the stability margin)")
    first = solve(robot, Joints(joints.translation[0], joints.rotation[0]), loads, solver=solver)
    path = _follow(robot, joints, loads, solver, first)
    margin = np.asarray(path.margin)
    stable = np.asarray(path.stable)
    stabilised = np.asarray(path.stabilised)
    tip = np.asarray(path.tip_position)
    # snaps are looked for between consecutive converged samples: a sample whose solve failed has no
    # shape (its margin is NaN), so the jump is measured across it
    ok = np.flatnonzero(np.asarray(path.converged))
    steps = np.linalg.norm(np.diff(tip[ok], axis=0), axis=1)
    typical = np.median(steps) if steps.size else 0.0
    snaps: list[Snap] = []
    came_from: list[int] = []  # the converged sample before each snap
    for j in range(1, ok.size):
        i, k, step = int(ok[j - 1]), int(ok[j]), steps[j - 1]
        # a jump of the tip, or the continuation's root was unstable and the descent left the branch
        jumped = step > jump_factor * max(typical, 1e-12) or (stabilised[k] and step > 2 * typical)
        lost = margin[i] > 0 and margin[k] <= 0
        if not (jumped or (lost and step > 2 * typical)):
            continue
        # the fold: where the margin of the tracked branch reaches zero, extrapolated on that branch, and
        # before the next sample (the first one off the branch, or whose solve failed)
        before = int(ok[max(j - 2, 0)])
        m0, m1 = margin[before], margin[i]
        p0, p1 = parameter[before], parameter[i]
        fold = p1 if m1 == m0 else float(np.clip(p0 - m0 * (p1 - p0) / (m1 - m0), p1, parameter[i + 1]))
        if snaps and snaps[-1].index == i:  # one snap spread over two samples
            snaps[-1] = Snap(index=snaps[-1].index, parameter=snaps[-1].parameter, jump=tip[k] - tip[came_from[-1]])
            continue
        snaps.append(Snap(index=k, parameter=fold, jump=tip[k] - tip[i]))
        came_from.append(i)
    return PathTrace(parameter=parameter, equilibrium=path, margin=margin, stable=stable, snaps=tuple(snaps))
