"""The minimum-energy formulation (Huang, He, Yang, Guang 2017, eqs. (12)-(15)): the potential energy
of a conformation, and equilibria found by minimising a discretised energy (no shooting).

The loaded robot is a conservative system: dead loads fixed in the world frame are the gradient of
their work potential, so an equilibrium is a stationary point of

    J = sum_i int_{beta_i}^{beta_i + L_i} [ EI_i/2 |u_ixy - u*_i|^2 + GJ_i/2 u_iz^2 ] ds
        - F_tip . p(tip) - sum_k F_k . p(s_k) - int_0^tip f(s) . p(s) ds            (joules),

and a stable equilibrium is a minimum. Along the exposed robot (s in [0, tip]) tube i's curvature in
its own material frame is u_ixy = Rz(-theta_i) omega, u_iz = theta_i', with omega = (omega_x,
omega_y) the backbone curvature in the Bishop frame and theta_i the tube's angle about the tangent
relative to that frame (the conventions of `ctr.solve`, see the README). Behind s = 0 the actuation
unit holds each tube straight (u_ixy = 0): a precurved section there stores EI_i/2 |u*_i|^2 per
unit length (a constant), and the tube twists uniformly from alpha_i at beta_i to theta_i(0) at
s = 0, storing GJ_i / (2 |beta_i|) (theta_i(0) - alpha_i)^2 (with beta_i = 0: theta_i(0) = alpha_i).
f(s) is the uniform distributed force plus the per-tube forces of the tubes present at s.

Moments have no work potential here: a moment fixed in the world frame is not the gradient of any
function of the rotation in 3D (rotations do not commute), so `Loads.tip_moment` and
`Loads.distributed_moment` must be zero; both functions raise `ValueError` otherwise.

The discretised energy and its minimisation are in `_minimise.py`.
"""
from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from .._configuration import apply_checks, check_shapes, configuration_checks
from .._equilibrium import Equilibrium
from .._joints import Joints
from .._loads import Loads
from .._robot import Robot
from .._rod._vector_field import bending_curvature
from .._segments import (
    breakpoints,
    distal_ends,
    distributed_force_rate,
    num_breakpoints,
    precurvatures_at,
)
from .._validation import error_if

# -------------------------------------------------------------------------------------------------
# small helpers


def rotate_xy(angle, vector):
    """Rz(angle) applied to the 2-vectors `vector` (..., 2); `angle` broadcasts against (...)."""
    c, s = jnp.cos(angle), jnp.sin(angle)
    return jnp.stack([c * vector[..., 0] - s * vector[..., 1], s * vector[..., 0] + c * vector[..., 1]],
                     axis=-1)


def _series(x, coefficients):
    """sum_k coefficients[k] x^k by Horner's rule."""
    total = jnp.full_like(x, coefficients[-1])
    for c in coefficients[-2::-1]:
        total = total * x + c
    return total


MAX_ELEMENT_ANGLE = 1.5  # rad

# Taylor coefficients in x = a^2 of sin(a)/a, (1 - cos a)/a^2 and (a - sin a)/a^3, to x^8: below
# 1e-14 relative error for a <= 1.5 rad (an element bends far less on any useful grid); polynomials
# are smooth at a = 0 and cheap to differentiate twice.
_SINC = tuple((-1) ** k / math.factorial(2 * k + 1) for k in range(9))
_ONE_MINUS_COS = tuple((-1) ** k / math.factorial(2 * k + 2) for k in range(9))
_A_MINUS_SIN = tuple((-1) ** k / math.factorial(2 * k + 3) for k in range(9))


def arc_functions(a2):
    """sin(a)/a, (1 - cos a)/a^2 and (a - sin a)/a^3 of a = sqrt(a2) (a <= 1.5 rad)."""
    return _series(a2, _SINC), _series(a2, _ONE_MINUS_COS), _series(a2, _A_MINUS_SIN)


