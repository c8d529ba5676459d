"""What a design may change: the free tube parameters (`DesignSpace`), their bounds, the robot they
make, and the manufacturing constraints (recoverable strain, nesting with clearance, minimum wall).

Parameter names, as in `ctr.calibrate`: `"curvature[i]"` (1/m, the distal section's precurvature),
`"curved_length[i]"` (m), `"length[i]"` (m, the curved length kept), `"outer_diameter[i]"`,
`"inner_diameter[i]"` (m); `"name"` alone is every tube, `"name[i,j]"` one value shared by tubes i
and j. Where a diameter is free, the tube's stiffness follows its geometry and material:
EI = E pi (D^4 - d^4) / 64, GJ = E / (1 + nu) pi (D^4 - d^4) / 64.
"""

from __future__ import annotations

import difflib
import math
import re
from collections.abc import Mapping, Sequence

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from .._robot import Robot

#: Tube parameters `ctr.design` can change.
DESIGN_PARAMETERS = ("curvature", "curved_length", "length", "outer_diameter", "inner_diameter")
_DIAMETERS = ("outer_diameter", "inner_diameter")


class Material(eqx.Module):
    """A tube material: Young's modulus `youngs_modulus` (Pa), Poisson's ratio `poisson_ratio` and the
    recoverable strain `max_strain` of its precurved part (superelastic nitinol: about 0.06-0.08)."""

    youngs_modulus: float = 60e9
    poisson_ratio: float = 0.33
    max_strain: float = 0.06

    def __check_init__(self):
        if not (math.isfinite(self.youngs_modulus) and self.youngs_modulus > 0):
            raise ValueError(f"Material.youngs_modulus: expected a finite number > 0 Pa, got {self.youngs_modulus!r}")
        if not -1 < self.poisson_ratio < 0.5:
            raise ValueError(f"Material.poisson_ratio: expected a number in (-1, 0.5), got {self.poisson_ratio!r}")
        if not (math.isfinite(self.max_strain) and self.max_strain > 0):
            raise ValueError(f"Material.max_strain: expected a finite number > 0, got {self.max_strain!r}")


#: Superelastic nitinol (E 60 GPa, nu 0.33, 6 % recoverable strain).
NITINOL = Material()


def _value(robot: Robot, kind: str, tube: int) -> float:
    t = robot.tubes[tube]
    if kind == "curvature":
        return float(np.asarray(t.section_curvatures)[-1, 0])
    if kind == "curved_length":
        return float(np.asarray(t.length - t.section_starts[-1]))
    return float(np.asarray(getattr(t, kind)))


class DesignSpace(eqx.Module):
    """The free parameters of a design, in vector order, with their bounds (see the module docstring).

    `entries[k] = (kind, tubes)`; `lower`, `upper` (P,) in the parameter's unit; `start` (P,) the starting
    robot's values; `materials` one per tube; `clearance` (m) and `min_wall` (m) of the nesting rules.
    """

    entries: tuple[tuple[str, tuple[int, ...]], ...] = eqx.field(static=True)
    lower: np.ndarray
    upper: np.ndarray
    start: np.ndarray
    materials: tuple[Material, ...]
    clearance: float
    min_wall: float
    # per tube: whether the starting robot gives its (outer, inner) diameter (which constraints apply)
    known_diameters: tuple[tuple[bool, bool], ...] = eqx.field(static=True)

    @property
    def size(self) -> int:
        return len(self.entries)

    def names(self) -> tuple[str, ...]:
        return tuple(f"{kind}[{','.join(map(str, tubes))}]" for kind, tubes in self.entries)

    def robot(self, x, base: Robot) -> Robot:
        """`base` with the free parameters set to `x` (P,) (traceable)."""
        values = {(kind, tube): x[k] for k, (kind, tubes) in enumerate(self.entries) for tube in tubes}
        tubes = []
        for i, tube in enumerate(base.tubes):
            curved = values.get(("curved_length", i), tube.length - tube.section_starts[-1])
            length = values.get(("length", i), tube.length)
            curvatures = tube.section_curvatures
            if ("curvature", i) in values:
                curvatures = curvatures.at[-1, 0].set(values["curvature", i])
            new = eqx.tree_at(lambda t: (t.length, t.section_starts, t.section_curvatures), tube,
                              (length, tube.section_starts.at[-1].set(length - curved), curvatures))
            if any((kind, i) in values for kind in _DIAMETERS):
                od = values.get(("outer_diameter", i), tube.outer_diameter)
                id_ = values.get(("inner_diameter", i), tube.inner_diameter)
                material = self.materials[i]
                second_moment = jnp.pi * (od**4 - id_**4) / 64
                ei = material.youngs_modulus * second_moment
                gj = material.youngs_modulus / (1 + material.poisson_ratio) * second_moment
                new = eqx.tree_at(lambda t: (t.outer_diameter, t.inner_diameter, t.bending_stiffness,
                                             t.torsional_stiffness), new, (od, id_, ei, gj))
            tubes.append(new)
        return Robot(tubes)

    def constraints(self, robot: Robot):
        """Manufacturing constraints g <= 0 of `robot` (traceable), scaled so that 1 is about a unit
        violation (strain in % of the limit, lengths in 0.1 mm), and their names."""
        values, names = [], []
        n = robot.num_tubes
        for i, tube in enumerate(robot.tubes):
            od, id_ = tube.outer_diameter, tube.inner_diameter
            kappa = jnp.abs(tube.section_curvatures[-1, 0])
            if self.has_diameter(i, "outer_diameter"):
                limit = self.materials[i].max_strain
                values.append(100 * (kappa * od / 2 - limit) / limit)
                names.append(f"strain[{i}]")
                if self.has_diameter(i, "inner_diameter"):
                    values.append((self.min_wall - (od - id_) / 2) / 1e-4)
                    names.append(f"wall[{i}]")
            # the curved part starts within the tube: 0 <= L - L_c <= L
            values.append(-tube.section_starts[-1] / 1e-4)
            names.append(f"curved_length_within_length[{i}]")
            values.append((tube.section_starts[-1] - tube.length) / 1e-4)
            names.append(f"curved_length_positive[{i}]")
        for i in range(n - 1):
            if self.has_diameter(i, "inner_diameter") and self.has_diameter(i + 1, "outer_diameter"):
                values.append((robot.tubes[i + 1].outer_diameter + self.clearance - robot.tubes[i].inner_diameter)
                              / 1e-4)
                names.append(f"nesting[{i},{i + 1}]")
        return jnp.stack(values), tuple(names)

    def has_diameter(self, tube: int, kind: str) -> bool:
        """Whether the starting robot gives this diameter (the constraints on it apply)."""
        return self.known_diameters[tube][_DIAMETERS.index(kind)]


