"""SO(3): unit quaternions (w, x, y, z), rotations about z, hat / exp, the nearest rotation to a matrix."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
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


def hat(w: Float[Array, "3"]) -> Float[Array, "3 3"]:
    """The skew matrix of w: hat(w) v = w x v."""
    zero = jnp.zeros_like(w[0])
    return jnp.stack([jnp.stack([zero, -w[2], w[1]]), jnp.stack([w[2], zero, -w[0]]),
                      jnp.stack([-w[1], w[0], zero])])


def rotation_from_vector(w: Float[Array, "3"]) -> Float[Array, "3 3"]:
    """exp(hat(w)) (Rodrigues): the rotation by |w| rad about w / |w|, smooth (and differentiable) at 0."""
    theta2 = jnp.sum(w * w)
    small = theta2 < 1e-12
    safe = jnp.where(small, 1.0, theta2)
    theta = jnp.sqrt(safe)
    a = jnp.where(small, 1.0 - theta2 / 6.0, jnp.sin(theta) / theta)
    b = jnp.where(small, 0.5 - theta2 / 24.0, (1.0 - jnp.cos(theta)) / safe)
    k = hat(w)
    return jnp.eye(3, dtype=w.dtype) + a * k + b * (k @ k)


def quaternion_matrices_numpy(q: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of quaternions (..., 4) ordered (w, x, y, z), normalised here (NumPy:
    for data at the edges, e.g. tracker recordings; `quaternion_to_matrix` is the traced one)."""
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def nearest_rotation(m: np.ndarray) -> np.ndarray:
    """The rotations (..., 3, 3) nearest to matrices m (..., 3, 3) in the Frobenius norm (NumPy, the
    polar factor by SVD); the chordal mean of rotations R_k is `nearest_rotation(sum_k R_k)`."""
    u, _, vt = np.linalg.svd(m)
    sign = np.sign(np.linalg.det(u @ vt))
    return u @ (np.concatenate([np.ones(sign.shape + (2,)), sign[..., None]], -1)[..., None] * vt)