def check_loads(robot: Robot, joints: Joints, loads: Loads, caller: str) -> Joints:
    """Shape checks, the nesting/load checks of `ctr.solve`, and zero moments (see the module doc)."""
    check_shapes(robot, joints, loads)
    checks = configuration_checks(robot, joints, loads)
    checks.append((moments_are_zero(loads),
                   f"{caller}: Loads.tip_moment and Loads.distributed_moment must be zero (a moment fixed "
                   "in the world frame has no work potential in 3D); use ctr.solve for moment loads"))
    return apply_checks(checks, joints)


def moments_are_zero(loads: Loads):
    """True when the loads have an energy (no tip or distributed moment; see the module docstring)."""
    return jnp.all(loads.tip_moment == 0) & jnp.all(loads.distributed_moment == 0)


def behind_base_bending_energy(robot: Robot, joints: Joints) -> Float[Array, ""]:
    """EI_i/2 |u*_i|^2 integrated over the part of every tube behind s = 0 (held straight), J."""
    total = jnp.zeros((), joints.translation.dtype)
    for i, tube in enumerate(robot.tubes):
        beta = joints.translation[i]
        starts = beta + tube.section_starts
        ends = jnp.concatenate([starts[1:], (beta + tube.length)[None]])
        behind = jnp.clip(jnp.minimum(ends, 0.0) - starts, 0.0, None)
        squared = jnp.sum(tube.section_curvatures**2, axis=1)
        total = total + 0.5 * tube.bending_stiffness * jnp.sum(squared * behind)
    return total


def _transmission_energy(robot: Robot, joints: Joints, base_angles) -> Float[Array, ""]:
    """GJ_i / (2 |beta_i|) (theta_i(0) - alpha_i)^2 summed over tubes with beta_i < 0, J."""
    beta = joints.translation
    behind = beta < 0
    length = jnp.where(behind, -beta, 1.0)
    twist = base_angles - joints.rotation
    return jnp.sum(jnp.where(behind, 0.5 * robot.torsional_stiffness * twist**2 / length, 0.0))


class _IntervalData(eqx.Module):
    """Segment data of the intervals between consecutive samples (found from their midpoints)."""

    size: Float[Array, " I"]
    present: Float[Array, "I N"]
    precurvature: Float[Array, "I N 2"]
    force_rate: Float[Array, "I 3"]
    segment: Int[Array, " I"]


def interval_data(robot: Robot, joints: Joints, loads: Loads, arc_length) -> _IntervalData:
    """Which tubes are present, their precurvature and the distributed force on each interval."""
    middle = 0.5 * (arc_length[1:] + arc_length[:-1])
    ends = distal_ends(robot, joints)
    present = (middle[:, None] < ends[None, :]).astype(arc_length.dtype)
    segment = jnp.searchsorted(breakpoints(robot, joints, loads), middle, side="right", method="compare_all") - 1
    return _IntervalData(size=arc_length[1:] - arc_length[:-1], present=present,
                         precurvature=precurvatures_at(robot, joints, middle),
                         force_rate=distributed_force_rate(loads, present), segment=segment)


def interpolate(points, nodes, values):
    """`values` (K, 3) at the nodes `nodes` (K,) linearly interpolated to `points` (P,): `jnp.interp`
    per column (the same arithmetic, constant beyond the ends), with the interval found by comparing
    all pairs (few points and nodes) instead of `jnp.searchsorted`'s loop."""
    i = jnp.clip(jnp.searchsorted(nodes, points, side="right", method="compare_all"), 1, nodes.shape[0] - 1)
    df = values[i] - values[i - 1]
    dx = (nodes[i] - nodes[i - 1])[:, None]
    delta = (points - nodes[i - 1])[:, None]
    dx0 = jnp.abs(dx) <= np.spacing(np.finfo(nodes.dtype).eps)
    f = jnp.where(dx0, values[i - 1], values[i - 1] + (delta / jnp.where(dx0, 1, dx)) * df)
    f = jnp.where((points < nodes[0])[:, None], values[0], f)
    return jnp.where((points > nodes[-1])[:, None], values[-1], f)


