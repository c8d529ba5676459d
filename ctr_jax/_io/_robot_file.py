"""Robot files: a robot, named joint sets and named load sets in TOML; the presets shipped with the package.

A robot file is TOML in SI units (m, rad, N, N m, Pa, N m^2, 1/m, kg/m^3, kg/m); tubes outermost first.

```toml
name = "my_robot"
description = "two nitinol tubes"

[[tubes]]                      # outermost tube first
name = "outer"
length = 0.12                  # m
curved_length = 0.05           # m, the distal part
curvature = 10.0               # 1/m, about the tube's own x axis
bending_stiffness = 0.02       # N m^2
torsional_stiffness = 0.015    # N m^2
linear_density = 0.02          # kg/m

[[tubes]]
name = "inner"
length = 0.2
section_starts = [0.0, 0.1, 0.15]            # m from the proximal end, first 0
section_curvatures = [0.0, 8.0, [12.0, 2.0]]  # 1/m: kappa_x, or [kappa_x, kappa_y]
youngs_modulus = 50e9          # Pa
poisson_ratio = 0.33           # (or shear_modulus in Pa)
outer_diameter = 1.0e-3        # m
inner_diameter = 0.8e-3        # m
density = 6450.0               # kg/m^3 (needs the diameters)

[joints.home]                  # named joint sets; the first one is the default
translation = [0.0, -0.02]     # m, beta_i <= 0 (zeros when omitted)
rotation_deg = [0.0, 90.0]     # deg (or rotation = [...] in rad; zeros when omitted)

[loads.pushed]                 # named load sets, every key optional
tip_force = [0.0, 0.5, 0.0]    # N, world frame; also tip_moment (N m)
point_force_positions = [0.05] # m (arc length)
point_forces = [[0.0, 0.1, 0.0]]      # N, one row per position
distributed_force = [0.0, 0.0, 0.0]   # N/m, uniform on [0, tip]; also distributed_moment (N m/m)
gravity = true                 # the tubes' weight along -z, or [gx, gy, gz] in m/s^2
# tube_distributed_force = [[0, 0, -0.2], [0, 0, -0.1]]  # N/m, one row per tube (instead of gravity)
```

Every problem is reported as a `RobotFileError` (a `ValueError`) that names the file, the key and the
rule, e.g. `robot.toml: tubes[1].curvature: must be a number (got 'abc')`; the library's own
`ValueError`s about the tubes, joints and loads are wrapped the same way.

One module for one file format: reading, validating (with the solver's own rules) and writing it
share the schema tables.
"""

from __future__ import annotations

import dataclasses
import difflib
import importlib.resources
import json
import math
import os
import tomllib
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import jax.numpy as jnp
import numpy as np

from .._configuration import configuration_checks  # the solver's own rules, so they cannot drift apart
from .._joints import Joints
from .._loads import STANDARD_GRAVITY, Loads, gravity_force
from .._robot import Robot, Tube

__all__ = ["RobotFile", "RobotFileError", "list_presets", "load_robot", "load_robot_file", "preset_path",
           "robot_to_toml", "save_robot"]

_TOP_KEYS = ("name", "description", "tubes", "joints", "loads")
_TUBE_KEYS = ("name", "length", "curved_length", "curvature", "section_starts", "section_curvatures",
              "bending_stiffness", "torsional_stiffness", "youngs_modulus", "shear_modulus", "poisson_ratio",
              "outer_diameter", "inner_diameter", "density", "linear_density")
_JOINT_KEYS = ("translation", "rotation", "rotation_deg")
_LOAD_VECTORS = ("tip_force", "tip_moment", "distributed_force", "distributed_moment")
_LOAD_KEYS = _LOAD_VECTORS + ("point_force_positions", "point_forces", "tube_distributed_force", "gravity")
_UNITS = {
    "length": "m", "curved_length": "m", "curvature": "1/m", "section_starts": "m",
    "section_curvatures": "1/m, (kappa_x, kappa_y) per section", "bending_stiffness": "N m^2",
    "torsional_stiffness": "N m^2", "outer_diameter": "m", "inner_diameter": "m", "linear_density": "kg/m",
    "translation": "m", "tip_force": "N", "tip_moment": "N m", "point_force_positions": "m",
    "point_forces": "N", "distributed_force": "N/m", "distributed_moment": "N m/m",
    "tube_distributed_force": "N/m, one row per tube",
}


