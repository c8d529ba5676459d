"""The robot model: tubes (geometry, stiffness, precurvature profile) and their nesting.

Units: m, N m^2 (stiffness), 1/m (curvature), kg/m (linear density). Tube order: outermost first.
"""

from __future__ import annotations

import copy
import math

import equinox as eqx
import numpy as np
from jaxtyping import Array, Float

from ._validation import as_float_array, from_host, is_concrete, namespace, on_host, require, require_finite


class Tube(eqx.Module):
    """One superelastic tube: a straight proximal part and piecewise-constant precurvature.

    The precurvature profile is a list of sections along the tube, measured from its proximal end:
    section `j` starts at `section_starts[j]` (m) and has the curvature vector
    `(section_curvatures[j, 0], section_curvatures[j, 1], 0)` (1/m) in the tube's own material
    frame. The usual tube, `Tube(length, curved_length, curvature, ...)`, has two sections: straight
    from 0, then curved about its x axis from `length - curved_length` to the distal end.

    **Fields:**
    - `length`: total length L (m), > 0.
    - `section_starts`: (S,) ascending, first 0, last <= L (m).
    - `section_curvatures`: (S, 2) precurvature (kappa_x, kappa_y) of each section (1/m).
    - `bending_stiffness`: EI (N m^2), > 0. `torsional_stiffness`: GJ (N m^2), > 0.
    - `outer_diameter`, `inner_diameter`: m, NaN when unknown (used for nesting checks and weight).
    - `linear_density`: mass per unit length (kg/m), >= 0; only gravity loads use it.
    - `name`: optional label (a string, or None), static: shown by `print`, written to robot files.
      Robot files pass their tube names through. Part of the pytree structure (like any static field):
      robots that differ only in names compile separately under `jax.jit`.

    `print(tube)` shows a one-line summary in mm, 1/m and N m^2.
    """

    length: Float[Array, ""]
    section_starts: Float[Array, " S"]
    section_curvatures: Float[Array, "S 2"]
    bending_stiffness: Float[Array, ""]
    torsional_stiffness: Float[Array, ""]
    outer_diameter: Float[Array, ""]
    inner_diameter: Float[Array, ""]
    linear_density: Float[Array, ""]
    name: str | None = eqx.field(static=True, default=None)

    def __init__(
        self,
        length,
        curved_length,
        curvature,
        bending_stiffness,
        torsional_stiffness,
        *,
        outer_diameter=math.nan,
        inner_diameter=math.nan,
        linear_density=0.0,
        name=None,
    ):
        if name is not None and not isinstance(name, str):
            raise TypeError(f"Tube.name: expected a string or None, got {name!r}")
        self.name = name
        length = as_float_array(length, "Tube.length", ())
        curved_length = as_float_array(curved_length, "Tube.curved_length", ())
        curvature = as_float_array(curvature, "Tube.curvature", ())
        # check the length first: the curved-length checks below compare against it, and would
        # otherwise blame Tube.curved_length for a NaN or non-positive length
        require_finite(length, "Tube.length")
        require(on_host(length) > 0, "Tube.length", "must be > 0 m", length)
        require_finite(curved_length, "Tube.curved_length")
        require_finite(curvature, "Tube.curvature")
        require(on_host(curved_length) >= 0, "Tube.curved_length", "must be >= 0", curved_length)
        require(on_host(curved_length) <= on_host(length), "Tube.curved_length",
                "must not exceed Tube.length (the curved part is part of the tube)", curved_length)
        self.length = length
        # the two sections: straight from 0, curved about x from L - L_c (built in NumPy when concrete)
        xp = namespace(length, curved_length, curvature)
        length_, curved_length_, curvature_ = (xp.asarray(v) for v in (length, curved_length, curvature))
        zero = xp.zeros_like(length_)
        self.section_starts = from_host(xp.stack([zero, length_ - curved_length_]))
        self.section_curvatures = from_host(xp.stack([xp.stack([zero, zero]), xp.stack([curvature_, zero])]))
        self.bending_stiffness = as_float_array(bending_stiffness, "Tube.bending_stiffness", ())
        self.torsional_stiffness = as_float_array(torsional_stiffness, "Tube.torsional_stiffness", ())
        self.outer_diameter = as_float_array(outer_diameter, "Tube.outer_diameter", ())
        self.inner_diameter = as_float_array(inner_diameter, "Tube.inner_diameter", ())
        self.linear_density = as_float_array(linear_density, "Tube.linear_density", ())

    def __check_init__(self):
        for name in ("length", "bending_stiffness", "torsional_stiffness", "section_curvatures",
                     "section_starts", "linear_density"):
            require_finite(getattr(self, name), f"Tube.{name}")
        length = on_host(self.length)
        require(length > 0, "Tube.length", "must be > 0 m", self.length)
        require(on_host(self.bending_stiffness) > 0, "Tube.bending_stiffness", "must be > 0 N m^2",
                self.bending_stiffness)
        require(on_host(self.torsional_stiffness) > 0, "Tube.torsional_stiffness", "must be > 0 N m^2",
                self.torsional_stiffness)
        require(on_host(self.linear_density) >= 0, "Tube.linear_density", "must be >= 0 kg/m",
                self.linear_density)
        starts = on_host(self.section_starts)
        if starts.ndim != 1 or starts.shape[0] < 1:
            raise ValueError(f"Tube.section_starts: expected shape (S,) with S >= 1, got {starts.shape}")
        if self.section_curvatures.shape != (starts.shape[0], 2):
            raise ValueError(
                f"Tube.section_curvatures: expected shape ({starts.shape[0]}, 2), "
                f"got {self.section_curvatures.shape}"
            )
        xp = namespace(starts)
        require(starts[0] == 0, "Tube.section_starts", "the first section must start at 0", starts)
        require(xp.all(xp.diff(starts) >= 0), "Tube.section_starts", "must be ascending", starts)
        require(starts[-1] <= length, "Tube.section_starts",
                "must lie within the tube (<= Tube.length)", starts)
        if is_concrete(self.outer_diameter, self.inner_diameter):
            od, id_ = np.asarray(self.outer_diameter), np.asarray(self.inner_diameter)
            if not np.isnan(od):
                require(od > 0, "Tube.outer_diameter", "must be > 0 m", od)
            if not np.isnan(id_):
                require(id_ >= 0, "Tube.inner_diameter", "must be >= 0 m", id_)
            if not (np.isnan(od) or np.isnan(id_)):
                require(id_ < od, "Tube.inner_diameter", "must be smaller than Tube.outer_diameter",
                        id_)

    @classmethod
    def from_sections(
        cls,
        length,
        section_starts,
        section_curvatures,
        bending_stiffness,
        torsional_stiffness,
        **kwargs,
    ) -> Tube:
        """A tube with a general piecewise-constant precurvature profile (see the class docstring).

        `section_starts` (S,) in m from the proximal end, first 0; `section_curvatures` (S, 2) in 1/m.
        """
        tube = cls(length, 0.0, 0.0, bending_stiffness, torsional_stiffness, **kwargs)
        starts = as_float_array(section_starts, "Tube.section_starts")
        curvatures = as_float_array(section_curvatures, "Tube.section_curvatures")
        tube = eqx.tree_at(lambda t: (t.section_starts, t.section_curvatures), tube,
                           (starts, curvatures))
        tube.__check_init__()
        return tube

    @classmethod
    def from_geometry(
        cls,
        length,
        curved_length,
        curvature,
        outer_diameter,
        inner_diameter,
        youngs_modulus,
        *,
        shear_modulus=None,
        poisson_ratio=None,
        density=0.0,
        name=None,
    ) -> Tube:
        """A tube from its cross-section and material: EI = E I, GJ = G J with
        I = pi (D^4 - d^4) / 64, J = 2 I, and G = E / (2 (1 + nu)) when `poisson_ratio` is given.

        Diameters in m, moduli in Pa, density in kg/m^3 (mass per length = density * area).
        Give exactly one of `shear_modulus` and `poisson_ratio`.
        """
        if (shear_modulus is None) == (poisson_ratio is None):
            raise ValueError(
                "Tube.from_geometry: give exactly one of shear_modulus and poisson_ratio"
            )
        # concrete values: the arithmetic below in NumPy (see `_validation.on_host`)
        od = on_host(as_float_array(outer_diameter, "Tube.outer_diameter", ()))
        id_ = on_host(as_float_array(inner_diameter, "Tube.inner_diameter", ()))
        e = on_host(as_float_array(youngs_modulus, "Tube.youngs_modulus", ()))
        require(e > 0, "Tube.youngs_modulus", "must be > 0 Pa", e)
        require(od > 0, "Tube.outer_diameter", "must be > 0 m", od)
        require((id_ >= 0) & (id_ < od), "Tube.inner_diameter",
                "must satisfy 0 <= inner_diameter < outer_diameter", id_)
        if shear_modulus is not None:
            g = on_host(as_float_array(shear_modulus, "Tube.shear_modulus", ()))
            require(g > 0, "Tube.shear_modulus", "must be > 0 Pa", g)
        else:
            nu = on_host(as_float_array(poisson_ratio, "Tube.poisson_ratio", ()))
            require((nu > -1) & (nu < 0.5), "Tube.poisson_ratio", "must lie in (-1, 0.5)", nu)
            g = e / (2 * (1 + nu))
        second_moment = math.pi * (od**4 - id_**4) / 64
        area = math.pi * (od**2 - id_**2) / 4
        rho = on_host(as_float_array(density, "Tube.density", ()))
        require(rho >= 0, "Tube.density", "must be >= 0 kg/m^3", rho)
        return cls(
            length,
            curved_length,
            curvature,
            e * second_moment,
            g * 2 * second_moment,
            outer_diameter=od,
            inner_diameter=id_,
            linear_density=rho * area,
            name=name,
        )

    @property
    def curvature(self) -> Float[Array, ""]:
        """Precurvature of the curved part (1/m, about the tube's x axis) of the usual two-section tube
        `Tube(length, curved_length, curvature, ...)`. A general profile (`Tube.from_sections`) raises
        ValueError: read `section_curvatures` there."""
        self._require_usual_profile("curvature")
        return self.section_curvatures[-1, 0]

    @property
    def curved_length(self) -> Float[Array, ""]:
        """Length of the curved distal part (m) of the usual two-section tube; see `curvature`."""
        self._require_usual_profile("curved_length")
        return self.length - self.section_starts[-1]

    def _require_usual_profile(self, attribute: str) -> None:
        """Raise unless the profile is 'straight, then curved about x' (checked on concrete values)."""
        usual = self.section_starts.shape == (2,)
        if usual and is_concrete(self.section_curvatures):
            curvatures = np.asarray(self.section_curvatures)
            usual = bool(np.all(curvatures[0] == 0) and curvatures[1, 1] == 0)
        if not usual:
            raise ValueError(
                f"Tube.{attribute}: this tube has a general precurvature profile "
                f"({self.section_starts.shape[0]} sections, see Tube.from_sections); read "
                "Tube.section_starts and Tube.section_curvatures instead"
            )

    def with_name(self, name: str | None) -> Tube:
        """A copy of this tube with another `name` (the arrays are shared)."""
        if name is not None and not isinstance(name, str):
            raise TypeError(f"Tube.name: expected a string or None, got {name!r}")
        tube = copy.copy(self)
        object.__setattr__(tube, "name", name)
        return tube

    def __repr__(self) -> str:
        if not is_concrete(self):
            return f"Tube(name={self.name!r}, traced)"
        row = _tube_row(self)
        label = f"{self.name!r}, " if self.name is not None else ""
        return (f"Tube({label}L = {row['L [mm]']} mm, precurvature {row['precurvature']}, EI = {row['EI [N m^2]']} "
                f"N m^2, GJ = {row['GJ [N m^2]']} N m^2, OD/ID = {row['OD/ID [mm]']} mm, "
                f"{row['mass [g/m]']} g/m)")

    __str__ = __repr__