def _composite_weights(local, count):
    """Quadrature weights (in units of the step) of a segment of `count` equal intervals.

    Returns the weight of the interval's left sample and of its right sample (non-zero only for the
    segment's last interval), so that summing over intervals gives composite Simpson (even count),
    Simpson plus one 3/8 panel at the end (odd count >= 3), or the trapezoid (count 1). Error
    O(h^4) on each segment with two intervals or more.
    """
    def simpson(index, span):
        weight = jnp.where((index == 0) | (index == span), 1 / 3, jnp.where(index % 2 == 1, 4 / 3, 2 / 3))
        return jnp.where((span > 0) & (index <= span), weight, 0.0)

    def sample_weight(index):
        even = simpson(index, count)
        span = count - 3
        offset = index - span
        three_eighths = jnp.where(offset == 0, 3 / 8, jnp.where((offset == 1) | (offset == 2), 9 / 8,
                                                                 jnp.where(offset == 3, 3 / 8, 0.0)))
        odd = simpson(index, span) + jnp.where(offset >= 0, three_eighths, 0.0)
        return jnp.where(count == 1, 0.5, jnp.where(count % 2 == 0, even, odd))

    left = sample_weight(local)
    right = jnp.where(local == count - 1, sample_weight(count), 0.0)
    return left, right


def _elastic_density(robot: Robot, omega, theta, torsion, present, precurvature):
    """Elastic energy per unit length (J/m) at one arc length, from Bishop-frame fields."""
    bishop = rotate_xy(theta, precurvature)  # (N, 2)
    bending = jnp.sum((omega[None, :] - bishop) ** 2, axis=1)
    return jnp.sum(present * (0.5 * robot.bending_stiffness * bending
                              + 0.5 * robot.torsional_stiffness * torsion**2))


def bishop_moment(robot: Robot, omega, theta, present, precurvature):
    """Bending moment (x, y) in the Bishop frame, N m, from the constitutive law."""
    stiffness = robot.bending_stiffness * present
    return jnp.sum(stiffness[:, None] * (omega[None, :] - rotate_xy(theta, precurvature)), axis=0)


def curvature_from_moment(robot: Robot, moment, theta, present, precurvature):
    """Inverse of `bishop_moment`: omega from the Bishop bending moment and the present tubes (the
    rod's constitutive law, `_rod._vector_field.bending_curvature`)."""
    phasors = jnp.stack([jnp.cos(theta), jnp.sin(theta)], axis=1)
    omega_x, omega_y, _, _ = bending_curvature(moment, phasors, precurvature, robot.bending_stiffness * present)
    return jnp.stack([omega_x, omega_y])


# -------------------------------------------------------------------------------------------------
# the potential energy of a sampled conformation


def potential_energy(robot: Robot, joints: Joints, loads: Loads | None = None, *, equilibrium: Equilibrium
                     ) -> Float[Array, ""]:
    """Potential energy J (joules) of the conformation sampled in `equilibrium` (see the module docstring).

    **Arguments:**
    - `robot`, `joints`, `loads` as for `ctr.solve`; `loads` must have zero `tip_moment` and
      `distributed_moment` (no work potential; `ValueError` otherwise). None: unloaded.
    - `equilibrium`: an `Equilibrium` with backbone samples (`ctr.solve(..., samples="backbone")` or
      `solve_energy(...).equilibrium`), or any conformation in that format. Fields used:
      `arc_length`, `positions` (world, m), `bending_curvature` (Bishop frame, 1/m), `tube_angles`
      (rad) and `tube_torsion` (1/m). The samples must start at s = 0, end at the tip and include
      every breakpoint (tube ends, precurvature starts, point-force positions), with equal spacing
      between consecutive breakpoints, as both solvers' grids have.

    **Quadrature:** composite Simpson (with one 3/8 panel for an odd number of intervals) between
    consecutive breakpoints: fourth order in the sample spacing once every segment holds two
    intervals or more. At a breakpoint the sample holds the curvature on its proximal side (the
    convention of `ctr.solve`); the distal-side curvature is recovered from the continuity of the
    bending moment across the breakpoint (which holds for any equilibrium). Point forces take p at
    their arc length (a sample); the tip force takes the last sample.

    **Returns:** a scalar, J. Terms: the elastic energy of all tubes over their whole length
    (including the straight, twisted part behind s = 0) minus the work potential of the tip force,
    the point forces and the distributed forces (uniform and per tube).
    """
    if loads is None:
        loads = Loads()
    eq = equilibrium
    if eq.arc_length.ndim != 1 or eq.arc_length.shape[0] < 2:
        raise ValueError("potential_energy: equilibrium must carry backbone samples (at least 2; "
                         "ctr.solve(..., samples='backbone')) without batch dimensions (use jax.vmap)")
    joints = check_loads(robot, joints, loads, "potential_energy")
    return _potential_energy(robot, joints, loads, eq)


