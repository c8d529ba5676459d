"""The library's one dataset layout (xarray): an `Equilibrium`, a `Sweep` and `ctr.sweep_grid` all
become a Dataset with the same variable names, dimensions and units, which saves to netCDF or zarr.

Dimensions: the batch dimensions first (named by the caller, e.g. a grid's axes, else `batch_0`,
`batch_1`, ...), then `sample` (points along the backbone), `xyz`, `row`/`col` (rotation matrices,
columns in world), `tube` (outermost first), `unknown` (shooting unknowns). Units are attributes.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # annotations only: `Equilibrium.to_xarray` imports this module; xarray on first use
    import xarray as xr

    from ._equilibrium import Equilibrium

# field: (dimensions after the batch ones, attributes)
_FIELDS = {
    "arc_length": (("sample",), {"units": "m"}),
    "positions": (("sample", "xyz"), {"units": "m", "frame": "world"}),
    "rotations": (("sample", "row", "col"), {"description": "Bishop frame, columns in world"}),
    "tube_angles": (("sample", "tube"), {"units": "rad", "description": "material angle relative to the Bishop frame"}),
    "bending_curvature": (("sample", "bishop_xy"), {"units": "1/m", "frame": "Bishop"}),
    "tube_torsion": (("sample", "tube"), {"units": "1/m"}),
    "tube_present": (("sample", "tube"), {}),
    "internal_moment": (("sample", "xyz"), {"units": "N m", "frame": "world"}),
    "internal_force": (("sample", "xyz"), {"units": "N", "frame": "world"}),
    "base_force": (("xyz",), {"units": "N", "description": "wrench the robot applies to the actuation unit"}),
    "base_moment": (("xyz",), {"units": "N m", "description": "wrench the robot applies to the actuation unit"}),
    "tip_position": (("xyz",), {"units": "m", "frame": "world"}),
    "tip_rotation": (("row", "col"), {"description": "innermost tube's material frame at the tip, columns in world"}),
    "tube_twist": (("tube",), {"units": "rad"}),
    "shooting_unknowns": (("unknown",), {"units": "N m"}),
    "boundary_residual": (("unknown",), {"units": "N m"}),
    "converged": ((), {}),
    "num_newton_steps": ((), {}),
    "stable": ((), {"description": "converged and stable (conjugate-point test); False where not established"}),
    "margin": ((), {"description": "conjugate-point margin (> 0: stable)"}),
    "stabilised": ((), {"description": "reached by the energy descent from an unstable root"}),
}
START_DESCRIPTION = ("how the element was found (ctr.Start): 0 default guess, 1 neighbour, 2 load ramping, "
                     "3 zero guess, 4 stabilised (energy descent from an unstable root)")


def equilibrium_variables(eq: Equilibrium, batch_dims: list[str]) -> dict:
    """The Dataset variables of a (batched) `Equilibrium` whose batch dimensions are `batch_dims`."""
    data = {}
    for name, (event, attrs) in _FIELDS.items():
        value = np.asarray(getattr(eq, name))
        data[name] = (list(batch_dims) + list(event), value, attrs)
    return data


def equilibrium_dataset(eq: Equilibrium, batch_dims=None, coords=None, attrs=None) -> xr.Dataset:
    """An `xarray.Dataset` of `eq` (see the module docstring); `batch_dims` default `batch_k`."""
    import xarray as xr

    batch_ndim = np.ndim(eq.converged)
    dims = [f"batch_{k}" for k in range(batch_ndim)] if batch_dims is None else list(batch_dims)
    if len(dims) != batch_ndim:
        raise ValueError(f"to_xarray: expected {batch_ndim} batch dimension names, got {dims}")
    num_tubes = np.shape(eq.tube_twist)[-1]
    all_coords = {"xyz": ("xyz", ["x", "y", "z"]), "tube": ("tube", np.arange(num_tubes)),
                  "bishop_xy": ("bishop_xy", ["x", "y"])}
    all_coords.update(coords or {})
    return xr.Dataset(equilibrium_variables(eq, dims), coords=all_coords,
                      attrs={"library": "ctr_jax", **(attrs or {})})