class Robot(eqx.Module):
    """A concentric-tube robot: its tubes, outermost first.

    The model assumes the tubes are concentric and frictionless. Nesting rules checked here:
    each inner tube is at least as long as the tube around it (otherwise no joint values can put its
    distal end at or beyond the outer tube's), and, where diameters are known, an inner tube's outer
    diameter is below its outer tube's inner diameter.

    `print(robot)` shows one row per tube (lengths in mm, precurvature in 1/m, stiffness in N m^2).
    """

    tubes: tuple[Tube, ...]

    def __init__(self, tubes):
        tubes = tuple(tubes)
        if len(tubes) == 0:
            raise ValueError("Robot.tubes: need at least one tube")
        for index, tube in enumerate(tubes):
            if not isinstance(tube, Tube):
                raise TypeError(f"Robot.tubes[{index}]: expected a ctr.Tube, got {type(tube).__name__}")
        self.tubes = tubes

    def __check_init__(self):
        for i in range(len(self.tubes) - 1):
            outer, inner = self.tubes[i], self.tubes[i + 1]
            require(on_host(inner.length) >= on_host(outer.length), f"Robot.tubes[{i + 1}].length",
                    f"an inner tube must be at least as long as its outer tube tubes[{i}] "
                    f"({np.asarray(outer.length) if is_concrete(outer.length) else '?'} m)",
                    inner.length)
            if is_concrete(inner.outer_diameter, outer.inner_diameter):
                od, id_ = np.asarray(inner.outer_diameter), np.asarray(outer.inner_diameter)
                if not (np.isnan(od) or np.isnan(id_)):
                    require(od < id_, f"Robot.tubes[{i + 1}].outer_diameter",
                            f"must be below the inner diameter of its outer tube tubes[{i}] "
                            f"({id_} m)", od)

    @property
    def num_tubes(self) -> int:
        return len(self.tubes)

    @property
    def tube_names(self) -> tuple[str, ...]:
        """Each tube's `name`, or `tube{i}` where it has none."""
        return tuple(t.name if t.name is not None else f"tube{i}" for i, t in enumerate(self.tubes))

    def __repr__(self) -> str:
        return robot_summary(self)

    __str__ = __repr__

    def __rich__(self):
        """The same summary as a `rich` table (used by `rich.print`, rich consoles and IPython with rich)."""
        return robot_table(self)

    def _per_tube(self, field: str) -> Float[Array, " N"]:
        """One scalar field of every tube, stacked (in NumPy, then transferred, when concrete)."""
        values = [getattr(tube, field) for tube in self.tubes]
        return from_host(namespace(*values).stack(values))

    @property
    def lengths(self) -> Float[Array, " N"]:
        return self._per_tube("length")

    @property
    def bending_stiffness(self) -> Float[Array, " N"]:
        return self._per_tube("bending_stiffness")

    @property
    def torsional_stiffness(self) -> Float[Array, " N"]:
        return self._per_tube("torsional_stiffness")

    @property
    def linear_density(self) -> Float[Array, " N"]:
        return self._per_tube("linear_density")


