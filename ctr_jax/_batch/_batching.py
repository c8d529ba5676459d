"""The batching layer every batched entry point shares (`ctr.sweep`, the grids, inverse kinematics, force
estimation, calibration): broadcasting and flattening joints and loads to one batch axis, chunks of a fixed
size padded to shapes that share compilations, sharding over devices and processes, results back to the
host, and the progress bar."""

from __future__ import annotations

import math

import equinox as eqx
import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from .._joints import Joints
from .._loads import Loads
from .._validation import namespace

_LOAD_EVENT_NDIM = {"tip_force": 1, "tip_moment": 1, "point_force_positions": 1, "point_forces": 2,
                    "distributed_force": 1, "distributed_moment": 1, "tube_distributed_force": 2}


def joint_batch_shape(joints: Joints) -> tuple[int, ...]:
    return tuple(joints.translation.shape[:-1])


def load_batch_shape(loads: Loads) -> tuple[int, ...]:
    shapes = set()
    for name, event in _LOAD_EVENT_NDIM.items():
        value = getattr(loads, name)
        if value is not None:
            shapes.add(tuple(value.shape[: value.ndim - event]))
    try:
        return tuple(np.broadcast_shapes(*shapes))
    except ValueError as error:
        raise ValueError(f"Loads: the batch dimensions of the fields do not broadcast: {sorted(shapes)}") from error


def batch_shape_of(joints: Joints, loads: Loads) -> tuple[int, ...]:
    """The batch shape of joints and loads together (their batch dimensions broadcast)."""
    joint_shape, load_shape = joint_batch_shape(joints), load_batch_shape(loads)
    try:
        return tuple(np.broadcast_shapes(joint_shape, load_shape))
    except ValueError as error:
        raise ValueError(f"Joints and Loads: their batch dimensions do not broadcast: joints {joint_shape}, "
                         f"loads {load_shape}") from error


def _flatten(value, batch_shape, event_ndim):
    """`value` broadcast to `batch_shape` + its event shape, batch flattened; concrete values as NumPy
    arrays (the batch stays on the host and goes to the devices chunk by chunk)."""
    xp = namespace(value)
    value = xp.asarray(value)
    event = value.shape[value.ndim - event_ndim:]
    return xp.broadcast_to(value, batch_shape + event).reshape((math.prod(batch_shape),) + event)


def flatten_joints(joints: Joints, batch_shape) -> Joints:
    return jax.tree_util.tree_map(lambda x: _flatten(x, batch_shape, 1), joints)


def flatten_loads(loads: Loads, batch_shape) -> Loads:
    fields = {name: (None if getattr(loads, name) is None
                     else _flatten(getattr(loads, name), batch_shape, event))
              for name, event in _LOAD_EVENT_NDIM.items()}
    return eqx.tree_at(lambda tree: tuple(getattr(tree, n) for n in fields), loads, tuple(fields.values()),
                       is_leaf=lambda x: x is None)


def take_elements(tree, index):
    return jax.tree_util.tree_map(lambda x: x[index], tree)


def batch_sharding(devices):
    """The batch sharding over `devices`; None: this process's default device, or, in a job of several
    processes (`jax.distributed.initialize()`), every device of every process."""
    if devices is None:
        if jax.process_count() == 1:
            return None, 1
        devices = jax.devices()
    mesh = devices if isinstance(devices, Mesh) else Mesh(np.asarray(list(devices)), ("batch",))
    return NamedSharding(mesh, PartitionSpec(mesh.axis_names[0])), mesh.devices.size


def put_on(args, sharding):
    """A chunk's inputs placed on the devices of `sharding` (None: unchanged). In a job of several
    processes every process holds the same inputs (it called the sweep with the same arguments) and
    builds only the shards of its own devices from them (`jax.make_array_from_callback`: no
    communication; `jax.device_put` would first compare the whole chunk across processes)."""
    if sharding is None:
        return args
    if sharding.is_fully_addressable:
        return jax.device_put(args, sharding)

    def place(x):
        x = np.asarray(x)
        return jax.make_array_from_callback(x.shape, sharding, lambda index: x[index])

    return jax.tree_util.tree_map(place, args)


def to_host(x) -> np.ndarray:
    """`x` as a numpy array on this process; an array sharded over the devices of several processes is
    gathered from all of them (so every process gets the whole chunk's results)."""
    if isinstance(x, jax.Array) and not x.is_fully_addressable:
        from jax.experimental import multihost_utils

        return np.asarray(multihost_utils.process_allgather(x, tiled=True))
    return np.asarray(x)


def batch_size(total: int, limit: int) -> int:
    """Elements per compiled call for a batch of `total`: `total` rounded up to a power of two (at
    least 8), at most `limit`. The calls are padded (with copies of the last element), so batches of
    nearby sizes share one compiled program: compiling a new shape costs seconds to minutes, padding
    at most doubles the run time of a batch smaller than `limit`."""
    return min(limit, max(8, 1 << (max(total, 1) - 1).bit_length()))


def multiple_of(size: int, num_devices: int) -> int:
    """`size` rounded up so that a batch of it shards evenly over `num_devices`."""
    return num_devices * math.ceil(size / num_devices)


def default_chunk_size(devices) -> int:
    if isinstance(devices, Mesh):
        platform = devices.devices.flat[0].platform
    else:
        platform = (list(devices)[0] if devices else jax.devices()[0]).platform
    return 1024 if platform == "cpu" else 65536


def progress_bar(enabled: bool, total: int):
    """A rich progress bar on stderr (stdout stays free for results)."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    class _Rate(TextColumn):
        def render(self, task):
            speed = task.finished_speed or task.speed
            return super().render(task) if speed is None else f"{speed:,.0f} equilibria/s"

    progress = Progress(TextColumn("ctr.sweep"), BarColumn(), MofNCompleteColumn(), _Rate(""),
                        TimeRemainingColumn(), console=Console(stderr=True), disable=not enabled, transient=False)
    return progress, progress.add_task("solve", total=total)


def blank_invalid(eq, invalid: np.ndarray):
    """NaN (floats), False (flags) for the invalid elements (any pytree of batch-leading arrays)."""
    def blank(x):
        x = np.array(x)
        if np.issubdtype(x.dtype, np.floating):
            x[invalid] = np.nan
        elif x.dtype == bool:
            x[invalid] = False
        return x
    return jax.tree_util.tree_map(blank, eq)


def chunked(fn, inputs, total, chunk, sharding, advance):
    """Apply the batched `fn` to `inputs` (leading axis `total`) chunk by chunk; numpy outputs."""
    pieces = []
    for begin in range(0, total, chunk):
        index = np.minimum(np.arange(begin, begin + chunk), total - 1)  # pad with the last element
        args = put_on(take_elements(inputs, index), sharding)
        out = jax.block_until_ready(fn(*args))
        count = min(chunk, total - begin)
        pieces.append(jax.tree_util.tree_map(lambda x: to_host(x)[:count], out))
        advance(count)
    return jax.tree_util.tree_map(lambda *xs: np.concatenate(xs), *pieces)