class RobotFileError(ValueError):
    """A robot file that cannot be read: the message is `<file>: <key>: <rule>`."""


@dataclasses.dataclass(frozen=True)
class RobotFile:
    """The contents of a robot file.

    **Fields:**
    - `robot`: the `ctr.Robot` (tubes outermost first).
    - `joints`: named joint sets, `{name: ctr.Joints}` with (N,) arrays (m, rad), in file order; the first
      one is the default configuration of the robot.
    - `loads`: named load sets, `{name: ctr.Loads}` (world frame, SI), in file order.
    - `name`, `description`: free text (`name` defaults to the file's stem).
    - `tube_names`: one name per tube (default `tube0`, `tube1`, ...).
    - `source`: the file name or `preset NAME`, used in error messages.
    - `load_gravity`: `{load set name: (gx, gy, gz)}` (m/s^2) for the load sets with `gravity`: their
      `tube_distributed_force` is the tubes' weight under that acceleration.
    """

    robot: Robot
    joints: dict[str, Joints]
    loads: dict[str, Loads]
    name: str
    description: str = ""
    tube_names: tuple[str, ...] = ()
    source: str = ""
    load_gravity: dict[str, tuple[float, float, float]] = dataclasses.field(default_factory=dict)

    def default_joints(self) -> Joints:
        """The first joint set of the file, or all-zero translations and rotations when it has none."""
        if self.joints:
            return next(iter(self.joints.values()))
        zeros = jnp.zeros(self.robot.num_tubes)
        return Joints(translation=zeros, rotation=zeros)

    def save(self, path: str | os.PathLike) -> None:
        """Write this robot, its joint sets and load sets to `path` (see `save_robot`)."""
        save_robot(self.robot, path, joints=self.joints, loads=self.loads, name=self.name,
                   description=self.description, tube_names=self.tube_names)


# --------------------------------------------------------------------------------------------- presets

def list_presets() -> list[str]:
    """Names of the robot files shipped with the package (`ctr_jax/presets/*.toml`), sorted."""
    folder = importlib.resources.files("ctr_jax") / "presets"
    return sorted(entry.name[:-5] for entry in folder.iterdir() if entry.name.endswith(".toml"))


def preset_path(name: str) -> Path:
    """Path of the preset robot file `name` (see `list_presets`); `FileNotFoundError` naming the presets
    when there is none of that name."""
    if name not in list_presets():
        raise FileNotFoundError(f"no preset named {name!r} (presets: {', '.join(list_presets())})")
    return Path(str(importlib.resources.files("ctr_jax") / "presets" / f"{name}.toml"))


def _resolve(source: str | os.PathLike) -> tuple[str, str]:
    """(TOML text, name for messages) of a file path or a preset name."""
    path = Path(source)
    if path.is_file():
        return path.read_text(encoding="utf-8"), str(source)
    if isinstance(source, str) and source in list_presets():
        return preset_path(source).read_text(encoding="utf-8"), f"preset {source}"
    if path.exists():
        raise RobotFileError(f"{source}: not a file")
    raise FileNotFoundError(
        f"{source}: no such robot file, and no preset of that name (presets: {', '.join(list_presets())})"
    )


# ------------------------------------------------------------------------------------------- reading

def load_robot(source: str | os.PathLike) -> Robot:
    """The `ctr.Robot` of a robot file or preset.

    **Arguments:**
    - `source`: a path to a TOML robot file, or the name of a preset (`list_presets()`), e.g. `"huang2017"`.

    **Returns:** a `ctr.Robot`. Use `load_robot_file` for the joint and load sets as well.

    Raises `FileNotFoundError` when there is no such file or preset and `RobotFileError` (a `ValueError`
    naming the file, key and rule) when the file is invalid.
    """
    return load_robot_file(source).robot


def load_robot_file(source: str | os.PathLike) -> RobotFile:
    """Everything in a robot file or preset: robot, named joint sets, named load sets (a `RobotFile`).

    Arrays use JAX's default float dtype (float64 only with `jax_enable_x64`).
    """
    text, where = _resolve(source)
    return parse_robot_toml(text, where, default_name=Path(source).stem)


