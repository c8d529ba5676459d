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
from collections.abc import Mapping, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._robot import Robot
from .._validation import split_parameter_name, tube_groups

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


class ParameterMap(eqx.Module):
    """The traced half of a `DesignSpace`: how a parameter vector x (P,) sets the tubes, as arrays only,
    so that designs with other free parameters of the same count share one compiled model.

    `masks` (5, P, N): masks[k, p, i] = 1 where x[p] sets `DESIGN_PARAMETERS[k]` of tube i. Materials
    per tube: `youngs_modulus` (N,) Pa, `poisson_ratio` (N,), `max_strain` (N,); `clearance`, `min_wall` m.
    """

    masks: jax.Array
    youngs_modulus: jax.Array
    poisson_ratio: jax.Array
    max_strain: jax.Array
    clearance: jax.Array
    min_wall: jax.Array
    # per tube: whether the starting robot gives its (outer, inner) diameter (which constraints apply)
    known_diameters: tuple[tuple[bool, bool], ...] = eqx.field(static=True)

    def robot(self, x, base: Robot) -> Robot:
        """`base` with the free parameters set to `x` (P,) (traceable)."""
        x = jnp.asarray(x)
        assigned = jnp.einsum("p,kpn->kn", x, self.masks.astype(x.dtype))
        free = jnp.any(self.masks > 0, axis=1)  # (5, N)
        index = {kind: k for k, kind in enumerate(DESIGN_PARAMETERS)}
        tubes = []
        for i, tube in enumerate(base.tubes):
            def pick(kind, default):
                return jnp.where(free[index[kind], i], assigned[index[kind], i], default)

            length = pick("length", tube.length)
            # a free length moves the profile with the distal end (the curved length kept)
            starts = tube.section_starts.at[1:].add(length - tube.length)
            curved = pick("curved_length", tube.length - tube.section_starts[-1])
            starts = jnp.where(free[index["curved_length"], i], starts.at[-1].set(length - curved), starts)
            curvatures = tube.section_curvatures.at[-1, 0].set(pick("curvature", tube.section_curvatures[-1, 0]))
            od, id_ = pick("outer_diameter", tube.outer_diameter), pick("inner_diameter", tube.inner_diameter)
            from_geometry = free[index["outer_diameter"], i] | free[index["inner_diameter"], i]
            second_moment = jnp.pi * (jnp.where(from_geometry, od, 1.0)**4 - jnp.where(from_geometry, id_, 0.5)**4) / 64
            ei = jnp.where(from_geometry, self.youngs_modulus[i] * second_moment, tube.bending_stiffness)
            gj = jnp.where(from_geometry, self.youngs_modulus[i] / (1 + self.poisson_ratio[i]) * second_moment,
                           tube.torsional_stiffness)
            tubes.append(eqx.tree_at(
                lambda t: (t.length, t.section_starts, t.section_curvatures, t.outer_diameter, t.inner_diameter,
                           t.bending_stiffness, t.torsional_stiffness),
                tube, (length, starts, curvatures, od, id_, ei, gj)))
        return Robot(tubes)

    def constraint_names(self) -> tuple[str, ...]:
        names = []
        n = len(self.known_diameters)
        for i, (outer, inner) in enumerate(self.known_diameters):
            names += [f"strain[{i}]"] * outer + [f"wall[{i}]"] * (outer and inner)
            names += [f"curved_length_within_length[{i}]", f"curved_length_positive[{i}]"]
        names += [f"nesting[{i},{i + 1}]" for i in range(n - 1)
                  if self.known_diameters[i][1] and self.known_diameters[i + 1][0]]
        return tuple(names)

    def constraints(self, robot: Robot):
        """Manufacturing constraints g <= 0 of `robot` (traceable; order: `constraint_names`), scaled so that
        1 is about a unit violation (strain in % of the limit, lengths in 0.1 mm)."""
        values = []
        n = robot.num_tubes
        for i, tube in enumerate(robot.tubes):
            od, id_ = tube.outer_diameter, tube.inner_diameter
            outer, inner = self.known_diameters[i]
            if outer:
                squared = jnp.sum(tube.section_curvatures**2, axis=1)  # |kappa| with a finite derivative at 0
                kappa = jnp.max(jnp.where(squared > 0, jnp.sqrt(jnp.where(squared > 0, squared, 1.0)), 0.0))
                values.append(100 * (kappa * od / 2 - self.max_strain[i]) / self.max_strain[i])
                if inner:
                    values.append((self.min_wall - (od - id_) / 2) / 1e-4)
            # the curved part starts within the tube: 0 <= L - L_c <= L
            values.append(-tube.section_starts[-1] / 1e-4)
            values.append((tube.section_starts[-1] - tube.length) / 1e-4)
        for i in range(n - 1):
            if self.known_diameters[i][1] and self.known_diameters[i + 1][0]:
                values.append((robot.tubes[i + 1].outer_diameter + self.clearance - robot.tubes[i].inner_diameter)
                              / 1e-4)
        return jnp.stack(values)


class DesignSpace(eqx.Module):
    """The free parameters of a design, in vector order, with their bounds (see the module docstring).

    `entries[k] = (kind, tubes)`; `lower`, `upper` (P,) in the parameter's unit; `start` (P,) the starting
    robot's values; `map`: the `ParameterMap` that builds the robot from a parameter vector.
    """

    entries: tuple[tuple[str, tuple[int, ...]], ...] = eqx.field(static=True)
    lower: np.ndarray
    upper: np.ndarray
    start: np.ndarray
    map: ParameterMap

    @property
    def size(self) -> int:
        return len(self.entries)

    def names(self) -> tuple[str, ...]:
        return tuple(f"{kind}[{','.join(map(str, tubes))}]" for kind, tubes in self.entries)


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
        kind, index = split_parameter_name(item)
        kind = str(item) if kind is None else kind
        if kind not in DESIGN_PARAMETERS:
            close = difflib.get_close_matches(kind, DESIGN_PARAMETERS, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise ValueError(f"free: unknown parameter {item!r}{hint}; expected one of {DESIGN_PARAMETERS}, "
                             "optionally with tube indices, e.g. 'curvature[1]', 'curved_length[0,1]'")
        for tubes in tube_groups(index, n, "free", item):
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
            raise ValueError(f"bounds: no bounds for the free parameter {item!r} "
                             f"(give bounds[{item!r}] = (lower, upper))")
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
    known = tuple((bool(np.isfinite(np.asarray(t.outer_diameter))), bool(np.isfinite(np.asarray(t.inner_diameter))))
                  for t in robot.tubes)
    masks = np.zeros((len(DESIGN_PARAMETERS), len(entries), n))
    for p, (kind, tubes, _) in enumerate(entries):
        masks[DESIGN_PARAMETERS.index(kind), p, list(tubes)] = 1.0
    parameter_map = ParameterMap(
        masks=jnp.asarray(masks), youngs_modulus=jnp.asarray([m.youngs_modulus for m in materials], float),
        poisson_ratio=jnp.asarray([m.poisson_ratio for m in materials], float),
        max_strain=jnp.asarray([m.max_strain for m in materials], float), clearance=jnp.asarray(float(clearance)),
        min_wall=jnp.asarray(float(min_wall)), known_diameters=known)
    return DesignSpace(entries=tuple((kind, tubes) for kind, tubes, _ in entries), lower=np.array(lower),
                       upper=np.array(upper), start=np.array(start), map=parameter_map)
