"""Grid sweeps too large for one process's memory: solved block by block, each block written to its
own netCDF file, the files opened again as one `xarray.Dataset` (`open_sweep`).

A block is a tile of the grid: single indices along the leading axes, a run of indices along one
axis, the whole of the axes after it. In a job of several processes (`jax.distributed`) every process
takes part in solving every block (the sweep shards each chunk over all devices) and block k is
written by process k mod P, so no process ever holds more than one block's inputs and results.
"""

from __future__ import annotations

import math
import os
import pathlib
from collections.abc import Mapping
from typing import TYPE_CHECKING

import jax
import numpy as np

from ._batching import progress_bar

if TYPE_CHECKING:  # xarray is imported on first use
    import xarray as xr


_PATTERN = "block-*.nc"
_DEFAULT_BLOCK_SIZE = 1 << 18  # elements: ~100 MB of tip-sampled results per block in float64
_BLOCK_ATTRS = ("block_index", "block_count", "block_start", "written_by_process", "seconds")


def _block_file(folder: pathlib.Path, index: int) -> pathlib.Path:
    return folder / f"block-{index:07d}.nc"


def grid_blocks(shape: tuple[int, ...], block_size: int, keep_whole: int | None = None) -> list[list[tuple[int, int]]]:
    """The tiles of a grid of `shape`, each a list of (start, stop) per axis, in C order, of at most
    `block_size` elements where one index of every leading axis allows. `keep_whole`: an axis no tile
    may split (a continuation axis: its lines must stay whole); ValueError if one would have to."""
    if block_size < 1:
        raise ValueError(f"block_size: expected a positive number of elements, got {block_size}")
    # the first axis a such that one index of each axis before it and all of the axes after it fit
    split = next(a for a in range(len(shape)) if math.prod(shape[a + 1:]) <= block_size)
    run = max(1, block_size // math.prod(shape[split + 1:]))
    if keep_whole is not None and keep_whole <= split and not (keep_whole == split and run >= shape[split]):
        raise ValueError(f"continuation_axis: a block of block_size={block_size} elements would cut the lines along "
                         f"axis {keep_whole}; put that axis last in `axes` or raise block_size (a block must hold "
                         f"{math.prod(shape[keep_whole:])} elements)")
    ranges = [[(i, i + 1) for i in range(n)] for n in shape[:split]]
    ranges.append([(j, min(j + run, shape[split])) for j in range(0, shape[split], run)])
    ranges += [[(0, n)] for n in shape[split + 1:]]
    tiles = [[]]
    for options in ranges:
        tiles = [tile + [r] for tile in tiles for r in options]
    return tiles


def sweep_grid_to_files(axes: Mapping[str, np.ndarray], folder, *, block_size, progress, continuation_axis,
                        solve_grid) -> pathlib.Path:
    """`ctr.sweep_grid(..., output=folder)`: see there. `solve_grid(sub_axes)` sweeps the grid of
    `sub_axes` (one block's values of every axis, without a progress bar) and returns its Dataset."""
    folder = pathlib.Path(folder)
    names = list(axes)
    values = [np.asarray(axes[name]).reshape(-1) for name in names]
    shape = tuple(v.size for v in values)
    tiles = grid_blocks(shape, _DEFAULT_BLOCK_SIZE if block_size is None else int(block_size), continuation_axis)
    process, num_processes = jax.process_index(), jax.process_count()
    if folder.exists() and any(folder.glob(_PATTERN)):
        raise FileExistsError(f"output: {folder} already holds block files ({_PATTERN}) of another sweep; remove them "
                              "or choose another folder")
    _barrier("ctr_jax sweep_grid: output checked")  # no process writes before every process has looked
    if process == 0:
        folder.mkdir(parents=True, exist_ok=True)
    _barrier("ctr_jax sweep_grid: output created")

    bar, task = progress_bar(progress and process == 0, math.prod(shape))
    with bar:
        for index, tile in enumerate(tiles):
            sub_axes = {name: v[start:stop] for name, v, (start, stop) in zip(names, values, tile)}
            data = solve_grid(sub_axes)  # every process: the block's solve is collective
            if index % num_processes == process:
                data.attrs.update(block_index=index, block_count=len(tiles), block_start=[start for start, _ in tile],
                                  grid_shape=list(shape), written_by_process=process)
                target = _block_file(folder, index)
                partial = target.with_suffix(".nc.partial")
                data.to_netcdf(partial)
                os.replace(partial, target)  # a reader never sees half a block
            bar.advance(task, math.prod(stop - start for start, stop in tile))
    _barrier("ctr_jax sweep_grid: blocks written")  # return when every block is on disk
    return folder


def _barrier(name: str) -> None:
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)


