"""Rotation helpers: unit quaternions (w, x, y, z) and rotations about the z axis."""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Float


def quaternion_to_matrix(q: Float[Array, "4"]) -> Float[Array, "3 3"]:
    """Rotation matrix of the quaternion `q` = (w, x, y, z), which need not be normalised.

    The homogeneous form divides by |q|^2, so a Runge-Kutta step that changes |q| slightly does not
    change the rotation it represents; the result is orthonormal to rounding for any non-zero `q`.
    """
    w, x, y, z = q[0], q[1], q[2], q[3]
    s = 2.0 / (w * w + x * x + y * y + z * z)
    return jnp.stack(
        [
            jnp.stack([1 - s * (y * y + z * z), s * (x * y - w * z), s * (x * z + w * y)]),
            jnp.stack([s * (x * y + w * z), 1 - s * (x * x + z * z), s * (y * z - w * x)]),
            jnp.stack([s * (x * z - w * y), s * (y * z + w * x), 1 - s * (x * x + y * y)]),
        ]
    )


def quaternion_derivative_bishop(
    q: Float[Array, "4"], omega_x: Float[Array, ""], omega_y: Float[Array, ""]
) -> Float[Array, "4"]:
    """dq/ds = q * (0, omega) / 2 for a body-frame angular rate omega = (omega_x, omega_y, 0)."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    return 0.5 * jnp.stack(
        [
            -x * omega_x - y * omega_y,
            w * omega_x - z * omega_y,
            w * omega_y + z * omega_x,
            x * omega_y - y * omega_x,
        ]
    )


def rotation_z(angle: Float[Array, "*batch"]) -> Float[Array, "*batch 3 3"]:
    """Rotation matrix Rz(angle) about the z axis (right-handed, angle in rad)."""
    c, s = jnp.cos(angle), jnp.sin(angle)
    zero, one = jnp.zeros_like(angle), jnp.ones_like(angle)
    return jnp.stack(
        [jnp.stack([c, -s, zero], -1), jnp.stack([s, c, zero], -1), jnp.stack([zero, zero, one], -1)],
        -2,
    )


def tangent_and_inverse_rotation(q: Float[Array, "4"], v: Float[Array, "3"]):
    """(R e3, R^T v) for the rotation of the quaternion q = (w, x, y, z), without forming R.

    With u = (x, y, z) and s = 2 / |q|^2: R^T v = v + s (u x (u x v) - w u x v) and
    R e3 = e3 + s (w u x e3 + u x (u x e3)). Fewer operations than `quaternion_to_matrix` and a
    product, which matters in the rod's vector field (it is evaluated and differentiated most).
    """
    w, x, y, z = q[0], q[1], q[2], q[3]
    s = 2.0 / (w * w + x * x + y * y + z * z)
    tangent = jnp.stack([s * (w * y + x * z), s * (y * z - w * x), 1.0 - s * (x * x + y * y)])
    u = q[1:]
    u_cross_v = jnp.cross(u, v)
    inverse_rotated = v + s * (jnp.cross(u, u_cross_v) - w * u_cross_v)
    return tangent, inverse_rotated


def skew_vee(m: Array) -> Array:
    """vee of the skew part of m, (m - m^T) / 2 (extra trailing axes allowed): the small rotation
    vector of m = R_new R^T to first order, or of dR R^T for a rotation rate dR."""
    return 0.5 * jnp.stack([m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1]])
