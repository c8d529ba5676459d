"""Design files: a `DesignTask` in TOML plus a `[design]` table that names the robot to start from and
what may change, read by `ctr-jax design`.

```toml
targets = [[0.01, 0.0, 0.09], [0.0, 0.01, 0.1]]   # the task's keys (see DesignTask.from_toml)
translation_min = [-0.05, -0.08]
translation_max = [0.0, 0.0]

[design]
robot = "nitinol3"                 # a preset name, or a robot file (relative to this file)
free = ["curvature", "curved_length[1]"]
maximise = "curved_length[1]"      # optional (or minimise = ...)
clearance = 0.0001                 # m, optional
min_wall = 0.0001                  # m, optional
youngs_modulus = 55e9              # Pa, optional: the material of every tube
poisson_ratio = 0.33
max_strain = 0.06
[design.bounds]                    # (lower, upper) of every free parameter
curvature = [2.0, 30.0]
"curved_length[1]" = [0.02, 0.08]
```
"""

from __future__ import annotations

import tomllib
from pathlib import Path

import equinox as eqx

from .._io._robot_file import list_presets, load_robot
from .._robot import Robot
from ._space import Material
from ._task import DesignTask

_KEYS = {"robot", "free", "bounds", "maximise", "minimise", "clearance", "min_wall", "youngs_modulus",
         "poisson_ratio", "max_strain"}


class DesignFile(eqx.Module):
    """A design file read: the starting `robot`, the `task`, and the keyword arguments of `ctr.design`
    (`options`: free, bounds, maximise / minimise, materials, clearance, min_wall)."""

    robot: Robot
    task: DesignTask
    options: dict
    robot_name: str = eqx.field(static=True)


def load_design_file(path) -> DesignFile:
    """Read a design file (see the module docstring); errors name the file and the key."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as error:
        raise ValueError(f"{path}: not valid TOML: {error}") from error
    table = data.get("design")
    if not isinstance(table, dict):
        raise ValueError(f"{path}: missing the [design] table (robot, free, bounds)")
    unknown = sorted(set(table) - _KEYS)
    if unknown:
        raise ValueError(f"{path}: [design]: unknown key(s) {unknown}; expected some of {sorted(_KEYS)}")
    for key in ("robot", "free", "bounds"):
        if key not in table:
            raise ValueError(f"{path}: [design]: missing key {key!r}")
    name = str(table["robot"])
    robot_path = (path.parent / name) if not Path(name).is_absolute() else Path(name)
    if name in list_presets() and not robot_path.is_file():
        robot = load_robot(name)
    elif robot_path.is_file():
        robot = load_robot(robot_path)
    else:
        raise ValueError(f"{path}: [design].robot: {name!r} is neither a preset ({', '.join(list_presets())}) nor a "
                         "robot file")
    material = {k: float(table[k]) for k in ("youngs_modulus", "poisson_ratio", "max_strain") if k in table}
    options = {"free": list(table["free"]), "bounds": {k: tuple(v) for k, v in dict(table["bounds"]).items()},
               "materials": Material(**material)}
    for key in ("maximise", "minimise", "clearance", "min_wall"):
        if key in table:
            options[key] = table[key]
    return DesignFile(robot=robot, task=DesignTask.from_toml(path), options=options, robot_name=name)