def open_sweep(folder) -> xr.Dataset:
    """The blocks that `ctr.sweep_grid(..., output=folder)` wrote, opened as one `xarray.Dataset` in the
    library's layout (the grid's dimensions and coordinates, as `sweep_grid` returns it). With dask
    installed the variables stay on disk until used (`xarray.open_mfdataset`); without it they are read
    into memory. Raises FileNotFoundError naming the missing blocks if the sweep did not finish."""
    import xarray as xr

    folder = pathlib.Path(folder)
    paths = sorted(folder.glob(_PATTERN))
    if not paths:
        raise FileNotFoundError(f"open_sweep: no block files ({_PATTERN}) in {folder}")
    heads = {}
    for path in paths:
        with xr.open_dataset(path) as head:
            heads[path] = (int(head.attrs["block_index"]), int(head.attrs["block_count"]),
                           tuple(np.atleast_1d(head.attrs["block_start"]).tolist()),
                           tuple(np.atleast_1d(head.attrs["grid_shape"]).tolist()), list(head["converged"].dims))
    counts = {count for _, count, _, _, _ in heads.values()}
    shapes = {shape for _, _, _, shape, _ in heads.values()}
    if len(counts) != 1 or len(shapes) != 1:
        raise ValueError(f"open_sweep: the block files in {folder} come from different sweeps")
    (count,), (shape,) = counts, shapes
    missing = sorted(set(range(count)) - {index for index, _, _, _, _ in heads.values()})
    if missing:
        raise FileNotFoundError(f"open_sweep: {folder} lacks {len(missing)} of {count} blocks (e.g. "
                                f"{_block_file(folder, missing[0]).name}): the sweep did not finish")
    dims = next(iter(heads.values()))[4]
    starts = [sorted({start[axis] for _, _, start, _, _ in heads.values()}) for axis in range(len(shape))]
    split = [axis for axis in range(len(shape)) if len(starts[axis]) > 1]
    by_start = {start: path for path, (_, _, start, _, _) in heads.items()}

    def nested(axis, prefix):  # the tiles as nested lists over the split axes, in grid order
        if axis == len(shape):
            return str(by_start[tuple(prefix)])
        if axis not in split:
            return nested(axis + 1, prefix + [starts[axis][0]])
        return [nested(axis + 1, prefix + [start]) for start in starts[axis]]

    tree = nested(0, [])
    concat = [dims[axis] for axis in split]
    try:
        import dask  # noqa: F401
    except ImportError:
        data = (xr.combine_nested(_map_nested(tree, lambda path: _load(xr, path)), concat_dim=concat,
                                  combine_attrs="drop_conflicts") if concat else _load(xr, tree))
    else:
        data = (xr.open_mfdataset(tree, combine="nested", concat_dim=concat, combine_attrs="drop_conflicts")
                if concat else xr.open_dataset(tree, chunks={}))
    for name in _BLOCK_ATTRS:  # what described one block, not the grid
        data.attrs.pop(name, None)
    return data


def _load(xr, path: str):
    with xr.open_dataset(path) as data:
        return data.load()


def _map_nested(tree, fn):
    return [_map_nested(t, fn) for t in tree] if isinstance(tree, list) else fn(tree)
