"""External loads, all in the world frame (origin at the base, z along the base tangent)."""

from __future__ import annotations

import equinox as eqx
import numpy as np
from jaxtyping import Array, Float

from ._robot import Robot
from ._validation import as_float_array, from_host, on_host, require, require_finite

STANDARD_GRAVITY = 9.80665  # m/s^2


class Loads(eqx.Module):
    """Loads on the robot, world frame, SI units.

    **Fields:**
    - `tip_force` (3,) N and `tip_moment` (3,) N m at the robot tip. The tip moment's component
      along the tip tangent twists the innermost tube; its transverse part bends the backbone.
    - `point_force_positions` (K,) arc lengths s_k in [0, tip] (m) and `point_forces` (K, 3) N,
      forces applied on the backbone at those points (K may be 0).
    - `distributed_force` (3,) N/m and `distributed_moment` (3,) N m/m, uniform on [0, tip]. The
      distributed moment's axial component (about the local tangent) twists the outermost tube
      present at s.
    - `tube_distributed_force`: (N, 3) N/m or None; row i acts where tube i is exposed,
      s in [0, beta_i + L_i]. `gravity_force` builds it from the tubes' weight.

    A `Loads` may carry leading batch dimensions on every field; `jax.vmap` over them.
    """

    tip_force: Float[Array, "*batch 3"]
    tip_moment: Float[Array, "*batch 3"]
    point_force_positions: Float[Array, "*batch K"]
    point_forces: Float[Array, "*batch K 3"]
    distributed_force: Float[Array, "*batch 3"]
    distributed_moment: Float[Array, "*batch 3"]
    tube_distributed_force: Float[Array, "*batch N 3"] | None

    def __init__(
        self,
        tip_force=None,
        tip_moment=None,
        point_force_positions=None,
        point_forces=None,
        distributed_force=None,
        distributed_moment=None,
        tube_distributed_force=None,
    ):
        def vector(value, name):
            array = as_float_array(np.zeros(3) if value is None else value, f"Loads.{name}")
            if array.shape[-1:] != (3,):
                raise ValueError(f"Loads.{name}: expected shape (..., 3), got {array.shape}")
            return array

        self.tip_force = vector(tip_force, "tip_force")
        self.tip_moment = vector(tip_moment, "tip_moment")
        self.distributed_force = vector(distributed_force, "distributed_force")
        self.distributed_moment = vector(distributed_moment, "distributed_moment")
        if (point_force_positions is None) != (point_forces is None):
            raise ValueError("Loads.point_forces: give both point_force_positions and point_forces")
        if point_forces is None:
            self.point_force_positions = from_host(np.zeros((0,), self.tip_force.dtype))
            self.point_forces = from_host(np.zeros((0, 3), self.tip_force.dtype))
        else:
            self.point_force_positions = as_float_array(point_force_positions,
                                                        "Loads.point_force_positions")
            self.point_forces = as_float_array(point_forces, "Loads.point_forces")
        self.tube_distributed_force = (
            None if tube_distributed_force is None
            else as_float_array(tube_distributed_force, "Loads.tube_distributed_force")
        )

    def __check_init__(self):
        positions, forces = self.point_force_positions, self.point_forces
        if positions.ndim < 1 or forces.shape != positions.shape + (3,):
            raise ValueError(
                f"Loads.point_forces: expected shape (..., K, 3) matching point_force_positions "
                f"(..., K) = {positions.shape}, got {forces.shape}"
            )
        if self.tube_distributed_force is not None and self.tube_distributed_force.shape[-1:] != (3,):
            raise ValueError(
                "Loads.tube_distributed_force: expected shape (..., N, 3), got "
                f"{self.tube_distributed_force.shape}"
            )
        for name in ("tip_force", "tip_moment", "point_force_positions", "point_forces",
                     "distributed_force", "distributed_moment"):
            require_finite(getattr(self, name), f"Loads.{name}")
        if self.tube_distributed_force is not None:
            require_finite(self.tube_distributed_force, "Loads.tube_distributed_force")
        require(on_host(positions) >= 0, "Loads.point_force_positions", "must be >= 0 m (on the exposed "
                "robot)", positions)

    @property
    def num_point_forces(self) -> int:
        return self.point_force_positions.shape[-1]


def with_tip_wrench(loads: Loads, wrench) -> Loads:
    """`loads` with `wrench` added at the tip (world frame): a force (3,) N, or a force and a moment (6,)
    N and N m."""
    moment = loads.tip_moment + (wrench[3:] if wrench.shape[0] == 6 else 0.0)
    return eqx.tree_at(lambda x: (x.tip_force, x.tip_moment), loads, (loads.tip_force + wrench[:3], moment))


def gravity_force(robot: Robot, acceleration=(0.0, 0.0, -STANDARD_GRAVITY)) -> Float[Array, "N 3"]:
    """Weight per unit length of each tube, (N, 3) N/m in the world frame, for
    `Loads(tube_distributed_force=...)`: row i is `linear_density_i * acceleration`.

    `acceleration` (3,) m/s^2 is gravity in the world frame (default: -z, standard gravity); with
    the base pointing horizontally, pass e.g. `(0, -9.80665, 0)`.
    """
    g = as_float_array(acceleration, "gravity_force.acceleration", (3,))
    density = robot.linear_density
    require(density > 0, "Tube.linear_density", "must be > 0 for gravity loads (give density= in "
            "Tube.from_geometry or linear_density= in Tube)", density)
    return density[:, None] * g[None, :]
