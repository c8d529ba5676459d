"""Arc-length segmentation of the backbone at tube transitions, and the integration grid.

The tube ends, the starts of precurvature sections and the points where point forces act split
[0, tip] into segments on which the set of present tubes, their precurvature and the distributed
load are constant, so the rod equations are smooth inside each segment. Their number is static
(it depends only on the robot's structure and the number of point forces), while the breakpoints
move with the joints; zero-length segments are allowed.

A fixed total number of integration steps is spread over the segments in proportion to their
lengths (largest-remainder rounding, at least one step for every segment of positive length), so
every breakpoint falls on a step boundary and the step size is nearly uniform along the robot.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from ._joints import Joints
from ._loads import Loads
from ._robot import Robot


class StepGrid(eqx.Module):
    """Per-step data for one configuration: M steps covering [0, tip].

    Fields are arrays with a leading step axis of static length M.
    - `start` (M,) m: arc length at the start of the step; `size` (M,) m: its length (>= 0).
    - `first_in_segment` (M,) bool: the step starts a new segment (the vector field jumps there).
    - `present` (M, N) 0/1: tube i exists along the step; `outermost` (M, N) 0/1: it is the
      outermost present tube (it carries the axial part of the distributed moment).
    - `precurvature` (M, N, 2) 1/m: (kappa_x, kappa_y) of each tube in its own frame.
    - `force_rate` (M, 3) N/m: distributed force (world) along the step.
    - `segment_end` (M,) m and `force_at_segment_end` (M, 3) N: the internal force n just before
      the end of the step's segment, so that n(s) = force_at_segment_end + force_rate (end - s).
    """

    start: Float[Array, " M"]
    size: Float[Array, " M"]
    first_in_segment: Bool[Array, " M"]
    present: Float[Array, "M N"]
    outermost: Float[Array, "M N"]
    precurvature: Float[Array, "M N 2"]
    force_rate: Float[Array, "M 3"]
    segment_end: Float[Array, " M"]
    force_at_segment_end: Float[Array, "M 3"]

    def internal_force(self, s, step=None):
        """Internal force n(s) (world, N) at arc lengths `s`, on the steps that hold them: `step`
        indexes the steps (default: all of them, one `s` per step; a scalar `s` on a single step
        row also works inside the vector field)."""
        if step is None:
            return self.force_at_segment_end + self.force_rate * (self.segment_end - s)[..., None]
        return (self.force_at_segment_end[step]
                + self.force_rate[step] * (self.segment_end[step] - s)[..., None])


def distal_ends(robot: Robot, joints: Joints, xp=jnp) -> Float[Array, " N"]:
    """Arc length of every tube's distal end, beta_i + L_i (m); `xp=numpy` for concrete values
    computes it in NumPy."""
    return xp.asarray(joints.translation) + xp.asarray(robot.lengths)


def num_breakpoints(robot: Robot, loads: Loads) -> int:
    """Static number of breakpoints, 0 and the tip included."""
    sections = sum(int(t.section_starts.shape[0]) - 1 for t in robot.tubes)
    return 1 + sections + robot.num_tubes + loads.num_point_forces


def breakpoints(robot: Robot, joints: Joints, loads: Loads) -> Float[Array, " B"]:
    """Sorted breakpoints in [0, tip] (m): 0, section starts, tube ends, point-force positions."""
    ends = distal_ends(robot, joints)
    tip = ends[-1]
    points = [jnp.zeros((1,), tip.dtype)]
    for i, tube in enumerate(robot.tubes):
        points.append(jnp.clip(joints.translation[i] + tube.section_starts[1:], 0.0, tip))
    points.append(jnp.clip(ends, 0.0, tip))
    points.append(jnp.clip(loads.point_force_positions, 0.0, tip))
    return _sort_few(jnp.concatenate(points))


# A robot has a handful of breakpoints and segments, so the sorting and searching below compare all
# pairs: a few elementwise operations that XLA fuses, where `jnp.sort`, `jnp.argsort` and the default
# `jnp.searchsorted` are loops (and batched while loops under `jax.vmap`). The results are the same.


def _stable_rank(values: Float[Array, " G"]) -> Int[Array, " G"]:
    """Each element's position in a stable ascending sort of `values` (`argsort(argsort(values))`)."""
    index = jnp.arange(values.shape[0])
    before = (values[None, :] < values[:, None]) | ((values[None, :] == values[:, None])
                                                    & (index[None, :] < index[:, None]))
    return jnp.sum(before, axis=1)


def _sort_few(values: Float[Array, " G"]) -> Float[Array, " G"]:
    """`values` in ascending order (derivatives follow the elements)."""
    rank = _stable_rank(values)
    return jnp.sum(jnp.where(rank[None, :] == jnp.arange(values.shape[0])[:, None], values[None, :], 0.0), axis=1)