def parse_robot_toml(text: str, where: str = "<string>", default_name: str = "robot") -> RobotFile:
    """Parse the TOML text of a robot file; `where` names it in error messages."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as error:
        raise RobotFileError(f"{where}: invalid TOML: {error}") from None
    _check_keys(data, _TOP_KEYS, where, "")
    name = _string(data, "name", where, "", default_name)
    description = _string(data, "description", where, "", "")
    tubes_data = data.get("tubes")
    if tubes_data is None:
        raise RobotFileError(f"{where}: tubes: missing (add one [[tubes]] table per tube, outermost first)")
    if not isinstance(tubes_data, list) or not all(isinstance(t, dict) for t in tubes_data) or not tubes_data:
        raise RobotFileError(f"{where}: tubes: must be a non-empty array of tables ([[tubes]]), outermost "
                             "first")
    tubes, tube_names = [], []
    for index, table in enumerate(tubes_data):
        key = f"tubes[{index}]"
        tube = _tube(table, where, key)
        if "name" in table:  # the file's tube names go into the tubes (Tube.name)
            tube = tube.with_name(_string(table, "name", where, key, None))
        tubes.append(tube)
        tube_names.append(tube.name if tube.name is not None else f"tube{index}")
    if len(set(tube_names)) != len(tube_names):
        raise RobotFileError(f"{where}: tubes: tube names must be unique (got {tube_names})")
    robot = _wrap(lambda: Robot(tubes=tubes), where, "tubes")
    joints = {
        set_name: _joint_set(table, robot, where, f"joints.{set_name}")
        for set_name, table in _named_sets(data, "joints", where).items()
    }
    loads, load_gravity = {}, {}
    for set_name, table in _named_sets(data, "loads", where).items():
        loads[set_name] = _load_set(table, robot, where, f"loads.{set_name}")
        acceleration = _gravity_of(table, where, f"loads.{set_name}")
        if acceleration is not None:
            load_gravity[set_name] = tuple(float(a) for a in acceleration)
    return RobotFile(robot=robot, joints=joints, loads=loads, name=name, description=description,
                     tube_names=tuple(tube_names), source=where, load_gravity=load_gravity)


def _wrap(build, where: str, key: str):
    """Run `build()`, turning the library's ValueError/TypeError into a RobotFileError naming file and key."""
    try:
        return build()
    except (ValueError, TypeError) as error:
        raise RobotFileError(f"{where}: {key}: {error}") from None