def design_space(robot: Robot, free: Sequence[str], bounds: Mapping[str, tuple[float, float]], *,
                 materials: Material | Sequence[Material] = NITINOL, clearance: float = 0.0,
                 min_wall: float = 0.1e-3) -> DesignSpace:
    """Parse `free` names and `bounds` (name -> (lower, upper), by the same names) into a `DesignSpace`;
    every error names the argument and the rule."""
    if isinstance(free, str):
        free = (free,)
    n = robot.num_tubes
    entries = []
    for item in free:
        match = re.fullmatch(r"\s*([a-z_]+)\s*(?:\[([\d\s,]+)\])?\s*", str(item))
        kind = match.group(1) if match else str(item)
        if kind not in DESIGN_PARAMETERS:
            close = difflib.get_close_matches(kind, DESIGN_PARAMETERS, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise ValueError(f"free: unknown parameter {item!r}{hint}; expected one of {DESIGN_PARAMETERS}, "
                             "optionally with tube indices, e.g. 'curvature[1]', 'curved_length[0,1]'")
        groups = ([(tube,) for tube in range(n)] if match.group(2) is None
                  else [tuple(int(i) for i in match.group(2).split(",") if i.strip())])
        for tubes in groups:
            if not tubes or not all(0 <= t < n for t in tubes) or len(set(tubes)) != len(tubes):
                raise ValueError(f"free: {item!r}: tube index out of range (or repeated) for a robot of {n} tubes")
            entries.append((kind, tubes, str(item).strip()))
    fitted = [(kind, t) for kind, tubes, _ in entries for t in tubes]
    if len(set(fitted)) != len(fitted):
        raise ValueError(f"free: a parameter is named twice in {tuple(free)}")
    for kind, tube in fitted:
        shape = robot.tubes[tube].section_starts.shape[0]
        if kind in ("curvature", "curved_length") and shape != 2:
            raise ValueError(f"free: {kind}[{tube}] needs a tube with one straight and one curved section")
        if kind in _DIAMETERS and any(np.isnan(np.asarray(getattr(robot.tubes[tube], d))) for d in _DIAMETERS):
            raise ValueError(f"free: {kind}[{tube}] needs the tube's outer and inner diameters")
    if isinstance(materials, Material):
        materials = (materials,) * n
    materials = tuple(materials)
    if len(materials) != n or not all(isinstance(m, Material) for m in materials):
        raise ValueError(f"materials: expected a ctr.Material or one per tube ({n})")
    for name, value in (("clearance", clearance), ("min_wall", min_wall)):
        if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
            raise ValueError(f"{name}: expected a finite number >= 0 m, got {value!r}")
    if not isinstance(bounds, Mapping):
        raise TypeError("bounds: expected a mapping from a free parameter's name to (lower, upper)")
    names = {item for _, _, item in entries}
    extra = sorted(set(bounds) - names)
    if extra:
        raise ValueError(f"bounds: {extra} are not free parameters (free: {sorted(names)})")
    lower, upper, start = [], [], []
    for kind, tubes, item in entries:
        if item not in bounds:
            raise ValueError(f"bounds: no bounds for the free parameter {item!r} (give bounds[{item!r}] = (lower, upper))")
        lo, hi = (float(v) for v in bounds[item])
        if not (math.isfinite(lo) and math.isfinite(hi)):
            raise ValueError(f"bounds[{item!r}]: expected finite numbers, got {bounds[item]!r}")
        if lo >= hi:
            raise ValueError(f"bounds[{item!r}]: lower {lo:g} must be below upper {hi:g} (bounds inverted)")
        if kind != "curvature" and lo <= 0:
            raise ValueError(f"bounds[{item!r}]: a length or diameter must be > 0 m, got lower {lo:g}")
        value = float(np.mean([_value(robot, kind, t) for t in tubes]))
        lower.append(lo)
        upper.append(hi)
        start.append(float(np.clip(value, lo, hi)))
    known = tuple((not np.isnan(np.asarray(t.outer_diameter)), not np.isnan(np.asarray(t.inner_diameter)))
                  for t in robot.tubes)
    return DesignSpace(entries=tuple((kind, tubes) for kind, tubes, _ in entries), lower=np.array(lower),
                       upper=np.array(upper), start=np.array(start), materials=materials,
                       clearance=float(clearance), min_wall=float(min_wall), known_diameters=known)
