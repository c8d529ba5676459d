"""What a design must do: `DesignTask` (targets, approach cones, loads, joint range, keep-out regions,
stability margin), built in Python or read from TOML (`DesignTask.from_toml`).

Frames and units: the robot base frame of `ctr.solve` (origin at the base, z along the base
tangent), SI units (m, N), angles in degrees where the name says `_deg`.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import equinox as eqx
import numpy as np


def _array(value, name: str, shape_tail: tuple[int, ...], count: int | None = None) -> np.ndarray:
    try:
        array = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as error:
        raise TypeError(f"DesignTask.{name}: expected an array of real numbers, got {value!r}") from error
    if array.ndim == len(shape_tail):
        array = array[None]
    if array.ndim != len(shape_tail) + 1 or array.shape[1:] != shape_tail:
        raise ValueError(f"DesignTask.{name}: expected shape (K, {', '.join(map(str, shape_tail))}), "
                         f"got {array.shape}")
    if count is not None:
        if array.shape[0] == 1 and count > 1:
            array = np.repeat(array, count, axis=0)
        if array.shape[0] != count:
            raise ValueError(f"DesignTask.{name}: expected one row per target ({count}) or a single row, "
                             f"got {array.shape[0]}")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"DesignTask.{name}: must be finite (no NaN or inf)")
    return array


class KeepOut(eqx.Module):
    """A region the backbone must not enter: the capsule of points within `radius` (m) of the segment
    from `start` to `end` (m, base frame); `start == end` is a sphere."""

    start: np.ndarray
    end: np.ndarray
    radius: float

    def __init__(self, start, end=None, radius: float = 0.0):
        self.start = _array(start, "keep_out.start", (3,))[0]
        self.end = self.start.copy() if end is None else _array(end, "keep_out.end", (3,))[0]
        if not (isinstance(radius, (int, float)) and math.isfinite(radius) and radius > 0):
            raise ValueError(f"DesignTask.keep_out.radius: expected a finite number > 0 m, got {radius!r}")
        self.radius = float(radius)


class DesignTask(eqx.Module):
    """The task a design must meet (base frame, SI units).

    **Fields:**
    - `targets` (K, 3) m: tip positions to reach, each under its own load.
    - `approach` (K, 3) or None: the wanted tip tangent at each target (normalised here); the tip
      tangent must lie within `cone_deg` of it.
    - `cone_deg`: half-angle of the approach cone (deg), in (0, 90).
    - `tip_forces` (K, 3) N: the tip force at each target (world frame), default zero.
    - `translation_min`, `translation_max` (N,) m: the joint range of the translations (beta_i <= 0;
      the nesting rules of `ctr.solve` apply in addition). Rotations are free.
    - `keep_out`: `KeepOut` regions the backbone must stay out of at every target.
    - `min_margin`: the conjugate-point margin (`Equilibrium.margin`) every target's equilibrium must
      have, >= 0.
    - `snap_margin`: the margin the snap-free surrogate asks of the equilibria at the sampled relative
      rotations (>= 0; see `ctr.design`).
    - `position_tolerance` m: a target is reached when the tip is within this distance (default 0.5 mm).
    """

    targets: np.ndarray
    approach: np.ndarray | None
    cone_deg: float
    tip_forces: np.ndarray
    translation_min: np.ndarray
    translation_max: np.ndarray
    keep_out: tuple[KeepOut, ...]
    min_margin: float
    snap_margin: float
    position_tolerance: float

    def __init__(self, targets, translation_min, translation_max, *, approach=None, cone_deg: float = 20.0,
                 tip_forces=None, keep_out=(), min_margin: float = 0.0, snap_margin: float = 0.0,
                 position_tolerance: float = 0.5e-3):
        self.targets = _array(targets, "targets", (3,))
        count = self.targets.shape[0]
        if approach is None:
            self.approach = None
        else:
            approach = _array(approach, "approach", (3,), count)
            norms = np.linalg.norm(approach, axis=1, keepdims=True)
            if np.any(norms == 0):
                raise ValueError("DesignTask.approach: every direction must be non-zero")
            self.approach = approach / norms
        if not (isinstance(cone_deg, (int, float)) and 0 < cone_deg < 90):
            raise ValueError(f"DesignTask.cone_deg: expected a number in (0, 90) deg, got {cone_deg!r}")
        self.cone_deg = float(cone_deg)
        self.tip_forces = np.zeros((count, 3)) if tip_forces is None else _array(tip_forces, "tip_forces", (3,),
                                                                                 count)
        self.translation_min = np.atleast_1d(np.asarray(translation_min, dtype=float))
        self.translation_max = np.atleast_1d(np.asarray(translation_max, dtype=float))
        for name in ("translation_min", "translation_max"):
            value = getattr(self, name)
            if value.ndim != 1 or not np.all(np.isfinite(value)):
                raise ValueError(f"DesignTask.{name}: expected finite values, one per tube (m)")
            if np.any(value > 0):
                raise ValueError(f"DesignTask.{name}: translations are <= 0 m (the proximal end behind the base)")
        if self.translation_min.shape != self.translation_max.shape:
            raise ValueError("DesignTask.translation_min/translation_max: expected one value per tube in both")
        if np.any(self.translation_min > self.translation_max):
            raise ValueError("DesignTask.translation_min: exceeds translation_max (bounds inverted)")
        self.keep_out = tuple(keep_out)
        if not all(isinstance(region, KeepOut) for region in self.keep_out):
            raise TypeError("DesignTask.keep_out: expected ctr.KeepOut regions")
        for name, value in (("min_margin", min_margin), ("snap_margin", snap_margin)):
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError(f"DesignTask.{name}: expected a finite number >= 0, got {value!r}")
        self.min_margin = float(min_margin)
        self.snap_margin = float(snap_margin)
        if not (isinstance(position_tolerance, (int, float)) and position_tolerance > 0):
            raise ValueError(f"DesignTask.position_tolerance: expected a number > 0 m, got {position_tolerance!r}")
        self.position_tolerance = float(position_tolerance)

    @property
    def num_targets(self) -> int:
        return int(self.targets.shape[0])

    @property
    def num_tubes(self) -> int:
        return int(self.translation_min.shape[0])

    @classmethod
    def from_toml(cls, path) -> DesignTask:
        """A task from a TOML file (SI units):

        ```toml
        targets = [[0.01, 0.0, 0.09], [0.0, 0.01, 0.1]]   # m, base frame
        approach = [0.0, 0.0, 1.0]                          # optional: one row, or one per target
        cone_deg = 20.0
        tip_forces = [[0.2, 0.0, 0.0], [0.0, 0.2, 0.0]]     # N, optional
        translation_min = [-0.05, -0.08]                    # m, one per tube
        translation_max = [0.0, 0.0]
        min_margin = 0.05
        [[keep_out]]                                        # optional, any number
        start = [0.0, 0.02, 0.05]
        end = [0.0, 0.02, 0.07]                             # omit for a sphere
        radius = 0.005
        ```
        A `[design]` table (the robot and the free parameters, read by `ctr-jax design`) is ignored here.
        """
        text = Path(path).read_text()
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as error:
            raise ValueError(f"{path}: not valid TOML: {error}") from error
        known = {"targets", "approach", "cone_deg", "tip_forces", "translation_min", "translation_max",
                 "keep_out", "min_margin", "snap_margin", "position_tolerance"}
        data.pop("design", None)
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"{path}: unknown key(s) {unknown}; expected some of {sorted(known)}")
        for key in ("targets", "translation_min", "translation_max"):
            if key not in data:
                raise ValueError(f"{path}: missing key {key!r}")
        regions = tuple(KeepOut(r.get("start"), r.get("end"), r.get("radius", 0.0)) for r in data.pop("keep_out", ()))
        return cls(data.pop("targets"), data.pop("translation_min"), data.pop("translation_max"), keep_out=regions,
                   **data)
