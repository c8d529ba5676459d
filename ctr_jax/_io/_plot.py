"""Figures of equilibria and sweeps (matplotlib): 3-D backbones, tube angles and torsion, workspace clouds.

Every function returns a `matplotlib.figure.Figure` built without pyplot (so it works headless, under the
Agg backend, and never opens a window); save it with `fig.savefig(path)` or `save_figure(fig, path)`.
Lengths are drawn in mm and angles in degrees; the data stay in SI units.
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import jax
import numpy as np
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from .._equilibrium import Equilibrium
from .._loads import Loads
from .._robot import Robot

__all__ = ["plot_backbone", "plot_design", "plot_snap_risk", "plot_sweep", "plot_tube_profiles", "plot_workspace",
           "save_figure",
           "unbatch"]

_TUBE_STYLES = ("-", "--", ":", "-.")
_GROUP_MARKERS = ("o", "^", "s", "D", "v", "P", "X", "*")
_MM = 1e3


def unbatch(equilibria: Equilibrium) -> list[Equilibrium]:
    """Split an `Equilibrium` with one leading batch dimension (from `jax.vmap`) into a list."""
    shape = np.shape(equilibria.tip_position)
    if len(shape) != 2:
        raise ValueError(f"unbatch: expected one batch dimension, tip_position (B, 3), got {shape}")
    size = shape[0]
    return [jax.tree_util.tree_map(lambda x, i=i: x[i], equilibria) for i in range(size)]


def save_figure(fig: Figure, path: str | os.PathLike, *, dpi: int = 150) -> None:
    """Write `fig` to `path` (the format follows the suffix: .png, .pdf, .svg, ...)."""
    fig.savefig(path, dpi=dpi)


def _as_list(equilibria) -> list[Equilibrium]:
    if isinstance(equilibria, Equilibrium):
        return unbatch(equilibria) if np.ndim(equilibria.tip_position) == 2 else [equilibria]
    equilibria = list(equilibria)
    for index, eq in enumerate(equilibria):
        if not isinstance(eq, Equilibrium):
            raise TypeError(f"equilibria[{index}]: expected a ctr.Equilibrium, got {type(eq).__name__}")
        if np.ndim(eq.tip_position) != 1:
            raise ValueError(f"equilibria[{index}]: expected an unbatched Equilibrium (split a batch with "
                             "unbatch)")
    if not equilibria:
        raise ValueError("equilibria: need at least one Equilibrium")
    return equilibria


def _check_backbone(eq: Equilibrium, index: int) -> None:
    if np.shape(eq.arc_length)[0] < 2:
        raise ValueError(f"equilibria[{index}]: only the tip was sampled; solve with samples='backbone' to "
                         "plot the backbone")


def _labels(labels, count: int, default: str) -> list[str]:
    if labels is None:
        return [default.format(i) for i in range(count)] if count > 1 else [""]
    labels = list(labels)
    if len(labels) != count:
        raise ValueError(f"labels: expected {count} labels, got {len(labels)}")
    return [str(label) for label in labels]


def _tube_names(tube_names, num_tubes: int) -> list[str]:
    if tube_names is None:
        if num_tubes == 1:
            return ["tube"]
        return ["outer tube"] + [f"tube {i}" for i in range(1, num_tubes - 1)] + ["inner tube"]
    names = list(tube_names)
    if len(names) != num_tubes:
        raise ValueError(f"tube_names: expected {num_tubes} names, got {len(names)}")
    return names


def _tube_widths(num_tubes: int) -> np.ndarray:
    """Line widths (points) of the tubes, outermost widest."""
    if num_tubes == 1:
        return np.array([5.0])
    return np.linspace(10.0, 3.0, num_tubes)


def _shade(color, amount: float):
    """`color` mixed with white (amount 0: unchanged, 1: white)."""
    from matplotlib.colors import to_rgb

    rgb = np.array(to_rgb(color))
    return tuple(rgb + (1.0 - rgb) * amount)


def _set_equal_3d(ax, points_mm: np.ndarray, zoom: float = 1.0) -> None:
    """Limits around the points with the same scale on x, y and z (so arcs look circular)."""
    low, high = points_mm.min(axis=0), points_mm.max(axis=0)
    span = max(float(np.max(high - low)), 1e-6)
    ranges = np.maximum(high - low, 0.25 * span) * 1.08
    centre = 0.5 * (low + high)
    ax.set_xlim(centre[0] - ranges[0] / 2, centre[0] + ranges[0] / 2)
    ax.set_ylim(centre[1] - ranges[1] / 2, centre[1] + ranges[1] / 2)
    ax.set_zlim(centre[2] - ranges[2] / 2, centre[2] + ranges[2] / 2)
    ax.set_box_aspect(tuple(ranges), zoom=zoom)
    # ticks in proportion to each axis's drawn length, so that a narrow axis (equal scales) does not
    # crowd its labels into each other
    from matplotlib.ticker import MaxNLocator

    largest = float(np.max(ranges))
    for axis, extent in zip((ax.xaxis, ax.yaxis, ax.zaxis), ranges):
        bins = int(np.clip(round(8 * extent / largest), 1, 8))
        axis.set_major_locator(MaxNLocator(nbins=bins, steps=[1, 2, 2.5, 5, 10], min_n_ticks=2))
    ax.tick_params(labelsize=8, pad=1)
    ax.tick_params(axis="z", pad=4)


def _label_3d(ax) -> None:
    ax.set_xlabel("x [mm]", labelpad=4)
    ax.set_ylabel("y [mm]", labelpad=4)
    ax.set_zlabel("z [mm]", labelpad=10)  # clear of the z tick labels


def _force_arrows(eq: Equilibrium, loads: Loads) -> list[tuple[np.ndarray, np.ndarray]]:
    """(point m, force N) of the tip force and the point forces of `loads`, world frame."""
    arrows = []
    tip_force = np.asarray(loads.tip_force, float)
    if np.any(tip_force):
        arrows.append((np.asarray(eq.tip_position, float), tip_force))
    s, positions = np.asarray(eq.arc_length, float), np.asarray(eq.positions, float)
    point_forces = zip(np.asarray(loads.point_force_positions, float), np.asarray(loads.point_forces, float))
    for at, force in point_forces:
        if np.any(force):
            point = np.array([np.interp(at, s, positions[:, k]) for k in range(3)])
            arrows.append((point, force))
    return arrows


def _prepare_equilibria(equilibria, labels, tube_names):
    """Checked list of equilibria, one label each, tube names, and the number of tubes."""
    equilibria = _as_list(equilibria)
    for index, eq in enumerate(equilibria):
        _check_backbone(eq, index)
    num_tubes = np.shape(equilibria[0].tube_present)[-1]
    return equilibria, _labels(labels, len(equilibria), "case {}"), _tube_names(tube_names, num_tubes), num_tubes


def plot_backbone(
    equilibria: Equilibrium | Sequence[Equilibrium],
    robot: Robot | None = None,
    *,
    loads: Loads | Sequence[Loads | None] | None = None,
    labels: Sequence[str] | None = None,
    tube_names: Sequence[str] | None = None,
    title: str | None = None,
    arrow_length: float | None = None,
    fig: Figure | None = None,
) -> Figure:
    """3-D backbone of one or more equilibria, each tube drawn over its own extent, with the load arrows.

    **Arguments:**
    - `equilibria`: an `Equilibrium` solved with `samples="backbone"` (a batched one is split), or a list.
    - `robot`: optional, unused by the drawing for now (kept so that calls read `plot_backbone(eq, robot)`).
    - `loads`: the `Loads` of each equilibrium (one for all, or one per equilibrium, None for none): its
      tip force and point forces (N, world) are drawn as arrows, the largest `arrow_length` long.
    - `labels`: one per equilibrium (e.g. the load case), shown in the legend.
    - `tube_names`: one per tube, outermost first (default "outer tube", ..., "inner tube").
    - `arrow_length`: drawn length of the largest force (m); default 20% of the robot's reach.

    Tube i is drawn where `eq.tube_present[:, i]` (s in [0, beta_i + L_i]), outermost widest; one
    equilibrium gets a colour per tube, several get a colour per equilibrium (lighter for outer tubes).
    Axes in mm with equal scales. **Returns:** the `Figure`.
    """
    equilibria, labels, names, num_tubes = _prepare_equilibria(equilibria, labels, tube_names)
    count = len(equilibria)
    widths = _tube_widths(num_tubes)
    if loads is None or isinstance(loads, Loads):
        loads = [loads] * count
    loads = list(loads)
    if len(loads) != count:
        raise ValueError(f"loads: expected {count} Loads (one per equilibrium), got {len(loads)}")

    fig = fig if fig is not None else Figure(figsize=(7.5, 7.5))
    ax = fig.add_axes((0.0, 0.0, 1.0, 0.95), projection="3d")
    cycle = [f"C{i}" for i in range(10)]
    points = [np.zeros((1, 3))]
    arrows = [(case, point, force) for case, (eq, case_loads) in enumerate(zip(equilibria, loads))
              if case_loads is not None for point, force in _force_arrows(eq, case_loads)]
    reach = max(float(np.max(np.linalg.norm(np.asarray(eq.positions), axis=1))) for eq in equilibria)
    arrow_length = 0.2 * reach if arrow_length is None else arrow_length
    largest = max((float(np.linalg.norm(force)) for _, _, force in arrows), default=1.0)

    legend = []
    for case, eq in enumerate(equilibria):
        positions = np.asarray(eq.positions, float) * _MM
        present = np.asarray(eq.tube_present, bool)
        points.append(positions)
        case_color = cycle[case % len(cycle)]
        for tube in range(num_tubes):
            if count == 1:
                color = cycle[tube % len(cycle)]
            else:
                color = _shade(case_color, 0.55 * (num_tubes - 1 - tube) / max(num_tubes - 1, 1))
            mask = present[:, tube]
            ax.plot(*positions[mask].T, color=color, lw=widths[tube], solid_capstyle="round",
                    label=names[tube] if count == 1 else None)
        if count > 1:
            legend.append(Line2D([], [], color=case_color, lw=3, label=labels[case]))
    ax.scatter([0], [0], [0], color="k", marker="s", s=30)
    ax.text(0, 0, 0, "  base (s = 0)", fontsize=8)
    for case, point, force in arrows:
        size = float(np.linalg.norm(force))
        vector = force / largest * arrow_length * _MM
        start = point * _MM
        color = "k" if count == 1 else cycle[case % len(cycle)]
        ax.quiver(*start, *vector, color=color, arrow_length_ratio=0.25, lw=1.8)
        ax.text(*(start + 1.15 * vector), f"{size:.3g} N", color=color, fontsize=8)
        points.append(np.stack([start, start + vector]))
    _set_equal_3d(ax, np.concatenate(points), zoom=0.8)
    _label_3d(ax)
    ax.view_init(elev=18, azim=-55)
    handles = ax.get_legend_handles_labels()[0] if count == 1 else legend + [
        Line2D([], [], color="0.45", lw=w, label=n) for n, w in zip(names, widths)]
    if arrows:
        handles.append(Line2D([], [], color="k", lw=1.8, marker=">", label="force (arrow length ~ |F|)"))
    ax.legend(handles=handles, loc="upper left", fontsize=8)
    if title is None:
        title = "Backbone" + (f": {labels[0]}" if count == 1 and labels[0] else "")
    ax.set_title(title)
    return fig


def plot_tube_profiles(
    equilibria: Equilibrium | Sequence[Equilibrium],
    *,
    labels: Sequence[str] | None = None,
    tube_names: Sequence[str] | None = None,
    title: str | None = None,
) -> Figure:
    """Each tube's material angle and torsion along the arc length (as Figs. 6-7 of Huang et al. 2017).

    **Arguments:**
    - `equilibria`: one `Equilibrium` (samples="backbone"), a batched one, or a list.
    - `labels`: one per equilibrium. Several equilibria get a colour each and the tubes a line style each
      (outermost solid); a single one gets a colour per tube.

    Top: `eq.tube_angles` (deg) vs `eq.arc_length` (mm), the tube's material angle about the tangent
    relative to the backbone's Bishop frame. Bottom: `eq.tube_torsion` u_z (1/m = rad/m). Each tube is
    drawn only where it is present. **Returns:** the `Figure`.
    """
    equilibria, labels, names, num_tubes = _prepare_equilibria(equilibria, labels, tube_names)
    count = len(equilibria)
    fig = Figure(figsize=(8.0, 6.5), layout="constrained")
    angle_ax, torsion_ax = fig.subplots(2, 1, sharex=True)
    for case, eq in enumerate(equilibria):
        s = np.asarray(eq.arc_length, float) * _MM
        present = np.asarray(eq.tube_present, bool)
        angles = np.where(present, np.rad2deg(np.asarray(eq.tube_angles, float)), np.nan)
        torsion = np.where(present, np.asarray(eq.tube_torsion, float), np.nan)
        for tube in range(num_tubes):
            # one equilibrium: a colour per tube (as in plot_backbone); several: a colour per equilibrium
            color = f"C{(tube if count == 1 else case) % 10}"
            style = "-" if count == 1 else _TUBE_STYLES[tube % len(_TUBE_STYLES)]
            angle_ax.plot(s, angles[:, tube], style, color=color, lw=1.6)
            torsion_ax.plot(s, torsion[:, tube], style, color=color, lw=1.6)
    angle_ax.set_ylabel("tube angle [deg]\n(about the tangent, Bishop frame)")
    torsion_ax.set_ylabel("torsion $u_z$ [1/m]")
    torsion_ax.set_xlabel("arc length s [mm]")
    torsion_ax.axhline(0.0, color="0.6", lw=0.8)
    for ax in (angle_ax, torsion_ax):
        ax.grid(alpha=0.3)
    if count == 1:
        tube_handles = [Line2D([], [], color=f"C{t % 10}", lw=2, label=names[t]) for t in range(num_tubes)]
    else:
        tube_handles = [Line2D([], [], color="0.3", ls=_TUBE_STYLES[t % len(_TUBE_STYLES)], label=names[t])
                        for t in range(num_tubes)]
    case_handles = [Line2D([], [], color=f"C{c % 10}", lw=3, label=labels[c]) for c in range(count)
                    if labels[c] and count > 1]
    angle_ax.legend(handles=tube_handles + case_handles, fontsize=8, loc="best", ncol=2)
    fig.suptitle(title if title is not None else "Tube angles and torsion along the backbone")
    return fig


def plot_workspace(
    tip_positions,
    values=None,
    *,
    value_label: str = "",
    converged=None,
    title: str | None = None,
    cmap: str = "viridis",
    groups=None,
    group_label: str = "",
) -> Figure:
    """Workspace cloud: tip positions in 3-D and in two projections, coloured by `values`.

    **Arguments:**
    - `tip_positions`: (M, 3) m, world frame.
    - `values`: (M,) numbers to colour by (None: the tip's z); `value_label` names them, with units.
    - `converged`: (M,) bool; points that did not converge are left out and counted in the title.
    - `groups`: (M,) values with a few distinct levels (e.g. the tip force of each point), drawn with a
      marker shape each and listed in a second legend titled `group_label` (at most 8 levels).

    **Returns:** the `Figure` (3-D view, top view x-y, side view y-z; axes in mm, equal scales).
    """
    tips = np.asarray(tip_positions, float).reshape(-1, 3)
    if values is None:
        values, value_label = tips[:, 2] * _MM, value_label or "tip z [mm]"
    values = np.asarray(values, float).reshape(-1)
    if values.shape[0] != tips.shape[0]:
        raise ValueError(f"values: expected {tips.shape[0]} values (one per tip position), got "
                         f"{values.shape[0]}")
    keep = np.all(np.isfinite(tips), axis=1)
    if converged is not None:
        converged = np.asarray(converged, bool).reshape(-1)
        if converged.shape[0] != tips.shape[0]:
            raise ValueError(f"converged: expected {tips.shape[0]} flags, got {converged.shape[0]}")
        keep &= converged
    if groups is not None:
        groups = np.asarray(groups, float).reshape(-1)
        if groups.shape[0] != tips.shape[0]:
            raise ValueError(f"groups: expected {tips.shape[0]} values (one per tip position), got "
                             f"{groups.shape[0]}")
        groups = groups[keep]
        levels = np.unique(groups)
        if levels.size > len(_GROUP_MARKERS):
            raise ValueError(f"groups: at most {len(_GROUP_MARKERS)} levels can get a marker each, got "
                             f"{levels.size}")
    dropped = int(np.sum(~keep))
    tips, values = tips[keep] * _MM, values[keep]
    if tips.shape[0] == 0:
        raise ValueError("plot_workspace: no converged, finite tip positions to plot")
    finite = values[np.isfinite(values)]
    vmin, vmax = (float(finite.min()), float(finite.max())) if finite.size else (0.0, 1.0)

    fig = Figure(figsize=(15.0, 5.4))
    ax3d = fig.add_axes((0.0, 0.02, 0.32, 0.86), projection="3d")
    top, side = fig.add_axes((0.38, 0.11, 0.23, 0.74)), fig.add_axes((0.67, 0.11, 0.23, 0.74))
    colorbar_ax = fig.add_axes((0.93, 0.11, 0.012, 0.74))
    size = float(np.clip(3000.0 / tips.shape[0], 2.0, 25.0))
    style = dict(cmap=cmap, vmin=vmin, vmax=vmax, linewidths=0)
    if groups is None:
        subsets = [(np.ones(tips.shape[0], bool), "o", None)]
    else:  # a marker per level; open markers are hard to see, so all are filled
        subsets = [(groups == level, _GROUP_MARKERS[k], level) for k, level in enumerate(levels)]
        size = max(size, 12.0)

    def scatter(ax, i=None):
        drawn = None
        for mask, marker, _ in subsets:
            coords = tips[mask].T if i is None else (tips[mask, i[0]], tips[mask, i[1]])
            drawn = ax.scatter(*coords, c=values[mask], marker=marker, s=size, **style)
        return drawn

    points = scatter(ax3d)
    ax3d.scatter([0], [0], [0], color="k", marker="s", s=25)
    _set_equal_3d(ax3d, np.concatenate([tips, np.zeros((1, 3))]), zoom=0.85)
    _label_3d(ax3d)
    ax3d.view_init(elev=20, azim=-50)
    ax3d.set_title("3-D view")
    for ax, (i, j), name in ((top, (0, 1), "top view"), (side, (1, 2), "side view")):
        scatter(ax, (i, j))
        ax.scatter([0], [0], color="k", marker="s", s=25, label="base")
        ax.set_xlabel("xyz"[i] + " [mm]")
        ax.set_ylabel("xyz"[j] + " [mm]")
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_title(name)
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize=8)
    colorbar = fig.colorbar(points, cax=colorbar_ax)
    colorbar.set_label(value_label)
    if groups is not None:
        handles = [Line2D([], [], ls="", marker=marker, color="0.35", markersize=7, label=f"{level:g}")
                   for _, marker, level in subsets]
        ax3d.legend(handles=handles, title=group_label or None, loc="upper left", fontsize=8,
                    title_fontsize=8, bbox_to_anchor=(0.0, 1.0))
    heading = title if title is not None else "Workspace (tip positions)"
    note = f"{tips.shape[0]} points" + (f", {dropped} not converged or invalid, not shown" if dropped else "")
    fig.suptitle(f"{heading} - {note}")
    return fig


def _sweep_variable(dataset, name: str):
    """(values over the grid, label with units) of a coordinate or variable, `var[i]` selecting along its
    last non-grid dimension (`tip_position[z]`, `tube_twist[1]`); `*_deg` of a radian variable in deg."""
    grid_dims = tuple(dataset["converged"].dims)
    base, index, picked = name, None, None
    if name.endswith("]") and "[" in name:
        base, index = name[:-1].split("[", 1)
    degrees = base.endswith("_deg") and base not in dataset.variables and base[:-4] in dataset.variables
    key = base[:-4] if degrees else base
    if key not in dataset.variables:
        extra_dims = {"xyz", "tube", "row", "col"}  # a variable with one of these is picked as var[i]
        choices = sorted(str(v) for v in dataset.variables if set(dataset[v].dims) <= set(grid_dims) | extra_dims
                         and str(v) not in extra_dims)
        raise ValueError(f"--color: no variable {base!r} in the sweep (choose from: {', '.join(choices)}; "
                         "index extra dimensions as tip_position[z] or tube_twist[1])")
    variable = dataset[key]
    extra = [d for d in variable.dims if d not in grid_dims]
    if index is not None:
        if len(extra) != 1:
            raise ValueError(f"--color: {base} has no extra dimension to index (dims {variable.dims})")
        dim = extra[0]
        labels = [str(v) for v in dataset[dim].values] if dim in dataset.coords else []
        if index in labels:
            picked = index
            variable = variable.isel({dim: labels.index(index)})
        else:
            try:
                variable = variable.isel({dim: int(index)})
                picked = labels[int(index)] if labels else None
            except (ValueError, IndexError):
                choices = f"0..{variable.sizes[dim] - 1}" + (f" or {', '.join(labels)}" if labels else "")
                raise ValueError(f"--color: {name}: index {index!r} not in {dim} ({choices})") from None
        extra = []
    if extra:
        raise ValueError(f"--color: {base} has the extra dimension {extra[0]!r}: pick one entry, e.g. "
                         f"{base}[0]")
    values = variable.broadcast_like(dataset["converged"]).transpose(*grid_dims).values.astype(float)
    units = variable.attrs.get("units", "")
    if degrees:
        values, units = np.rad2deg(values), "deg"
    if key == "tip_position":
        values, units = values * _MM, "mm"
    label = name + (f" ({picked})" if picked and picked != index else "")
    label += f" [{units}]" if units and units != "1" else ""
    return values, label


def plot_sweep(dataset, color: str | None = None, *, title: str | None = None,
               marker: str | None = None) -> Figure:
    """Workspace cloud of a sweep dataset (as written by `ctr-jax sweep`) coloured by one variable.

    **Arguments:**
    - `dataset`: an `xarray.Dataset` with `tip_position` (grid dims..., xyz) in m and `converged`.
    - `color`: a swept coordinate (e.g. `rotation_deg_1`) or a variable, with `[i]` or `[x]` to pick an
      entry of an extra dimension (`tube_twist[1]`, `tip_position[z]`) and a `_deg` suffix for degrees of
      a radian variable (`tube_twist_deg[0]`). Default: the last swept coordinate.
    - `marker`: a swept coordinate of at most 8 values drawn with a marker shape each (second legend).
      Default: the first swept load (`tip_force_*`, `tip_moment_*`) with 2-8 values, else none.

    **Returns:** the `Figure` of `plot_workspace`.
    """
    for required in ("tip_position", "converged"):
        if required not in dataset.variables:
            raise ValueError(f"sweep dataset: no variable {required!r} (not written by ctr-jax sweep?)")
    grid_dims = tuple(dataset["converged"].dims)
    if color is None:
        color = str(grid_dims[-1]) if grid_dims else "tip_position[z]"
    values, label = _sweep_variable(dataset, color)
    tips = dataset["tip_position"].transpose(*grid_dims, "xyz").values.reshape(-1, 3)
    valid = dataset["valid"].values if "valid" in dataset.variables else True
    converged = np.asarray(dataset["converged"].values, bool) & np.asarray(valid, bool)
    robot_name = dataset.attrs.get("robot_name", "")
    heading = title if title is not None else f"Workspace{f' of {robot_name}' if robot_name else ''}"
    if marker is None:
        marker = next((str(d) for d in grid_dims if str(d).startswith(("tip_force", "tip_moment"))
                       and 2 <= dataset.sizes[d] <= len(_GROUP_MARKERS) and str(d) != color), None)
    groups, group_label = None, ""
    if marker is not None:
        if marker not in grid_dims:
            raise ValueError(f"--marker: {marker!r} is not a swept coordinate (choose from: "
                             f"{', '.join(map(str, grid_dims))})")
        groups = dataset[marker].broadcast_like(dataset["converged"]).transpose(*grid_dims).values.reshape(-1)
        units = dataset[marker].attrs.get("units", "")
        group_label = marker + (f" [{units}]" if units else "")
    return plot_workspace(tips, values.reshape(-1), value_label=label, converged=converged.reshape(-1),
                          title=heading, groups=groups, group_label=group_label)


def _axis_label(dataset, dim: str) -> tuple[np.ndarray, str]:
    """Coordinate values of `dim` in display units (mm for translations) and the axis label."""
    values = np.asarray(dataset[dim].values, float)
    units = dataset[dim].attrs.get("units", "")
    if units == "m":
        return values * _MM, f"{dim} [mm]"
    return values, f"{dim} [{units}]" if units else dim


def plot_snap_risk(dataset, *, title: str | None = None) -> Figure:
    """The snap-risk map of `ctr.snap_risk_map`: the number of stable equilibria over one or two joint
    axes (a step plot for one axis, an image for two; grey: joints not valid). Where it is 2 or more
    the robot can hold more than one shape and snap between them. **Returns:** the `Figure`."""
    from matplotlib.colors import BoundaryNorm, ListedColormap

    counts = np.asarray(dataset["num_stable"].values)
    dims = list(dataset["num_stable"].dims)
    if len(dims) not in (1, 2):
        raise ValueError(f"plot_snap_risk: expected a map over 1 or 2 axes, got dimensions {dims} (select a "
                         "slice with dataset.isel(...))")
    fig = Figure(figsize=(6.4, 5.0), layout="constrained")
    ax = fig.add_subplot()
    x, xlabel = _axis_label(dataset, dims[-1])
    if len(dims) == 1:
        shown = np.where(counts >= 0, counts, np.nan)
        ax.step(x, shown, where="mid", color="C3")
        ax.set_ylabel("stable equilibria found")
        ax.set_yticks(range(0, int(np.nanmax(np.append(shown, 1))) + 2))
        ax.axhline(1.5, color="0.6", lw=0.8, ls="--")
    else:
        y, ylabel = _axis_label(dataset, dims[0])
        top = max(int(counts.max()), 2)
        colors = ["0.85", "white", "#c6dbef"] + [f"C{k}" for k in (1, 3, 4, 5, 6)][: top - 1]
        cmap = ListedColormap(colors[: top + 2])
        norm = BoundaryNorm(np.arange(-1.5, top + 1.5), cmap.N)
        image = ax.pcolormesh(x, y, counts, cmap=cmap, norm=norm, shading="nearest")
        bar = fig.colorbar(image, ax=ax, ticks=range(-1, top + 1))
        bar.ax.set_yticklabels(["not valid"] + [str(k) for k in range(top + 1)])
        bar.set_label("stable equilibria found")
        ax.set_ylabel(ylabel)
    ax.set_xlabel(xlabel)
    num_starts = dataset.attrs.get("num_starts")
    ax.set_title(title or f"snap risk: >= 2 stable shapes ({num_starts} starts per point)")
    return fig


def plot_design(design, task, backbones: Equilibrium | None = None, *, title: str | None = None) -> Figure:
    """A `ctr.Design` for its `ctr.DesignTask`: the targets and the backbones that reach them (3-D, mm;
    reached targets in green, missed ones in red), the margin at each target against the task's, and the
    snap-free certificate (the fraction of relative rotations with one stable equilibrium, per
    translation checked). `backbones`: the designed robot's equilibria at the targets, solved with
    `samples="backbone"` (batched over the targets; none drawn when None). **Returns:** the `Figure`."""
    fig = Figure(figsize=(13.0, 4.6), layout="constrained")
    ax = fig.add_subplot(1, 3, 1, projection="3d")
    if backbones is not None:
        for eq in unbatch(backbones):
            p = np.asarray(eq.positions) * _MM
            ax.plot(p[:, 0], p[:, 1], p[:, 2], color="0.45", lw=0.8)
    targets = np.asarray(task.targets) * _MM
    reached = np.asarray(design.reached, bool)
    for mask, color, label in ((reached, "C2", "reached"), (~reached, "C3", "missed")):
        if np.any(mask):
            ax.scatter(*targets[mask].T, color=color, s=14, label=f"{label} ({int(mask.sum())})")
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.set_zlabel("z (mm)")
    ax.legend(loc="upper left", fontsize=8)
    ax = fig.add_subplot(1, 3, 2)
    index = np.arange(targets.shape[0])
    ax.bar(index, np.asarray(design.margin), color=np.where(reached, "C2", "C3"))
    ax.axhline(task.min_margin, color="0.3", ls="--", lw=0.8, label=f"required {task.min_margin:g}")
    ax.set_xlabel("target")
    ax.set_ylabel("conjugate-point margin")
    ax.legend(fontsize=8)
    ax = fig.add_subplot(1, 3, 3)
    certificate = design.certificate
    if certificate is None:
        ax.text(0.5, 0.5, "snap-free certificate not run", ha="center", va="center", transform=ax.transAxes)
        ax.set_axis_off()
    else:
        counts = np.asarray(certificate.num_stable)
        valid = counts >= 0
        share = np.where(valid.any(axis=1), np.sum((counts == 1) & valid, axis=1) / np.maximum(valid.sum(axis=1), 1),
                         np.nan)
        ax.bar(np.arange(share.shape[0]), share, color=np.where(share == 1, "C2", "C3"))
        ax.set_ylim(0, 1.05)
        ax.set_xlabel("translation checked")
        ax.set_ylabel("fraction with one stable equilibrium")
        ax.set_title(f"certificate {certificate.fraction:.3f} ({certificate.rotations.shape[0]} rotations each)",
                     fontsize=9)
    if title:
        fig.suptitle(title)
    return fig