def _check_keys(table: Mapping[str, Any], allowed: Sequence[str], where: str, key: str) -> None:
    prefix = f"{key}." if key else ""
    for name in table:
        if name not in allowed:
            close = difflib.get_close_matches(name, allowed, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else f" (allowed: {', '.join(allowed)})"
            raise RobotFileError(f"{where}: {prefix}{name}: unknown key{hint}")


def _string(table, name, where, key, default):
    value = table.get(name, default)
    if not isinstance(value, str):
        raise RobotFileError(f"{where}: {_join(key, name)}: must be a string (got {value!r})")
    return value


def _join(key: str, name: str) -> str:
    return f"{key}.{name}" if key else name


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _number(table, name, where, key) -> float:
    value = table[name]
    if not _is_number(value):
        raise RobotFileError(f"{where}: {_join(key, name)}: must be a number (got {value!r})")
    if not math.isfinite(value):
        raise RobotFileError(f"{where}: {_join(key, name)}: must be finite (got {value!r})")
    return float(value)


def _array(table, name, where, key, shape: tuple[int | None, ...]) -> np.ndarray:
    """A (nested) list of finite numbers of the given shape (None: any length) as a float64 array."""
    value = table[name]
    full = _join(key, name)
    wanted = " x ".join("n" if n is None else str(n) for n in shape)
    rule = ("a list of numbers" if len(shape) == 1 else "a list of lists of numbers") + f" ({wanted})"

    def fail(got):
        raise RobotFileError(f"{where}: {full}: must be {rule} (got {got})")

    def convert(item, depth):
        if depth == len(shape):
            if not _is_number(item):
                fail(repr(item))
            return float(item)
        if not isinstance(item, list) or (shape[depth] is not None and len(item) != shape[depth]):
            fail(repr(item))
        return [convert(entry, depth + 1) for entry in item]

    array = np.asarray(convert(value, 0), dtype=np.float64)
    if array.ndim != len(shape):  # an empty list of rows
        array = array.reshape((0,) + tuple(1 if n is None else n for n in shape[1:]))
    if not np.all(np.isfinite(array)):
        raise RobotFileError(f"{where}: {full}: must be finite (got {value!r})")
    return array


def _tube(table, where: str, key: str) -> Tube:
    if not isinstance(table, dict):
        raise RobotFileError(f"{where}: {key}: must be a table")
    _check_keys(table, _TUBE_KEYS, where, key)
    has = {name for name in table if name != "name"}
    for name in has - {"section_starts", "section_curvatures"}:
        _number(table, name, where, key)
    if "length" not in has:
        raise RobotFileError(f"{where}: {key}.length: missing (the tube's total length in m)")

    simple = has & {"curved_length", "curvature"}
    sections = has & {"section_starts", "section_curvatures"}
    if simple and sections:
        raise RobotFileError(f"{where}: {key}: give the precurvature either as curved_length + curvature or "
                             "as section_starts + section_curvatures, not both")
    if len(simple) == 1:
        missing = ({"curved_length", "curvature"} - simple).pop()
        raise RobotFileError(f"{where}: {key}.{missing}: missing (curved_length and curvature go together)")
    if len(sections) == 1:
        missing = ({"section_starts", "section_curvatures"} - sections).pop()
        raise RobotFileError(f"{where}: {key}.{missing}: missing (section_starts and section_curvatures go "
                             "together)")

    direct = has & {"bending_stiffness", "torsional_stiffness"}
    material = has & {"youngs_modulus", "shear_modulus", "poisson_ratio"}
    if direct and material:
        raise RobotFileError(f"{where}: {key}: give the stiffness either as bending_stiffness + "
                             "torsional_stiffness or as youngs_modulus + poisson_ratio/shear_modulus with "
                             "the diameters, not both")
    if not direct and not material:
        raise RobotFileError(f"{where}: {key}: missing stiffness (give bending_stiffness and "
                             "torsional_stiffness in N m^2, or youngs_modulus in Pa with poisson_ratio or "
                             "shear_modulus and outer_diameter, inner_diameter in m)")
    if len(direct) == 1:
        missing = ({"bending_stiffness", "torsional_stiffness"} - direct).pop()
        raise RobotFileError(f"{where}: {key}.{missing}: missing (bending_stiffness and torsional_stiffness "
                             "go together)")
    if material:
        if "youngs_modulus" not in material:
            raise RobotFileError(f"{where}: {key}.youngs_modulus: missing (needed with "
                                 f"{' and '.join(sorted(material))})")
        if ("shear_modulus" in material) == ("poisson_ratio" in material):
            raise RobotFileError(f"{where}: {key}: give exactly one of shear_modulus and poisson_ratio with "
                                 "youngs_modulus")
        for name in ("outer_diameter", "inner_diameter"):
            if name not in has:
                raise RobotFileError(f"{where}: {key}.{name}: missing (needed with youngs_modulus)")
    if "density" in has and "linear_density" in has:
        raise RobotFileError(f"{where}: {key}: give either density (kg/m^3) or linear_density (kg/m), not "
                             "both")
    if "density" in has and not {"outer_diameter", "inner_diameter"} <= has:
        raise RobotFileError(f"{where}: {key}.density: needs outer_diameter and inner_diameter (or give "
                             "linear_density in kg/m)")

    def get(name, default=None):
        return float(table[name]) if name in table else default

    length = get("length")
    curved_length, curvature = get("curved_length", 0.0), get("curvature", 0.0)
    diameters = {name: get(name) for name in ("outer_diameter", "inner_diameter") if name in has}

    if get("density", 0.0) < 0:
        raise RobotFileError(f"{where}: {key}.density: must be >= 0 kg/m^3 (got {get('density')})")

    def build() -> Tube:
        if material:
            tube = Tube.from_geometry(
                length, curved_length, curvature, diameters["outer_diameter"], diameters["inner_diameter"],
                get("youngs_modulus"), shear_modulus=get("shear_modulus"),
                poisson_ratio=get("poisson_ratio"), density=get("density", 0.0))
            stiffness = (tube.bending_stiffness, tube.torsional_stiffness)
            linear_density = tube.linear_density
        else:
            stiffness = (get("bending_stiffness"), get("torsional_stiffness"))
            linear_density = get("linear_density", 0.0)
            if "density" in has:
                area = math.pi * (diameters["outer_diameter"] ** 2 - diameters["inner_diameter"] ** 2) / 4
                linear_density = get("density") * area
            tube = Tube(length, curved_length, curvature, *stiffness, linear_density=linear_density,
                        **diameters)
        if sections:
            starts = _array(table, "section_starts", where, key, (None,))
            curvatures = _curvature_rows(table, where, key, starts.shape[0])
            tube = Tube.from_sections(length, starts, curvatures, *stiffness, linear_density=linear_density,
                                      **diameters)
        return tube

    return _wrap(build, where, key)


def _curvature_rows(table, where, key, num_sections: int) -> np.ndarray:
    """section_curvatures as (S, 2): each entry [kappa_x, kappa_y], or a number meaning [kappa_x, 0]."""
    value = table["section_curvatures"]
    if isinstance(value, list):
        value = [[entry, 0.0] if _is_number(entry) else entry for entry in value]
    return _array({"section_curvatures": value}, "section_curvatures", where, key, (num_sections, 2))


def _named_sets(data, kind: str, where: str) -> dict[str, dict]:
    sets = data.get(kind, {})
    if not isinstance(sets, dict) or not all(isinstance(v, dict) for v in sets.values()):
        raise RobotFileError(f"{where}: {kind}: must be a table of named tables, e.g. [{kind}.home]")
    return sets


def _joint_set(table, robot: Robot, where: str, key: str) -> Joints:
    _check_keys(table, _JOINT_KEYS, where, key)
    n = robot.num_tubes
    if "rotation" in table and "rotation_deg" in table:
        raise RobotFileError(f"{where}: {key}: give either rotation (rad) or rotation_deg (deg), not both")
    translation = _array(table, "translation", where, key, (n,)) if "translation" in table else np.zeros(n)
    if "rotation_deg" in table:
        rotation = np.deg2rad(_array(table, "rotation_deg", where, key, (n,)))
    elif "rotation" in table:
        rotation = _array(table, "rotation", where, key, (n,))
    else:
        rotation = np.zeros(n)
    joints = _wrap(lambda: Joints(translation=translation, rotation=rotation), where, key)
    check_configuration(robot, joints, Loads(), f"{where}: {key}")
    return joints


def check_configuration(robot: Robot, joints: Joints, loads: Loads, context: str) -> None:
    """Raise `RobotFileError("<context>: <rule>")` if joints and loads break a rule `ctr.solve` checks
    (nesting order, tube ends, point-force positions); concrete values only."""

    for condition, message in configuration_checks(robot, joints, loads):
        if not bool(condition):
            raise RobotFileError(f"{context}: {message}")


def _load_set(table, robot: Robot, where: str, key: str) -> Loads:
    _check_keys(table, _LOAD_KEYS, where, key)
    n = robot.num_tubes
    kwargs: dict[str, Any] = {name: _array(table, name, where, key, (3,)) for name in _LOAD_VECTORS
                              if name in table}
    if ("point_force_positions" in table) != ("point_forces" in table):
        raise RobotFileError(f"{where}: {key}: point_force_positions and point_forces go together")
    if "point_forces" in table:
        positions = _array(table, "point_force_positions", where, key, (None,))
        kwargs["point_force_positions"] = positions
        kwargs["point_forces"] = _array(table, "point_forces", where, key, (positions.shape[0], 3))
    if "gravity" in table and "tube_distributed_force" in table:
        raise RobotFileError(f"{where}: {key}: give either gravity or tube_distributed_force, not both")
    if "tube_distributed_force" in table:
        kwargs["tube_distributed_force"] = _array(table, "tube_distributed_force", where, key, (n, 3))
    acceleration = _gravity_of(table, where, key)
    if acceleration is not None:
        kwargs["tube_distributed_force"] = _wrap(lambda: gravity_force(robot, acceleration), where,
                                                 f"{key}.gravity")
    return _wrap(lambda: Loads(**kwargs), where, key)


def _gravity_of(table, where: str, key: str) -> np.ndarray | None:
    """The gravity acceleration (3,) m/s^2 of a load set's `gravity` key, or None (absent or false)."""
    if "gravity" not in table:
        return None
    value = table["gravity"]
    if value is True:
        return np.array([0.0, 0.0, -STANDARD_GRAVITY])
    if value is False:
        return None
    if not isinstance(value, list):
        raise RobotFileError(f"{where}: {key}.gravity: must be true, false or a list of 3 numbers "
                             f"[gx, gy, gz] in m/s^2 (got {value!r})")
    return _array(table, "gravity", where, key, (3,))


# ------------------------------------------------------------------------------------------- writing

def save_robot(
    robot: Robot,
    path: str | os.PathLike,
    *,
    joints: Mapping[str, Joints] | None = None,
    loads: Mapping[str, Loads] | None = None,
    name: str | None = None,
    description: str = "",
    tube_names: Sequence[str] | None = None,
) -> None:
    """Write `robot` (and optional named joint and load sets) to a TOML robot file that `load_robot` reads
    back to the same arrays.

    **Arguments:**
    - `robot`: a `ctr.Robot`. Tubes are written with their stiffness (EI, GJ in N m^2), diameters when
      known, linear density when > 0, and their precurvature as `curved_length` + `curvature` when it has
      that form, else as sections.
    - `path`: the file to write (overwritten).
    - `joints`, `loads`: `{name: ctr.Joints}` and `{name: ctr.Loads}` without batch dimensions; names are
      TOML keys. Rotations are written in rad (exact round trip) with the degrees in a comment; a
      `tube_distributed_force` (e.g. from `ctr.gravity_force`) is written as its (N, 3) array.
    - `name`, `description`, `tube_names`: free text (default name: the file's stem; default tube names:
      each tube's `Tube.name`; unnamed tubes of a robot without names are written without a name).
    """
    path = Path(path)
    text = robot_to_toml(robot, joints=joints, loads=loads, name=path.stem if name is None else name,
                         description=description, tube_names=tube_names)
    path.write_text(text, encoding="utf-8")


def robot_to_toml(
    robot: Robot,
    *,
    joints: Mapping[str, Joints] | None = None,
    loads: Mapping[str, Loads] | None = None,
    name: str = "robot",
    description: str = "",
    tube_names: Sequence[str] | None = None,
) -> str:
    """The TOML text `save_robot` writes (see there)."""
    if not isinstance(robot, Robot):
        raise TypeError(f"save_robot: robot: expected a ctr.Robot, got {type(robot).__name__}")
    named = bool(tube_names) or any(t.name is not None for t in robot.tubes)
    tube_names = tuple(tube_names) if tube_names else robot.tube_names  # Tube.name, else tube{i}
    if len(tube_names) != robot.num_tubes:
        raise ValueError(f"save_robot: tube_names: expected {robot.num_tubes} names, got {len(tube_names)}")
    lines = ["# ctr_jax robot file: SI units (m, rad, N, N m, N m^2, 1/m, kg/m); tubes outermost first.",
             f"name = {_toml_string(name)}"]
    if description:
        lines.append(f"description = {_toml_string(description)}")
    for tube, tube_name in zip(robot.tubes, tube_names):
        lines += ["", "[[tubes]]"] + ([f"name = {_toml_string(tube_name)}"] if named else [])
        lines += [_assignment(k, v) for k, v in _tube_fields(tube)]
    for set_name, joint_set in (joints or {}).items():
        if not isinstance(joint_set, Joints):
            raise TypeError(f"save_robot: joints[{set_name!r}]: expected a ctr.Joints, got "
                            f"{type(joint_set).__name__}")
        if joint_set.translation.shape != (robot.num_tubes,):
            raise ValueError(f"save_robot: joints[{set_name!r}]: expected arrays of shape "
                             f"({robot.num_tubes},) (no batch dimensions), got {joint_set.translation.shape}")
        rotation = np.asarray(joint_set.rotation)
        degrees = ", ".join(f"{d:.6g}" for d in np.rad2deg(rotation))
        lines += ["", f"[joints.{_toml_key(set_name)}]", _assignment("translation", joint_set.translation),
                  _assignment("rotation", rotation, f"rad ({degrees} deg)")]
    for set_name, load_set in (loads or {}).items():
        lines += ["", f"[loads.{_toml_key(set_name)}]"]
        lines += [_assignment(k, v) for k, v in _load_fields(load_set, set_name, robot.num_tubes)]
    return "\n".join(lines) + "\n"


def _tube_fields(tube: Tube) -> list[tuple[str, np.ndarray]]:
    fields = [("length", np.asarray(tube.length))]
    starts, curvatures = np.asarray(tube.section_starts), np.asarray(tube.section_curvatures)
    length = fields[0][1]
    simple = (starts.shape == (2,) and starts[0] == 0 and not np.any(curvatures[0]) and curvatures[1, 1] == 0
              and length - (length - starts[1]) == starts[1])  # curved_length reproduces the start exactly
    if simple:
        fields += [("curved_length", _short_curved_length(length, starts[1])),
                   ("curvature", curvatures[1, 0])]
    elif starts.shape != (1,) or np.any(curvatures):
        fields += [("section_starts", starts), ("section_curvatures", curvatures)]
    fields += [("bending_stiffness", np.asarray(tube.bending_stiffness)),
               ("torsional_stiffness", np.asarray(tube.torsional_stiffness))]
    for name in ("outer_diameter", "inner_diameter"):
        value = np.asarray(getattr(tube, name))
        if not np.isnan(value):
            fields.append((name, value))
    if np.asarray(tube.linear_density) > 0:
        fields.append(("linear_density", np.asarray(tube.linear_density)))
    return fields


def _short_curved_length(length: np.ndarray, start: np.ndarray) -> np.ndarray:
    """A short decimal curved length c with length - c == start exactly (0.05, not 0.05000000000000002)."""
    exact = length - start
    for digits in (6, 9, 12, 15):
        candidate = np.asarray(float(f"{float(exact):.{digits}g}"), exact.dtype)
        if length - candidate == start:
            return candidate
    return exact


def _load_fields(loads: Loads, set_name: str, num_tubes: int) -> list[tuple[str, np.ndarray]]:
    if not isinstance(loads, Loads):
        raise TypeError(f"save_robot: loads[{set_name!r}]: expected a ctr.Loads, got {type(loads).__name__}")
    if loads.tip_force.shape != (3,):
        raise ValueError(f"save_robot: loads[{set_name!r}]: batch dimensions cannot be saved "
                         f"(tip_force has shape {loads.tip_force.shape})")
    fields = [(name, np.asarray(getattr(loads, name))) for name in _LOAD_VECTORS
              if np.any(np.asarray(getattr(loads, name)))]
    if loads.num_point_forces:
        fields += [("point_force_positions", np.asarray(loads.point_force_positions)),
                   ("point_forces", np.asarray(loads.point_forces))]
    if loads.tube_distributed_force is not None:
        force = np.asarray(loads.tube_distributed_force)
        if force.shape != (num_tubes, 3):
            raise ValueError(f"save_robot: loads[{set_name!r}].tube_distributed_force: expected shape "
                             f"({num_tubes}, 3), got {force.shape}")
        fields.append(("tube_distributed_force", force))
    return fields


def _assignment(key: str, value, unit: str | None = None) -> str:
    unit = _UNITS.get(key) if unit is None else unit
    text = f"{key} = {_toml_value(np.asarray(value))}"
    return f"{text}  # {unit}" if unit else text


def _toml_value(array: np.ndarray) -> str:
    if array.ndim == 0:
        return _toml_float(array)
    return "[" + ", ".join(_toml_value(item) for item in array) + "]"


def _toml_float(value: np.ndarray) -> str:
    """Shortest text that reads back to the same value in its own precision (float32 or float64)."""
    text = repr(float(value)) if value.dtype == np.float64 else str(np.float32(value))
    if not math.isfinite(float(text)):
        raise ValueError(f"save_robot: cannot write the non-finite value {text}")
    return text


def _toml_key(key: str) -> str:
    if key and all(c.isascii() and (c.isalnum() or c in "_-") for c in key):
        return key
    return _toml_string(key)


def _toml_string(text: str) -> str:
    if not isinstance(text, str):
        raise TypeError(f"save_robot: expected a string, got {text!r}")
    # a JSON string is a TOML basic string, once DEL (which TOML requires escaped) is escaped too
    return json.dumps(text, ensure_ascii=False).replace("\x7f", "\\u007f")