# --------------------------------------------------------------------------------------- summaries

def describe_precurvature(tube: Tube) -> str:
    """The precurvature profile in words, e.g. `0-24 mm: straight; 24-84 mm: 16.67 1/m`, measured from
    the tube's proximal end (kappa_x; `(kappa_x, kappa_y)` where kappa_y is not 0)."""
    starts = np.asarray(tube.section_starts, float) * 1e3
    kappa = np.asarray(tube.section_curvatures, float)
    ends = np.append(starts[1:], float(tube.length) * 1e3)
    parts = []
    for start, end, (kx, ky) in zip(starts, ends, kappa):
        if end <= start:  # an empty section (e.g. a tube curved over its whole length)
            continue
        if kx == 0 and ky == 0:
            value = "straight"
        elif ky == 0:
            value = f"{kx:.4g} 1/m"
        else:
            value = f"({kx:.4g}, {ky:.4g}) 1/m"
        if parts and parts[-1][2] == value:  # merge equal neighbours
            parts[-1] = (parts[-1][0], end, value)
        else:
            parts.append((start, end, value))
    return "; ".join(f"{a:g}-{b:g} mm: {v}" for a, b, v in parts)


def _tube_row(tube: Tube) -> dict[str, str]:
    od, id_ = float(tube.outer_diameter) * 1e3, float(tube.inner_diameter) * 1e3
    return {
        "L [mm]": f"{float(tube.length) * 1e3:g}",
        "precurvature": describe_precurvature(tube),
        "EI [N m^2]": f"{float(tube.bending_stiffness):.4g}",
        "GJ [N m^2]": f"{float(tube.torsional_stiffness):.4g}",
        "OD/ID [mm]": "-" if math.isnan(od) else f"{od:g}/{'-' if math.isnan(id_) else f'{id_:g}'}",
        "mass [g/m]": f"{float(tube.linear_density) * 1e3:.4g}",
    }


