"""Labelled sweeps over joint and load grids, returned as an `xarray.Dataset`."""

from __future__ import annotations

import inspect
import re
from collections.abc import Mapping
from typing import TYPE_CHECKING

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from .._joints import Joints
from .._loads import Loads
from .._robot import Robot
from ._grid_files import sweep_grid_to_files
from ._sweep import NoValidElementError, blank_sweep, sweep

if TYPE_CHECKING:  # xarray is imported on first use
    import xarray as xr


_AXIS = re.compile(r"^\s*(translation|rotation|rotation_deg|tip_force|tip_moment)\s*\[\s*([\w-]+)\s*\]\s*$")
# `sweep`'s defaults (solver, samples, ...), for the blank result of a block without valid points
_SWEEP_DEFAULTS = {name: p.default for name, p in inspect.signature(sweep).parameters.items()
                   if p.default is not inspect.Parameter.empty}
_UNITS = {"translation": "m", "rotation": "rad", "rotation_deg": "deg", "tip_force": "N", "tip_moment": "N m"}
_MEANING = {"translation": "base translation", "rotation": "base rotation", "rotation_deg": "base rotation",
            "tip_force": "tip force", "tip_moment": "tip moment"}
_COMPONENTS = ("x", "y", "z")


class GridAxis(eqx.Module):
    """One swept variable of a grid, resolved against a robot: `field` (translation, rotation,
    rotation_deg, tip_force, tip_moment), `index` (a tube, outermost 0, or a world axis 0-2), the
    dimension name `dim` (`rotation_deg_1`, `tip_force_y`), its `units` and `long_name`."""

    field: str = eqx.field(static=True)
    index: int = eqx.field(static=True)
    dim: str = eqx.field(static=True)
    units: str = eqx.field(static=True)
    long_name: str = eqx.field(static=True)



class AxisSweptTwiceError(ValueError):
    """`sweep_grid` axes that set the same joint or load component twice (e.g. a rotation in rad and in deg)."""

def parse_axis(name: str, tube_names=None) -> GridAxis:
    """`'rotation_deg[1]'`, `'rotation_deg[inner]'` (a tube name), `'tip_force[y]'` or `'tip_force[1]'`
    -> a `GridAxis`; raises ValueError naming the rule. `tube_names`: the robot's (outermost first);
    without them only the field is checked and a tube index must be a number."""
    match = _AXIS.match(name)
    if match is None:
        raise ValueError(f"grid axis {name!r}: expected FIELD[INDEX] with FIELD one of "
                         f"{', '.join(_UNITS)} (e.g. 'rotation_deg[1]' or 'tip_force[y]')")
    field, label = match.groups()
    vector = field in ("tip_force", "tip_moment")
    names = list(_COMPONENTS) if vector else list(tube_names or ())
    if label in names:
        index = names.index(label)
    elif label.isdigit():
        index = int(label)
    else:
        index = -1
    size = 3 if vector else (len(names) if tube_names is not None else None)
    if index < 0 or (size is not None and index >= size):
        allowed = f"0..{size - 1}" if size else "a tube index"
        raise ValueError(f"grid axis {name!r}: index {label!r} must be {allowed}"
                         + (f" or one of {', '.join(names)}" if names else ""))
    suffix = _COMPONENTS[index] if vector else str(index)
    owner = (f"{_COMPONENTS[index]} component" if vector else
             f"tube {index}" + (f" ({names[index]})" if tube_names is not None else ""))
    return GridAxis(field, index, f"{field}_{suffix}", _UNITS[field], f"{_MEANING[field]}, {owner}")


def sweep_grid(
    robot: Robot,
    axes: Mapping[str, np.ndarray],
    *,
    joints: Joints | None = None,
    loads: Loads | None = None,
    output=None,
    block_size: int | None = None,
    attrs: Mapping | None = None,
    **sweep_options,
) -> xr.Dataset:
    """Sweep a full grid of joint and tip-load values and return a labelled `xarray.Dataset`.

    **Arguments:**
    - `axes`: ordered mapping from axis name to 1-D values, e.g.
      `{"rotation_deg[1]": np.linspace(-180, 180, 73), "tip_force[y]": [0.0, 1.0]}`. Names:
      `translation[i]` (m), `rotation[i]` (rad), `rotation_deg[i]` (deg) with i a tube index (outermost
      0) or a tube name; `tip_force[k]` (N), `tip_moment[k]` (N m) with k a world axis (0-2 or x, y, z).
    - `joints`, `loads`: the values of everything not swept (defaults: zero joints, no loads).
    - `output`: a folder, for grids too large for memory: the grid is solved in blocks of at most
      `block_size` elements (default 262,144; tiles of single indices along the leading axes and a run
      along one axis, the later axes whole), each block saved as `block-NNNNNNN.nc` in the folder as
      soon as it is solved, and the folder is returned (`ctr.open_sweep(folder)` opens it as the one
      Dataset this function would return). In a job of several processes (`jax.distributed`) every
      process solves every block with the others and block k is written by process k mod P: no process
      holds more than one block; the folder must be on a filesystem they all see. A
      `continuation_axis` must not be cut by the blocks (put it last in `axes`). The folder must not
      hold block files already. Points whose joints break the nesting rules are not solved (`valid`
      False) in blocks as in memory, also where a whole block holds only such points.
    - `attrs`: attributes to add to the Dataset (with `output`: to every block file), e.g. where the
      robot came from.
    - `sweep_options`: passed to `ctr.sweep` (solver, chunk_size, progress, devices,
      continuation_axis, samples, ...).

    **Returns:** (with `output`: the folder, a `pathlib.Path`) `Sweep.to_xarray` of the sweep, in the
    library's one layout (`ctr_jax._dataset`): one
    dimension per axis (named `rotation_deg_1`, `tip_force_y`, ...; coordinates: the swept values with
    `units` and `long_name`), then `sample`, `xyz`, `row`/`col`, `tube` (the robot's tube names). Among
    the variables: `tip_position` (..., xyz) m, `tip_rotation` (..., row, col), `tube_twist` (..., tube)
    rad, `base_force` and `base_moment` (..., xyz) (the wrench on the actuation unit), `converged`,
    `stable`, `margin` (the stability verdict), `start` (a `ctr.Start` code: 0 cold, 1 neighbour, 2 load
    ramping, 3 zero guess, 4 stabilised), `valid`, `num_newton_steps`, and the grid's full joint values
    `translation`, `rotation` (..., tube) m and rad. It saves with `.to_netcdf(path)` or `.to_zarr(path)`.
    """

    loads = Loads() if loads is None else loads
    if output is not None:
        for name in axes:
            if np.size(axes[name]) == 0:
                raise ValueError(f"sweep_grid: axes: {name!r} has no values")
        grid_fields(robot, {name: np.asarray(axes[name]).reshape(-1)[:1] for name in axes}, joints, loads)  # checks
        progress = sweep_options.pop("progress", True)
        return sweep_grid_to_files(
            axes, output, block_size=block_size, progress=progress,
            continuation_axis=sweep_options.get("continuation_axis"),
            solve_grid=lambda sub_axes: _grid_dataset(robot, sub_axes, joints, loads,
                                                      dict(sweep_options, progress=False), attrs,
                                                      blank_if_none_valid=True))
    if block_size is not None:
        raise ValueError("sweep_grid: block_size applies only with output=FOLDER")
    return _grid_dataset(robot, axes, joints, loads, sweep_options, attrs, blank_if_none_valid=False)