def _allocate_steps(lengths: Float[Array, " G"], num_steps: int) -> Int[Array, " G"]:
    """Steps per segment: >= 1 for positive length, the rest by largest remainder; sums to M.

    The allocation is piecewise constant in the breakpoints, and the discrete solution jumps (by
    the discretisation error) where it changes. Round joint values often give exact ties between
    remainders, so remainders are compared with a fixed per-segment bias of up to 0.1 step: that
    moves the switching points away from round values (by ~0.1 step length), where derivatives
    and finite differences are taken.
    """
    positive = (lengths > 0).astype(jnp.int32)
    spare = num_steps - jnp.sum(positive)
    total = jnp.sum(lengths)
    share = spare.astype(lengths.dtype) * lengths / total
    floor = jnp.floor(share)
    deficit = spare - jnp.sum(floor.astype(jnp.int32))
    golden = 0.6180339887498949
    bias = 0.1 * ((jnp.arange(lengths.shape[0]) + 1) * golden % 1.0)
    rank = _stable_rank(-(share - floor + bias))
    return positive + floor.astype(jnp.int32) + (rank < deficit).astype(jnp.int32)


def _segment_force_at_end(
    breaks: Float[Array, " B"], force_rate: Float[Array, "G 3"], loads: Loads
) -> Float[Array, "G 3"]:
    """Internal force (world, N) just before the end of every segment, from the tip backwards."""
    lengths = breaks[1:] - breaks[:-1]
    distributed = force_rate * lengths[:, None]
    # sum of the distributed force over all segments beyond segment j
    beyond = jnp.cumsum(distributed[::-1], axis=0)[::-1] - distributed
    ends = breaks[1:]
    # point forces at or beyond the end of the segment act on it (a point force is a breakpoint)
    acting = (loads.point_force_positions[None, :] >= ends[:, None]).astype(force_rate.dtype)
    points = acting @ loads.point_forces
    return loads.tip_force[None, :] + beyond + points


def precurvatures_at(robot: Robot, joints: Joints, arc_length: Float[Array, " G"]) -> Float[Array, "G N 2"]:
    """Each tube's precurvature (kappa_x, kappa_y) (1/m, its material frame) at the backbone arc lengths
    `arc_length` (m): the section of tube i that contains s - beta_i (the first or last section beyond
    the tube's ends)."""
    precurvature = []
    for i, tube in enumerate(robot.tubes):
        local = arc_length - joints.translation[i]
        section = jnp.clip(jnp.searchsorted(tube.section_starts, local, side="right", method="compare_all") - 1,
                           0, tube.section_starts.shape[0] - 1)
        precurvature.append(tube.section_curvatures[section])
    return jnp.stack(precurvature, axis=1)


def distributed_force_rate(loads: Loads, present: Float[Array, "G N"]) -> Float[Array, "G 3"]:
    """The distributed force per unit length (N/m, world) on pieces of the backbone where the tubes
    `present` (G, N) (0/1) are: the uniform force plus each present tube's own (e.g. its weight)."""
    force_rate = jnp.broadcast_to(loads.distributed_force, (present.shape[0], 3))
    if loads.tube_distributed_force is not None:
        force_rate = force_rate + present @ loads.tube_distributed_force
    return force_rate


def step_grid(robot: Robot, joints: Joints, loads: Loads, num_steps: int) -> StepGrid:
    """Segment the backbone of one configuration and lay `num_steps` integration steps over it."""
    num_segments = num_breakpoints(robot, loads) - 1
    if num_steps < num_segments:
        raise ValueError(
            f"ShootingSolver.num_steps: must be >= the number of segments ({num_segments}) "
            f"for this robot and load, got {num_steps}"
        )
    breaks = breakpoints(robot, joints, loads)
    lengths = breaks[1:] - breaks[:-1]
    middle = 0.5 * (breaks[1:] + breaks[:-1])
    dtype = breaks.dtype

    ends = distal_ends(robot, joints)
    # tube i is present in a segment that starts before its end (every end is a breakpoint); not
    # the midpoint test: a segment of rounding size (tube ends flush to 1e-17 m) has its midpoint
    # rounded onto its end, and would have no tube in it at all
    present = (breaks[:-1, None] < ends[None, :]).astype(dtype)  # (G, N)
    previous = jnp.concatenate([jnp.zeros_like(present[:, :1]), present[:, :-1]], axis=1)
    outermost = present * (1 - previous)
    precurvature = precurvatures_at(robot, joints, middle)  # (G, N, 2)
    force_rate = distributed_force_rate(loads, present)
    force_at_end = _segment_force_at_end(breaks, force_rate, loads)

    counts = _allocate_steps(lengths, num_steps)
    first_step = jnp.cumsum(counts) - counts
    step = jnp.arange(num_steps)
    segment = jnp.clip(jnp.searchsorted(jnp.cumsum(counts), step, side="right", method="compare_all"), 0,
                       num_segments - 1)
    local_index = step - first_step[segment]
    size = lengths[segment] / jnp.maximum(counts[segment], 1).astype(dtype)
    return StepGrid(
        start=breaks[segment] + local_index.astype(dtype) * size,
        size=size,
        first_in_segment=local_index == 0,
        present=present[segment],
        outermost=outermost[segment],
        precurvature=precurvature[segment],
        force_rate=force_rate[segment],
        segment_end=breaks[1:][segment],
        force_at_segment_end=force_at_end[segment],
    )
