"""Joint values: base translation and rotation of every tube."""

from __future__ import annotations

import math
import warnings

import equinox as eqx
import numpy as np
from jaxtyping import Array, Float

from ._validation import as_float_array, from_host, is_concrete, namespace, on_host, require, require_finite

# |alpha| beyond this many radians (two full turns) is more likely degrees passed as radians than a
# tube turned twice at its base
ROTATION_WARNING_LIMIT = 4 * math.pi


class UnitWarning(UserWarning):
    """An input whose size suggests a unit mistake (degrees as radians, GPa as Pa, mm as m, ...).

    Filter it like any warning, e.g. `warnings.simplefilter("ignore", ctr.UnitWarning)`.
    """


class Joints(eqx.Module):
    """Actuator inputs, one entry per tube, outermost first.

    - `translation`: beta_i <= 0 (m), the arc length of tube i's proximal end. Tube i occupies
      s in [beta_i, beta_i + L_i]; the part at s < 0 is held straight inside the actuation unit.
      Nesting: beta_outer >= beta_inner and every inner tube's distal end at or beyond its outer
      tube's (checked against the robot in `ctr.solve`).
    - `rotation`: alpha_i (rad), the rotation of tube i's material frame about the base z axis at its
      proximal end: the frame there is Rz(alpha_i).

    Arrays may carry leading batch dimensions, `(..., N)`; `jax.vmap` over them to batch solves.
    **Broadcasting:** the batch dimensions of the two fields are broadcast against each other with
    NumPy's rules (the last, per-tube dimension must be N in both), so
    `Joints(translation=(N,), rotation=(M, N))` gives both fields the shape (M, N) (one translation
    for every rotation); shapes that do not broadcast raise a `ValueError` naming both.

    Rotations are in radians: concrete values with |alpha| > 4 pi (more than two turns) raise a
    `ctr.UnitWarning`, as they are usually degrees passed as radians (`jnp.deg2rad` converts).
    """

    translation: Float[Array, "*batch N"]
    rotation: Float[Array, "*batch N"]

    def __init__(self, translation, rotation):
        translation = as_float_array(translation, "Joints.translation")
        rotation = as_float_array(rotation, "Joints.rotation")
        if translation.ndim < 1:
            raise ValueError("Joints.translation: expected shape (..., N), got a scalar")
        if rotation.ndim < 1:
            raise ValueError("Joints.rotation: expected shape (..., N), got a scalar")
        if translation.shape != rotation.shape:
            try:
                if translation.shape[-1] != rotation.shape[-1]:  # one entry per tube in both: never broadcast
                    raise ValueError
                shape = np.broadcast_shapes(translation.shape, rotation.shape)
            except ValueError:
                raise ValueError(
                    f"Joints.rotation: shape {rotation.shape} does not broadcast against "
                    f"Joints.translation shape {translation.shape} (both are (..., N), N = number of "
                    "tubes; batch dimensions broadcast with NumPy's rules)"
                ) from None
            xp = namespace(translation, rotation)
            translation = from_host(xp.broadcast_to(on_host(translation), shape))
            rotation = from_host(xp.broadcast_to(on_host(rotation), shape))
        self.translation = translation
        self.rotation = rotation

    def __check_init__(self):
        if self.translation.ndim < 1:
            raise ValueError("Joints.translation: expected shape (..., N), got a scalar")
        if self.translation.shape != self.rotation.shape:
            raise ValueError(
                f"Joints.rotation: shape {self.rotation.shape} differs from Joints.translation "
                f"shape {self.translation.shape}"
            )
        require_finite(self.translation, "Joints.translation")
        require_finite(self.rotation, "Joints.rotation")
        require(on_host(self.translation) <= 0, "Joints.translation",
                "every beta_i must be <= 0 (a tube's base cannot pass the front of the actuation "
                "unit at s = 0)", self.translation)
        _warn_large_rotation(self.rotation)

    @property
    def num_tubes(self) -> int:
        return self.translation.shape[-1]


def _warn_large_rotation(rotation) -> None:
    """`UnitWarning` for concrete rotations beyond `ROTATION_WARNING_LIMIT` (never in traced code)."""
    if not is_concrete(rotation) or rotation.size == 0:
        return
    largest = float(np.max(np.abs(np.asarray(rotation))))
    if largest > ROTATION_WARNING_LIMIT:
        warnings.warn(
            f"Joints.rotation: |alpha| up to {largest:.4g} rad ({largest / (2 * math.pi):.3g} turns); "
            "rotations are in radians: were degrees passed (use jnp.deg2rad)?",
            UnitWarning, stacklevel=4)