@eqx.filter_jit
def _potential_energy(robot: Robot, joints: Joints, loads: Loads, eq: Equilibrium):
    s = eq.arc_length
    tip = distal_ends(robot, joints)[-1]
    breaks = breakpoints(robot, joints, loads)
    tolerance = 1e-9 * tip
    on_grid = jnp.all(jnp.min(jnp.abs(breaks[:, None] - s[None, :]), axis=1) <= tolerance)
    ends_match = (jnp.abs(s[0]) <= tolerance) & (jnp.abs(s[-1] - tip) <= tolerance)
    s = error_if(s, jnp.logical_not(on_grid & ends_match),
                 "potential_energy: eq's samples must run from s = 0 to the tip and include every "
                 "breakpoint (tube ends, precurvature starts, point-force positions) of this robot, "
                 "joints and loads")
    return energy_of_samples(robot, joints, loads, eq, s)


def energy_of_samples(robot: Robot, joints: Joints, loads: Loads, eq: Equilibrium, s=None):
    """`potential_energy` without its run-time check of the samples (no host callback: for compiled
    programs whose `eq` comes from a shooting grid, whose samples hold every breakpoint). `s`: the
    samples' arc lengths (default `eq.arc_length`)."""
    s = eq.arc_length if s is None else s
    data = interval_data(robot, joints, loads, s)
    num_intervals = s.shape[0] - 1
    # data of the interval that each sample closes (sample 0: the first interval)
    closes = jnp.concatenate([jnp.zeros(1, jnp.int32), jnp.arange(num_intervals, dtype=jnp.int32)])
    omega, theta, torsion, positions = (eq.bending_curvature, eq.tube_angles, eq.tube_torsion,
                                        eq.positions)
    moment = jax.vmap(lambda w, t, p, k: bishop_moment(robot, w, t, p, k))(
        omega, theta, data.present[closes], data.precurvature[closes])
    # curvature at each interval's left end, seen from inside the interval
    omega_left = jax.vmap(lambda m, t, p, k: curvature_from_moment(robot, m, t, p, k))(
        moment[:-1], theta[:-1], data.present, data.precurvature)
    density = jax.vmap(lambda w, t, u, p, k: _elastic_density(robot, w, t, u, p, k))
    left = (density(omega_left, theta[:-1], torsion[:-1], data.present, data.precurvature)
            - jnp.sum(data.force_rate * positions[:-1], axis=1))
    right = (density(omega[1:], theta[1:], torsion[1:], data.present, data.precurvature)
             - jnp.sum(data.force_rate * positions[1:], axis=1))

    num_segments = num_breakpoints(robot, loads) - 1
    counts = jnp.zeros(num_segments, jnp.int32).at[data.segment].add(1)
    first = jnp.cumsum(counts) - counts
    local = jnp.arange(num_intervals) - first[data.segment]
    weight_left, weight_right = _composite_weights(local, counts[data.segment])
    integral = jnp.sum(data.size * (weight_left * left + weight_right * right))

    point_positions = interpolate(loads.point_force_positions, s, positions)
    work = jnp.dot(loads.tip_force, positions[-1]) + jnp.sum(loads.point_forces * point_positions)
    behind = (behind_base_bending_energy(robot, joints)
              + _transmission_energy(robot, joints, theta[0]))
    return integral + behind - work


# traced use inside other solves (e.g. `ctr.equilibria`): no eager checks
potential_energy_traced = _potential_energy
