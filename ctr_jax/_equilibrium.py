"""The result of a solve: the equilibrium conformation sampled along the backbone."""

from __future__ import annotations

from typing import TYPE_CHECKING

import equinox as eqx
import optimistix as optx
from jaxtyping import Array, Bool, Float, Int

from ._dataset import equilibrium_dataset

if TYPE_CHECKING:  # xarray is imported on first use
    import xarray as xr


class Equilibrium(eqx.Module):
    """An equilibrium conformation, world frame, SI units.

    Samples are taken at s = 0 and at the end of every integration step (P = num_steps + 1
    points; with `samples="tip"` only the tip, P = 1). All arrays gain leading batch dimensions
    under `jax.vmap`.

    **Fields:**
    - `arc_length` (P,) m. `positions` (P, 3) m. `rotations` (P, 3, 3): the backbone's Bishop
      (rotation-minimising) frame, columns in world; column 3 is the tangent.
    - `tube_angles` (P, N) rad: each tube's material angle about the tangent relative to the Bishop
      frame (its material frame is `rotations @ Rz(tube_angles)`); frozen beyond the tube's end.
    - `bending_curvature` (P, 2) 1/m: the backbone's curvature (omega_x, omega_y) in the Bishop
      frame (R' = R hat(omega), omega_z = 0).
    - `tube_torsion` (P, N) 1/m: u_iz, 0 where the tube is absent. `tube_present` (P, N) bool.
    - `internal_moment`, `internal_force` (P, 3) N m and N: what the distal part of the robot
      exerts on the proximal part across the cross-section at s (world). At s = 0 they are the
      wrench the robot applies to the actuation unit.
    - `base_force`, `base_moment` (3,) N and N m: the internal wrench at s = 0, i.e. what the robot
      applies to the actuation unit (available with either `samples` setting).
    - `tip_position` (3,) m. `tip_rotation` (3, 3): material frame of the innermost tube at the
      tip, columns in world. `tube_twist` (N,) rad: material angle of tube i at its distal end minus
      its base rotation alpha_i (transmission part included).
    - `shooting_unknowns` (N + 2,) N m: bending moment (x, y) and the N torsional moments at s = 0.
      `boundary_residual` (N + 2,) N m at the converged unknowns.
    - `converged` bool, `result` optimistix result code, `num_newton_steps` int.
    - `stable` bool: converged and a strict local minimum of the potential energy by the
      conjugate-point test (`ctr.stability`); False whenever that could not be established (not
      converged, check switched off with `ShootingSolver(stability="off")`).
    - `margin` (dimensionless): the conjugate-point margin, min over s of det J(s) (positive:
      stable; NaN where the check is off). See `ctr.stability`.
    - `stabilised` bool: the root found first was unstable (or not found) and this stable equilibrium
      replaced it (`ShootingSolver(stability="ensure")`, the default: see `ShootingSolver.stability`).
    """

    arc_length: Float[Array, " P"]
    positions: Float[Array, "P 3"]
    rotations: Float[Array, "P 3 3"]
    tube_angles: Float[Array, "P N"]
    bending_curvature: Float[Array, "P 2"]
    tube_torsion: Float[Array, "P N"]
    tube_present: Bool[Array, "P N"]
    internal_moment: Float[Array, "P 3"]
    internal_force: Float[Array, "P 3"]
    base_force: Float[Array, "3"]
    base_moment: Float[Array, "3"]
    tip_position: Float[Array, "3"]
    tip_rotation: Float[Array, "3 3"]
    tube_twist: Float[Array, " N"]
    shooting_unknowns: Float[Array, " N+2"]
    boundary_residual: Float[Array, " N+2"]
    converged: Bool[Array, ""]
    result: optx.RESULTS
    num_newton_steps: Int[Array, ""]
    stable: Bool[Array, ""]
    margin: Float[Array, ""]
    stabilised: Bool[Array, ""]

    def to_xarray(self, batch_dims=None) -> xr.Dataset:
        """This equilibrium as an `xarray.Dataset` in the library's one layout (units as attributes;
        `.to_netcdf(path)` saves it). `batch_dims`: names of the leading batch dimensions, if any
        (default `batch_0`, ...)."""
        return equilibrium_dataset(self, batch_dims)
