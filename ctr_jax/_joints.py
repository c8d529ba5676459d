"""Joint values: base translation and rotation of every tube."""

from __future__ import annotations

import equinox as eqx
from jaxtyping import Array, Float

from ._validation import as_float_array, require, require_finite


class Joints(eqx.Module):
    """Actuator inputs, one entry per tube, outermost first.

    - `translation`: beta_i <= 0 (m), the arc length of tube i's proximal end. Tube i occupies
      s in [beta_i, beta_i + L_i]; the part at s < 0 is held straight inside the actuation unit.
      Nesting: beta_outer >= beta_inner and every inner tube's distal end at or beyond its outer
      tube's (checked against the robot in `ctr.solve`).
    - `rotation`: alpha_i (rad), the rotation of tube i's material frame about the base z axis at its
      proximal end: the frame there is Rz(alpha_i).

    Arrays may carry leading batch dimensions, `(..., N)`; `jax.vmap` over them to batch solves.
    """

    translation: Float[Array, "*batch N"]
    rotation: Float[Array, "*batch N"]

    def __init__(self, translation, rotation):
        self.translation = as_float_array(translation, "Joints.translation")
        self.rotation = as_float_array(rotation, "Joints.rotation")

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
        require(self.translation <= 0, "Joints.translation",
                "every beta_i must be <= 0 (a tube's base cannot pass the front of the actuation "
                "unit at s = 0)", self.translation)

    @property
    def num_tubes(self) -> int:
        return self.translation.shape[-1]