def _grid_dataset(robot, axes, joints, loads, sweep_options, attrs, *, blank_if_none_valid: bool):
    """`sweep_grid` in memory. `blank_if_none_valid`: a grid none of whose points passes the checks
    gives a Dataset of points not solved (`valid` False) instead of `sweep`'s error (a block of a
    larger grid)."""
    dims, coords, fields = grid_fields(robot, axes, joints, loads)
    grid_joints = Joints(jnp.asarray(fields["translation"]), jnp.asarray(fields["rotation"]))
    grid_loads = eqx.tree_at(lambda x: (x.tip_force, x.tip_moment), loads,
                             (jnp.asarray(fields["tip_force"]), jnp.asarray(fields["tip_moment"])))
    try:
        result = sweep(robot, grid_joints, grid_loads, **sweep_options)
    except NoValidElementError:
        if not blank_if_none_valid:
            raise
        options = {**_SWEEP_DEFAULTS, **sweep_options}
        result = blank_sweep(robot, grid_joints, grid_loads, options["solver"], options["samples"])
    data = result.to_xarray(dims, {**coords, "tube": ("tube", list(robot.tube_names))})
    data["translation"] = (dims + ["tube"], fields["translation"], {"units": "m", "long_name":
                           "base translation beta_i of each tube"})
    data["rotation"] = (dims + ["tube"], fields["rotation"], {"units": "rad", "long_name":
                        "base rotation alpha_i of each tube"})
    data.attrs.update(attrs or {})
    return data


def grid_fields(robot: Robot, axes: Mapping[str, np.ndarray], joints: Joints | None, loads: Loads):
    """The outer product of `axes` (see `sweep_grid`): dimension names ('rotation_deg[1]' ->
    'rotation_deg_1', 'tip_force[1]' -> 'tip_force_y'), their coordinates, and the full `translation`,
    `rotation` (..., N) and `tip_force`, `tip_moment` (..., 3) numpy arrays of the grid (SI units, rad)."""
    n = robot.num_tubes
    joints = Joints(jnp.zeros(n), jnp.zeros(n)) if joints is None else joints
    if not axes:
        raise ValueError("sweep_grid: axes: give at least one axis")
    grid_axes = [parse_axis(name, robot.tube_names) for name in axes]
    values = [np.asarray(axes[name], dtype=float).reshape(-1) for name in axes]
    targets = [("rotation" if a.field == "rotation_deg" else a.field, a.index) for a in grid_axes]
    for name, target in zip(axes, targets):
        if targets.count(target) > 1:
            raise AxisSweptTwiceError(f"grid axis {name!r}: {target[0]}[{target[1]}] is swept twice")
    shape = tuple(v.size for v in values)
    fields = {
        "translation": np.broadcast_to(np.asarray(joints.translation), shape + (n,)).copy(),
        "rotation": np.broadcast_to(np.asarray(joints.rotation), shape + (n,)).copy(),
        "tip_force": np.broadcast_to(np.asarray(loads.tip_force), shape + (3,)).copy(),
        "tip_moment": np.broadcast_to(np.asarray(loads.tip_moment), shape + (3,)).copy(),
    }
    for axis, (grid_axis, (target, index), axis_values) in enumerate(zip(grid_axes, targets, values)):
        grid_values = np.deg2rad(axis_values) if grid_axis.field == "rotation_deg" else axis_values
        expand = [1] * len(shape)
        expand[axis] = axis_values.size
        fields[target][..., index] = np.broadcast_to(grid_values.reshape(expand), shape)
    dims = [a.dim for a in grid_axes]
    coords = {a.dim: (a.dim, v, {"units": a.units, "long_name": a.long_name}) for a, v in zip(grid_axes, values)}
    return dims, coords, fields
