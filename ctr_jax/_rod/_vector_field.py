"""The Kirchhoff-rod equations of a concentric-tube robot along its arc length s.

Frames: the backbone carries a Bishop (rotation-minimising) frame R(s), with R(0) = I = the world
frame at the base, so R' = R hat(omega) with omega = (omega_x, omega_y, 0). Tube i's material frame is
R Rz(theta_i): theta_i is its angle about the tangent relative to the Bishop frame, and
theta_i' = u_iz, the tube's torsion.

Moment balance over the present tubes (world moment m, Bishop components m_b = R^T m):
    (m_b)_xy = sum_i EI_i (omega - Rz(theta_i) u*_i)   =>   omega from m_b and the precurvatures,
torsion of each tube from its own balance about its tangent (frictionless: no torque between tubes):
    (m_iz)' = EI_i (u_ix u*_iy - u_iy u*_ix) - [outermost tube] l . tangent,   u_iz = m_iz / GJ_i,
and the whole cross-section: p' = R e3, m' = -p' x n - l, with the internal force n(s) known in
closed form from the loads (they are given in the world frame).
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from .._rotation import quaternion_derivative_bishop, tangent_and_inverse_rotation


class RodState(eqx.Module):
    """The integrated state at one arc length.

    - `quaternion` (4,): the Bishop frame R as (w, x, y, z), not necessarily of unit norm.
    - `position` (3,) m, world. `moment` (3,) N m: internal moment m, world (the moment the distal
      part exerts on the proximal part).
    - `tube_angles` (N,) rad: theta_i. `tube_phasors` (N, 2): (cos theta_i, sin theta_i), integrated
      alongside theta_i so that the vector field needs no trigonometric functions (on the CPU they
      cost three quarters of an evaluation); their norm drifts from 1 only by the integration error.
    - `torsional_moments` (N,) N m: m_iz = GJ_i u_iz.
    """

    quaternion: Float[Array, "4"]
    position: Float[Array, "3"]
    moment: Float[Array, "3"]
    tube_angles: Float[Array, " N"]
    tube_phasors: Float[Array, "N 2"]
    torsional_moments: Float[Array, " N"]

    def flat(self) -> Float[Array, " 10+4N"]:
        """The state as one vector (quaternion, position, moment, angles, phasors, torsional moments)."""
        return jnp.concatenate([self.quaternion, self.position, self.moment, self.tube_angles,
                                self.tube_phasors.reshape(-1), self.torsional_moments])

    @classmethod
    def from_flat(cls, flat: Float[Array, " 10+4N"]) -> RodState:
        """The inverse of `flat`."""
        n = (flat.shape[0] - 10) // 4
        return cls(quaternion=flat[:4], position=flat[4:7], moment=flat[7:10], tube_angles=flat[10:10 + n],
                   tube_phasors=flat[10 + n:10 + 3 * n].reshape(n, 2), torsional_moments=flat[10 + 3 * n:])


class RodConstants(eqx.Module):
    """What the vector field needs besides the per-step grid data."""

    bending_stiffness: Float[Array, " N"]
    torsional_stiffness: Float[Array, " N"]
    distributed_moment: Float[Array, "3"]


def _sum_last(x):
    """Sum over the last axis (tubes or vector components) as explicit additions: XLA fuses them with
    the surrounding elementwise operations, where a reduction would end the fused kernel (on the CPU
    the vector field is bound by the number of kernels, not by arithmetic)."""
    total = x[..., 0]
    for i in range(1, x.shape[-1]):
        total = total + x[..., i]
    return total


def bending_curvature(moment_bishop_xy, tube_phasors, precurvature, present_stiffness):
    """Backbone curvature (omega_x, omega_y) (1/m) and the precurvatures in the Bishop frame.

    `tube_phasors` (N, 2) are (cos theta_i, sin theta_i); `present_stiffness` (N,) is EI_i for
    present tubes and 0 for absent ones.
    """
    c, s = tube_phasors[:, 0], tube_phasors[:, 1]
    kx, ky = precurvature[:, 0], precurvature[:, 1]
    bishop_kx = c * kx - s * ky
    bishop_ky = s * kx + c * ky
    total = _sum_last(present_stiffness)
    omega_x = (moment_bishop_xy[..., 0] + _sum_last(present_stiffness * bishop_kx)) / total
    omega_y = (moment_bishop_xy[..., 1] + _sum_last(present_stiffness * bishop_ky)) / total
    return omega_x, omega_y, bishop_kx, bishop_ky


def rod_vector_field(s, y: RodState, args) -> RodState:
    """d(state)/ds for the step described by `args = (RodConstants, one row of StepGrid)`."""
    constants, step = args
    tangent, moment_bishop = tangent_and_inverse_rotation(y.quaternion, y.moment)
    present = step.present
    stiffness = constants.bending_stiffness * present
    omega_x, omega_y, bishop_kx, bishop_ky = bending_curvature(
        moment_bishop[:2], y.tube_phasors, step.precurvature, stiffness
    )
    force = step.internal_force(s)
    axial_distributed_moment = _sum_last(tangent * constants.distributed_moment)
    # (u_i x u*_i)_z = (omega x Rz(theta_i) u*_i)_z, since rotations about z keep z-components
    torque_rate = (stiffness * (omega_x * bishop_ky - omega_y * bishop_kx)
                   - step.outermost * axial_distributed_moment)
    torsion = present * y.torsional_moments / constants.torsional_stiffness
    phasor_rate = torsion[:, None] * jnp.stack([-y.tube_phasors[:, 1], y.tube_phasors[:, 0]], axis=1)
    return RodState(
        quaternion=quaternion_derivative_bishop(y.quaternion, omega_x, omega_y),
        position=tangent,
        moment=-jnp.cross(tangent, force) - constants.distributed_moment,
        tube_angles=torsion,
        tube_phasors=phasor_rate,
        torsional_moments=torque_rate,
    )
