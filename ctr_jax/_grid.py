"""Labelled sweeps over joint and load grids, returned as an `xarray.Dataset`."""

from __future__ import annotations

import re
from collections.abc import Mapping

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from ._joints import Joints
from ._loads import Loads
from ._robot import Robot
from ._sweep import sweep

_AXIS = re.compile(r"^(translation|rotation|rotation_deg|tip_force|tip_moment)\[(\d+)\]$")
_UNITS = {"translation": "m", "rotation": "rad", "rotation_deg": "deg", "tip_force": "N", "tip_moment": "N m"}


def parse_axis(name: str) -> tuple[str, int]:
    """'rotation_deg[1]' -> ('rotation_deg', 1); raises ValueError naming the rule."""
    match = _AXIS.match(name)
    if match is None:
        raise ValueError(f"grid axis {name!r}: expected FIELD[INDEX] with FIELD one of "
                         f"{', '.join(_UNITS)} (e.g. 'rotation_deg[1]')")
    return match.group(1), int(match.group(2))


def sweep_grid(
    robot: Robot,
    axes: Mapping[str, np.ndarray],
    *,
    joints: Joints | None = None,
    loads: Loads | None = None,
    **sweep_options,
):
    """Sweep a full grid of joint and tip-load values and return a labelled `xarray.Dataset`.

    **Arguments:**
    - `axes`: ordered mapping from axis name to 1-D values, e.g.
      `{"rotation_deg[1]": np.linspace(-180, 180, 73), "tip_force[1]": [0.0, 1.0]}`. Names:
      `translation[i]` (m), `rotation[i]` (rad), `rotation_deg[i]` (deg), `tip_force[k]` (N),
      `tip_moment[k]` (N m), with i a tube index (outermost 0) and k a world axis (0, 1, 2).
    - `joints`, `loads`: the values of everything not swept (defaults: zero joints, no loads).
    - `sweep_options`: passed to `ctr.sweep` (solver, chunk_size, progress, devices,
      continuation_axis, ...).

    **Returns:** `Sweep.to_xarray` of the sweep: a Dataset with one dimension per axis (coordinates:
    the swept values) and the library's variables (`ctr_jax._dataset`), among them `tip_position`
    (..., xyz) m, `tip_rotation` (..., row, col), `tube_twist` (..., tube) rad, `base_force` and
    `base_moment` (..., xyz) (the wrench on the actuation unit), `converged`, `stable`, `margin`
    (the stability verdict), `start` (a `ctr.Start` code: 0 cold, 1 neighbour, 2 load ramping,
    3 zero guess, 4 stabilised), `valid`, `num_newton_steps`. It saves with
    `.to_netcdf(path)` or `.to_zarr(path)`.
    """

    loads = Loads() if loads is None else loads
    dims, coords, fields = grid_fields(robot, axes, joints, loads)
    grid_joints = Joints(jnp.asarray(fields["translation"]), jnp.asarray(fields["rotation"]))
    grid_loads = eqx.tree_at(lambda x: (x.tip_force, x.tip_moment), loads,
                             (jnp.asarray(fields["tip_force"]), jnp.asarray(fields["tip_moment"])))
    result = sweep(robot, grid_joints, grid_loads, **sweep_options)
    return result.to_xarray(dims, coords)


def grid_fields(robot: Robot, axes: Mapping[str, np.ndarray], joints: Joints | None, loads: Loads):
    """The outer product of `axes` (see `sweep_grid`): dimension names ('rotation_deg[1]' ->
    'rotation_deg_1'), their coordinates, and the full `translation`, `rotation` (..., N) and
    `tip_force`, `tip_moment` (..., 3) numpy arrays of the grid (SI units, rad)."""
    n = robot.num_tubes
    joints = Joints(jnp.zeros(n), jnp.zeros(n)) if joints is None else joints
    if not axes:
        raise ValueError("sweep_grid: axes: give at least one axis")
    names = list(axes)
    values = [np.asarray(axes[name], dtype=float).reshape(-1) for name in names]
    shape = tuple(v.size for v in values)
    fields = {
        "translation": np.broadcast_to(np.asarray(joints.translation), shape + (n,)).copy(),
        "rotation": np.broadcast_to(np.asarray(joints.rotation), shape + (n,)).copy(),
        "tip_force": np.broadcast_to(np.asarray(loads.tip_force), shape + (3,)).copy(),
        "tip_moment": np.broadcast_to(np.asarray(loads.tip_moment), shape + (3,)).copy(),
    }
    for axis, (name, axis_values) in enumerate(zip(names, values)):
        field, index = parse_axis(name)
        target = "rotation" if field == "rotation_deg" else field
        size = fields[target].shape[-1]
        if index >= size:
            raise ValueError(f"grid axis {name!r}: index {index} out of range (0..{size - 1})")
        grid_values = np.deg2rad(axis_values) if field == "rotation_deg" else axis_values
        expand = [1] * len(shape)
        expand[axis] = axis_values.size
        fields[target][..., index] = np.broadcast_to(grid_values.reshape(expand), shape)
    dims = [re.sub(r"\[(\d+)\]$", r"_\1", name) for name in names]
    coords = {dim: (dim, v, {"units": _UNITS[parse_axis(name)[0]]}) for dim, name, v in zip(dims, names, values)}
    return dims, coords, fields

