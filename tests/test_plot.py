"""Plotting runs headless (Agg) and writes non-empty images; bad arguments give clear errors."""

import matplotlib

matplotlib.use("Agg")

import jax  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
import xarray as xr  # noqa: E402

import ctr_jax as ctr  # noqa: E402
from ctr_jax._io._plot import (  # noqa: E402
    plot_backbone,
    plot_sweep,
    plot_tube_profiles,
    plot_workspace,
    save_figure,
    unbatch,
)
from ctr_jax._io._robot_file import load_robot_file  # noqa: E402

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def huang():
    content = load_robot_file("huang2017")
    names = ("unloaded", "fy_5N", "fx_5N")
    equilibria = [ctr.solve(content.robot, content.joints["reference"], content.loads[n]) for n in names]
    return content, names, equilibria


def assert_png(path):
    data = path.read_bytes()
    assert data.startswith(PNG_SIGNATURE) and len(data) > 10_000


def test_backbone_one_and_several(tmp_path, huang):
    content, names, equilibria = huang
    one = tmp_path / "one.png"
    save_figure(plot_backbone(equilibria[1], content.robot, loads=content.loads["fy_5N"],
                              tube_names=content.tube_names), one)
    assert_png(one)
    several = tmp_path / "several.svg"
    fig = plot_backbone(equilibria, content.robot, loads=[content.loads[n] for n in names], labels=names)
    save_figure(fig, several)
    assert several.read_text().lstrip().startswith("<?xml")
    ax = fig.axes[0]
    assert ax.get_xlabel() == "x [mm]" and ax.get_zlabel() == "z [mm]"
    # equal scales: the box aspect follows the data ranges
    ranges = np.array([np.diff(limits())[0] for limits in (ax.get_xlim3d, ax.get_ylim3d, ax.get_zlim3d)])
    box = np.asarray(ax.get_box_aspect())
    np.testing.assert_allclose(box / box[2], ranges / ranges[2], rtol=1e-6)


def test_backbone_draws_each_tube_over_its_extent(huang):
    content, _, _ = huang
    robot = ctr.Robot(tubes=(ctr.Tube(0.05, 0.05, 10.0, 0.02, 0.015),
                             ctr.Tube(0.084, 0.084, 16.0, 0.02, 0.015)))
    eq = ctr.solve(robot, ctr.Joints(np.zeros(2), np.zeros(2)))
    fig = plot_backbone(eq, robot)
    lines = fig.axes[0].get_lines()
    outer, inner = (np.asarray(line.get_data_3d()) for line in lines[:2])
    s = np.asarray(eq.arc_length)
    # the outer tube ends at s = 50 mm, the inner one at the tip
    end = np.asarray(eq.positions)[np.argmin(np.abs(s - 0.05))] * 1e3
    np.testing.assert_allclose(outer[:, -1], end, atol=1e-9)
    np.testing.assert_allclose(inner[:, -1], np.asarray(eq.tip_position) * 1e3, atol=1e-9)
    assert lines[0].get_linewidth() > lines[1].get_linewidth()


def test_tube_profiles(tmp_path, huang):
    content, names, equilibria = huang
    path = tmp_path / "profiles.png"
    fig = plot_tube_profiles(equilibria, labels=names, tube_names=content.tube_names)
    save_figure(fig, path)
    assert_png(path)
    angle_ax = fig.axes[0]
    # the outer tube's angle starts at its base rotation, -30 deg
    np.testing.assert_allclose(angle_ax.get_lines()[0].get_ydata()[0], -30.0, atol=1e-9)
    assert "deg" in angle_ax.get_ylabel() and "1/m" in fig.axes[1].get_ylabel()


def test_workspace_and_batched_equilibria(tmp_path, huang):
    _, _, equilibria = huang
    batch = jax.tree_util.tree_map(lambda *x: np.stack(x), *equilibria)
    assert len(unbatch(batch)) == 3
    rng = np.random.default_rng(0)
    tips = rng.normal(size=(200, 3)) * 0.03
    converged = rng.random(200) > 0.1
    path = tmp_path / "workspace.png"
    fig = plot_workspace(tips, rng.random(200), value_label="random [1]", converged=converged)
    save_figure(fig, path)
    assert_png(path)
    assert "200 points" not in fig.get_suptitle() and "not converged" in fig.get_suptitle()


def synthetic_sweep():
    a, b = np.linspace(-1, 1, 4), np.linspace(0, 2, 3)
    tip = np.stack(np.broadcast_arrays(a[:, None] * 0.01, b[None, :] * 0.01, 0.08 + 0 * a[:, None] * b), -1)
    return xr.Dataset(
        {"tip_position": (("rotation_deg_1", "tip_force_y", "xyz"), tip, {"units": "m"}),
         "tube_twist": (("rotation_deg_1", "tip_force_y", "tube"), np.full((4, 3, 2), 0.1), {"units": "rad"}),
         "converged": (("rotation_deg_1", "tip_force_y"), np.ones((4, 3), bool))},
        coords={"rotation_deg_1": ("rotation_deg_1", a, {"units": "deg"}),
                "tip_force_y": ("tip_force_y", b, {"units": "N"}),
                "xyz": ["x", "y", "z"], "tube": ["outer", "inner"]})