def robot_summary(robot: Robot) -> str:
    """The text of `print(robot)`: one row per tube, outermost first, in mm, 1/m, N m^2 and g/m."""
    header = f"Robot: {robot.num_tubes} tube{'s' if robot.num_tubes != 1 else ''}, outermost first"
    if not is_concrete(robot):
        return header + " (traced values)"
    rows = [{"tube": name, **_tube_row(tube)} for name, tube in zip(robot.tube_names, robot.tubes)]
    columns = list(rows[0])
    widths = {c: max(len(c), *(len(r[c]) for r in rows)) for c in columns}
    lines = [header, "  " + "  ".join(c.ljust(widths[c]) for c in columns)]
    lines += ["  " + "  ".join(r[c].ljust(widths[c]) for c in columns) for r in rows]
    lines.append("  precurvature: from each tube's proximal end, kappa_x in its own material frame")
    return "\n".join(line.rstrip() for line in lines)


def robot_table(robot: Robot):
    """`robot_summary` as a `rich.table.Table` (one row per tube, units in the column headers)."""
    from rich import box
    from rich.markup import escape
    from rich.table import Table

    title = f"Robot: {robot.num_tubes} tube{'s' if robot.num_tubes != 1 else ''}, outermost first"
    if not is_concrete(robot):
        return Table(title=title + " (traced values)")
    rows = [{"tube": name, **_tube_row(tube)} for name, tube in zip(robot.tube_names, robot.tubes)]
    caption = "precurvature: from each tube's proximal end, kappa_x in its own material frame"
    table = Table(title=title, box=box.SIMPLE_HEAD, pad_edge=False, caption=caption)
    for column in rows[0]:  # units on a second header line, one precurvature section per line: fits 80 columns
        table.add_column(escape(column.replace(" [", "\n[")), justify="left" if column in ("tube", "precurvature")
                         else "right", no_wrap=True)
    for row in rows:
        table.add_row(*(escape(value.replace("; ", "\n")) for value in row.values()))
    return table
