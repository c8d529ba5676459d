"""Input checks: eager where values are concrete, `eqx.error_if` where they are traced.

Every message names the object, the field and the rule, so that a bad robot file or a bad joint
vector is found without reading the solver. Eager checks compute in NumPy (`on_host`): each JAX
operation on a concrete array is a small program that JAX compiles on first use, which costs far
more than the check itself.
"""

from __future__ import annotations

import re

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np


def is_concrete(*values) -> bool:
    """True when none of `values` is a JAX tracer (so it can be checked in Python at once)."""
    leaves = jax.tree_util.tree_leaves(values)
    return not any(isinstance(leaf, jax.core.Tracer) for leaf in leaves)


def on_host(value):
    """A concrete array as a NumPy array (so that checks on it run in NumPy); a traced value unchanged."""
    return value if isinstance(value, jax.core.Tracer) else np.asarray(value)


def namespace(*values):
    """`numpy` when none of `values` is traced (compute on the host, no JAX program), else `jax.numpy`."""
    return np if is_concrete(*values) else jnp


def from_host(value) -> jax.Array:
    """A NumPy array as a JAX array (a transfer: `jnp.asarray` would compile a copy program per shape);
    a traced value unchanged."""
    return value if isinstance(value, jax.core.Tracer) else jax.device_put(np.asarray(value))


def as_float_array(value, name: str, shape: tuple[int, ...] | None = None) -> jax.Array:
    """Convert `value` to a floating JAX array (JAX's default float dtype), checking its shape."""
    if isinstance(value, jax.Array) and jnp.issubdtype(value.dtype, jnp.floating):
        array = value
    else:
        dtype = jnp.result_type(float)
        try:
            if value is None or not is_concrete(value):
                array = jnp.asarray(value, dtype=dtype)
            else:  # converted in NumPy and transferred: no JAX program to compile
                array = from_host(np.asarray(value, dtype=dtype))
        except (TypeError, ValueError) as error:
            raise TypeError(f"{name}: expected an array of real numbers, got {value!r}") from error
    if shape is not None and array.shape != shape:
        want = "scalar" if shape == () else f"shape {shape}"
        raise ValueError(f"{name}: expected {want}, got shape {array.shape}")
    return array


def require(condition, name: str, rule: str, value=None) -> None:
    """Raise `ValueError("<name>: <rule>")` when a concrete `condition` is false.

    Traced conditions are skipped here; `error_if` repeats the check inside traced code.
    """
    if not is_concrete(condition):
        return
    if not bool(np.all(np.asarray(condition))):
        got = "" if value is None or not is_concrete(value) else f" (got {np.asarray(value)})"
        raise ValueError(f"{name}: {rule}{got}")


def require_finite(value, name: str) -> None:
    require(np.all(np.isfinite(value)) if is_concrete(value) else True, name,
            "must be finite (no NaN or infinity)", value)


def require_rotations(rotation, name: str) -> None:
    """Raise unless concrete `rotation` (..., 3, 3) holds finite proper rotation matrices."""
    if rotation.shape[-2:] != (3, 3):
        raise ValueError(f"{name}: expected shape (..., 3, 3), got {rotation.shape}")
    rotation = np.asarray(rotation)
    if not bool(np.all(np.isfinite(rotation))):
        raise ValueError(f"{name}: must be finite (no NaN or infinity)")
    orthogonality = np.max(np.abs(np.swapaxes(rotation, -1, -2) @ rotation - np.eye(3)))
    if float(orthogonality) > 1e-6 or float(np.min(np.linalg.det(rotation.reshape(-1, 3, 3)))) < 0:
        raise ValueError(f"{name}: must be rotation matrices (R^T R = I to 1e-6, det R = +1)")


def error_if(x, condition, message: str):
    """`eqx.error_if` for checks that must also hold under `jit`/`vmap` (raises at run time)."""
    return eqx.error_if(x, condition, message)


def branched_error_if(x, condition, index, messages):
    """`eqx.branched_error_if`: one run-time check raising `messages[index]` where `condition` holds."""
    return eqx.branched_error_if(x, condition, index, messages)


_PARAMETER_NAME = re.compile(r"\s*([a-z_]+)\s*(?:\[([\d\s,]+)\])?\s*")


def split_parameter_name(item) -> tuple[str | None, str | None]:
    """A tube parameter's name as `calibrate` and `design` take it: `"name"`, `"name[i]"` or `"name[i,j]"`
    -> (name, the index text or None); (None, None) for anything else."""
    match = _PARAMETER_NAME.fullmatch(str(item))
    return (match.group(1), match.group(2)) if match else (None, None)


def tube_groups(index: str | None, num_tubes: int, argument: str, item) -> list[tuple[int, ...]]:
    """The tubes a parameter name covers: without an index each tube on its own, with one the listed tubes
    together (one shared value); a ValueError naming `argument` where an index is out of range or repeated."""
    groups = ([(tube,) for tube in range(num_tubes)] if index is None
              else [tuple(int(i) for i in index.split(",") if i.strip())])
    for tubes in groups:
        if not tubes or not all(0 <= t < num_tubes for t in tubes) or len(set(tubes)) != len(tubes):
            raise ValueError(f"{argument}: {item!r}: tube index out of range (or repeated) for a robot of "
                             f"{num_tubes} tubes")
    return groups