@pytest.mark.parametrize("color", [None, "rotation_deg_1", "tube_twist_deg[inner]", "tip_position[z]",
                                   "tube_twist[0]"])
def test_plot_sweep_colours(tmp_path, color):
    path = tmp_path / "sweep.png"
    save_figure(plot_sweep(synthetic_sweep(), color), path)
    assert_png(path)


@pytest.mark.parametrize("color, message", [
    ("nothing", "no variable 'nothing'"),
    ("tube_twist", "has the extra dimension 'tube'"),
    ("tube_twist[7]", "index '7' not in tube"),
])
def test_plot_sweep_bad_colour(color, message):
    with pytest.raises(ValueError, match=message):
        plot_sweep(synthetic_sweep(), color)


def test_bad_arguments(huang):
    _, _, equilibria = huang
    with pytest.raises(ValueError, match="labels: expected 3 labels, got 1"):
        plot_backbone(equilibria, labels=["a"])
    with pytest.raises(TypeError, match=r"equilibria\[0\]: expected a ctr.Equilibrium"):
        plot_tube_profiles([1.0])
    with pytest.raises(ValueError, match="no converged"):
        plot_workspace(np.zeros((3, 3)), converged=np.zeros(3, bool))


def crowded_tick_labels(ax, renderer):
    """Axes (0 x, 1 y, 2 z) of a drawn 3-D axes whose neighbouring tick labels overlap: the labels' sizes
    against the displacement on screen between neighbouring ticks (mplot3d's label boxes are not
    placed on screen, so their positions cannot be compared directly)."""
    from mpl_toolkits.mplot3d import proj3d

    limits = [ax.get_xlim3d(), ax.get_ylim3d(), ax.get_zlim3d()]
    crowded = []
    for index, axis in enumerate((ax.xaxis, ax.yaxis, ax.zaxis)):
        low, high = sorted(limits[index])
        pairs = [(loc, label) for loc, label in zip(axis.get_ticklocs(), axis.get_ticklabels())
                 if low <= loc <= high and label.get_text()]
        assert len(pairs) >= 2, index
        screen = []
        for loc, _ in pairs:
            point = [lim[0] for lim in limits]
            point[index] = loc
            x, y, _ = proj3d.proj_transform(*point, ax.get_proj())
            screen.append(ax.transData.transform((x, y)))
        sizes = [label.get_window_extent(renderer) for _, label in pairs]
        for k in range(len(pairs) - 1):
            dx, dy = np.abs(screen[k + 1] - screen[k])
            if dx < 0.5 * (sizes[k].width + sizes[k + 1].width) and dy < 0.5 * (sizes[k].height + sizes[k + 1].height):
                crowded.append(index)
                break
    return crowded


def test_backbone_tick_labels_stay_apart_on_a_narrow_axis(huang):
    """Issue 17: at the default size the narrow (equal-scale) x axis crowded its tick labels together, and
    the z tick labels ran into the z axis label."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    content, _, equilibria = huang
    nitinol = load_robot_file("nitinol3")
    narrow = ctr.solve(nitinol.robot, nitinol.joints["home"], solver=ctr.ShootingSolver(num_steps=16))
    for eq, robot, loads in ((equilibria[1], content.robot, content.loads["fy_5N"]), (narrow, nitinol.robot, None)):
        fig = plot_backbone(eq, robot, loads=loads)
        canvas = FigureCanvasAgg(fig)
        canvas.draw()
        ax = fig.axes[0]
        assert crowded_tick_labels(ax, canvas.get_renderer()) == []
        assert ax.zaxis.labelpad >= 10  # the z label clear of the z tick labels


def test_workspace_marks_the_tip_force_levels():
    """Issue 17: colour shows one variable (twist); the swept tip force gets a marker shape per level."""
    fig = plot_sweep(synthetic_sweep(), "tube_twist_deg[inner]")
    legend = fig.axes[0].get_legend()
    assert legend.get_title().get_text() == "tip_force_y [N]"
    assert [t.get_text() for t in legend.get_texts()] == ["0", "1", "2"]
    paths = {id(c.get_paths()[0]) for c in fig.axes[1].collections[:3]}
    assert len(paths) == 3  # three marker shapes in the top view
    # marker=None picks nothing when the only swept load is the colour
    assert fig.axes[0].get_legend() is not None
    assert plot_sweep(synthetic_sweep(), "tip_force_y").axes[0].get_legend() is None
    with pytest.raises(ValueError, match="--marker: 'spin' is not a swept coordinate"):
        plot_sweep(synthetic_sweep(), marker="spin")
