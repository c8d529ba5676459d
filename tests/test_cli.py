"""The `ctr-jax` command line through typer's test runner: reference values, netCDF sweeps, plots, errors."""

import json
import os
import re
import subprocess
import sys

import numpy as np
import pytest
import xarray as xr
from typer.testing import CliRunner

from ctr_jax._cli._app import app
from ctr_jax._io._robot_file import load_robot, parse_robot_toml

try:  # click < 8.2 mixes stderr into stdout unless told otherwise
    runner = CliRunner(mix_stderr=False)
except TypeError:
    runner = CliRunner()
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"

# shared/reference/huang2017-table1.md: (joint set, load set or --tip-force, tip [mm], twist [deg])
REFERENCE = [
    ("reference", ["--tip-force", "0,0,0"], (0, -47.2835, 61.9023), (17.856, -17.856)),
    ("reference", ["--tip-force", "0,5,0"], (0, -31.4903, 74.2967), (16.032, -16.032)),
    ("reference", ["--loads", "fy_minus_5N"], (0, -54.7977, 52.7715), (18.615, -18.615)),
    ("reference", ["--loads", "fx_5N"], (21.9861, -44.3630, 59.5975), (30.048, -5.543)),
    ("outer0_inner90", ["--loads", "fz_minus_1N"], (32.6364, -32.6364, 62.9299), (26.400, -26.400)),
]


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


@pytest.mark.parametrize("joint_set, load_args, tip_mm, twist_deg", REFERENCE)
def test_solve_json_matches_the_reference_table(joint_set, load_args, tip_mm, twist_deg):
    result = invoke("solve", "huang2017", "--joints", joint_set, *load_args, "--json")
    assert result.exit_code == 0, result.output
    data = json.loads(result.stdout)
    assert data["converged"] is True and data["stable"] is True and data["stability_margin"] > 0
    np.testing.assert_allclose(np.asarray(data["tip_position"]) * 1e3, tip_mm, rtol=0, atol=1e-3)
    np.testing.assert_allclose(data["tube_twist_deg"], twist_deg, rtol=0, atol=6e-4)
    np.testing.assert_allclose(np.rad2deg(data["tube_twist"]), data["tube_twist_deg"], rtol=1e-12)
    # base wrench: the tip force is carried to the base, with its moment about the base
    force = np.asarray(data["tip_force"])
    np.testing.assert_allclose(data["base_force"], force, atol=1e-12)
    np.testing.assert_allclose(data["base_moment"], np.cross(data["tip_position"], force), atol=1e-8)
    rotation = np.asarray(data["tip_rotation"])
    np.testing.assert_allclose(rotation.T @ rotation, np.eye(3), atol=1e-12)
    assert data["units"]["tip_position"] == "m"


def test_solve_explicit_joints_and_readable_output(tmp_path):
    plot, profiles = tmp_path / "backbone.png", tmp_path / "profiles.png"
    result = invoke("solve", "huang2017", "--translation", "0,0", "--rotation-deg", "-30,30", "--tip-force",
                    "0,5,0", "--plot", plot, "--plot-profiles", profiles)
    assert result.exit_code == 0, result.output
    assert "tip position [mm]" in result.stdout and "(0.0000, -31.4903, 74.2967)" in result.stdout
    assert "converged" in result.stdout and "base moment [N m]" in result.stdout
    assert "stable" in result.stdout and "yes, margin" in result.stdout
    for path in (plot, profiles):
        assert path.read_bytes().startswith(PNG_SIGNATURE) and path.stat().st_size > 10_000


def test_solve_a_robot_file(tmp_path):
    path = tmp_path / "robot.toml"
    path.write_text("""
[[tubes]]
length = 0.084
curved_length = 0.084
curvature = 16.666666666666668
bending_stiffness = 0.0202
torsional_stiffness = 0.0156
[[tubes]]
length = 0.084
curved_length = 0.084
curvature = 16.666666666666668
bending_stiffness = 0.0202
torsional_stiffness = 0.0156
[joints.paper]
rotation_deg = [-30.0, 30.0]
""")
    result = invoke("solve", path, "--tip-force", "1,0,0", "--json")
    assert result.exit_code == 0, result.output
    np.testing.assert_allclose(np.asarray(json.loads(result.stdout)["tip_position"]) * 1e3,
                               (4.7566, -47.1497, 61.7974), atol=1e-3)


def test_sweep_writes_a_labelled_netcdf_and_plot_reads_it(tmp_path):
    out = tmp_path / "results.nc"
    # chunks of 16, as the block test's below: the same compiled sweep
    result = invoke("sweep", "huang2017", "--rotation-deg", "-30,0", "--grid", "rotation_deg[inner]=-90:150:9",
                    "--grid", "tip_force[y]=0,2.5,5", "--chunk-size", "16", "--out", out)
    assert result.exit_code == 0, result.output
    assert "27 points (9 x 3), 27 converged, 27 stable" in result.stdout
    with xr.open_dataset(out) as opened:
        ds = opened.load()
    assert ds["tip_position"].dims == ("rotation_deg_1", "tip_force_y", "xyz")
    assert ds["tip_rotation"].dims == ("rotation_deg_1", "tip_force_y", "row", "col")
    assert ds["tube_twist"].dims == ("rotation_deg_1", "tip_force_y", "tube")
    np.testing.assert_allclose(ds["rotation_deg_1"], np.linspace(-90, 150, 9))
    np.testing.assert_allclose(ds["tip_force_y"], [0, 2.5, 5])
    assert list(ds["xyz"].values) == ["x", "y", "z"] and list(ds["tube"].values) == ["outer", "inner"]
    assert ds["tip_position"].attrs["units"] == "m" and ds["rotation_deg_1"].attrs["units"] == "deg"
    assert bool(ds["converged"].all()) and bool(ds["valid"].all()) and bool(ds["stable"].all())
    assert bool((ds["margin"] > 0).all()) and ds["start"].dims == ("rotation_deg_1", "tip_force_y")
    tip = ds["tip_position"].sel(rotation_deg_1=30.0, tip_force_y=5.0).values * 1e3
    np.testing.assert_allclose(tip, (0, -31.4903, 74.2967), atol=1e-3)
    tip = ds["tip_position"].sel(rotation_deg_1=30.0, tip_force_y=0.0).values * 1e3
    np.testing.assert_allclose(tip, (0, -47.2835, 61.9023), atol=1e-3)
    rotation = ds["rotation"].sel(rotation_deg_1=30.0, tip_force_y=0.0)
    np.testing.assert_allclose(np.rad2deg(rotation), [-30, 30])
    # the file carries its robot
    assert parse_robot_toml(ds.attrs["robot_toml"]).robot.num_tubes == 2

    figure = tmp_path / "workspace.png"
    result = invoke("plot", out, "--color", "tube_twist_deg[1]", "--out", figure)
    assert result.exit_code == 0, result.output
    assert figure.read_bytes().startswith(PNG_SIGNATURE)
    result = invoke("plot", out, "--color", "nonsense")
    assert result.exit_code == 1
    assert result.stderr.startswith("Error: --color: no variable 'nonsense'")
    assert result.stderr.count("\n") == 1


def test_demo_writes_its_figures(tmp_path):
    result = invoke("demo", "--out", tmp_path / "demo", "--grid-size", 5)
    assert result.exit_code == 0, result.output
    assert "-31.4903" in result.stdout and "workspace: 25 of 25 converged" in result.stdout
    for name in ("backbones.png", "tube_profiles_y.png", "tube_profiles_x.png", "workspace.png"):
        path = tmp_path / "demo" / name
        assert path.read_bytes().startswith(PNG_SIGNATURE) and path.stat().st_size > 10_000, name
    with xr.open_dataset(tmp_path / "demo" / "workspace.nc") as ds:
        assert ds["converged"].shape == (5, 5)


def test_presets_and_info(tmp_path):
    result = invoke("presets")
    assert result.exit_code == 0 and "huang2017" in result.stdout and "nitinol3" in result.stdout
    copy = tmp_path / "mine.toml"
    assert invoke("presets", "comet_nylon", "--out", copy).exit_code == 0
    assert load_robot(copy).num_tubes == 3
    result = invoke("info", copy)
    assert result.exit_code == 0 and re.search(r"home +0, -80, -160 +0, 0, 0", result.stdout)


def test_every_command_has_help():
    for command in ([], ["solve"], ["ik"], ["sweep"], ["plot"], ["demo"], ["presets"], ["info"]):
        result = invoke(*command, "--help")
        assert result.exit_code == 0 and "Usage:" in result.stdout, command
    assert "float64" in invoke("--help").stdout and "float64" in invoke("solve", "--help").stdout


BAD_ROBOT = "[[tubes]]\nlength = 0.1\ncurved_length = 0.05\ncurvature = 'abc'\nbending_stiffness = 0.02\n" \
            "torsional_stiffness = 0.015\n"


@pytest.mark.parametrize("args, message", [
    (["solve", "no_such_robot"], "Error: no_such_robot: no such robot file, and no preset of that name"),
    (["solve", "huang2017", "--tip-force", "1,2"], "Error: --tip-force: expected 3 comma-separated numbers"),
    (["solve", "huang2017", "--tip-force", "a,b,c"], "Error: --tip-force: expected comma-separated numbers"),
    (["solve", "huang2017", "--rotation-deg", "1,2,3"], "Error: --rotation-deg: expected 2 comma-separated"),
    (["solve", "huang2017", "--translation", "0.01,0"], "Error: Joints.translation: every beta_i must be "),
    (["solve", "huang2017", "--translation", "-0.01,0"], "Error: joints and loads: Joints.translation: "
                                                         "nesting order broken"),
    (["solve", "huang2017", "--joints", "nope"], "Error: --joints: no joint set 'nope' in preset huang2017"),
    (["solve", "huang2017", "--loads", "nope"], "Error: --loads: no load set 'nope'"),
    (["solve", "huang2017", "--gravity"], "Error: --gravity: Tube.linear_density: must be > 0"),
    (["solve", "huang2017", "--num-steps", "0"], "Error: --num-steps: must be >= 1"),
    (["solve", "BAD"], "Error: BAD: tubes[0].curvature: must be a number (got 'abc')"),
    (["sweep", "huang2017", "--grid", "rotation_deg[7]=0:1:2", "--out", "x.nc"], "Error: --grid: index '7'"),
    (["sweep", "huang2017", "--grid", "spin[0]=0:1:2", "--out", "x.nc"], "Error: --grid: unknown variable"),
    (["sweep", "huang2017", "--grid", "rotation_deg[1]=0,1", "--grid", "rotation[1]=0,1", "--out", "x.nc"],
     "Error: --grid: rotation[1] is swept twice"),
    (["sweep", "huang2017", "--grid", "rotation_deg[0]=0:1", "--out", "x.nc"], "Error: --grid: expected "
                                                                                "START:STOP:COUNT"),
    (["sweep", "huang2017", "--grid", "rotation_deg[0]=0:1:2", "--out", "x.txt"], "Error: --out: expected a "
                                                                                   "netCDF file name"),
    (["sweep", "huang2017", "--grid", "translation[inner]=-0.02,-0.01", "--out", "x.nc"],
     "Error: no grid point has valid joints: Joints.translation: nesting order broken"),
    (["plot", "missing.nc"], "Error: missing.nc: no such file"),
    (["plot", "missing.nc", "--out", "w.jpgg"], "Error: --out: unsupported figure file type '.jpgg'"),
    (["plot", "NOT_NETCDF"], "Error: NOT_NETCDF: cannot read as netCDF"),
    (["presets", "nope"], "Error: no preset named 'nope'"),
    (["ik", "huang2017", "--target", "0,0"], "Error: --target: expected 3 comma-separated numbers"),
])
def test_bad_input_gives_a_one_line_error(tmp_path, monkeypatch, args, message):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "BAD").write_text(BAD_ROBOT)
    (tmp_path / "NOT_NETCDF").write_text("hello")
    result = invoke(*args)
    assert result.exit_code == 1, result.output
    assert result.stderr.startswith(message), result.stderr
    assert result.stderr.count("\n") == 1 and "Traceback" not in result.output
    assert not (tmp_path / "x.nc").exists()


@pytest.mark.parametrize("args", [["solve"], ["solve", "huang2017", "--bogus"], ["sweep", "huang2017"]])
def test_usage_errors_exit_2_without_traceback(args):
    result = invoke(*args)
    assert result.exit_code == 2 and "Traceback" not in result.output
    assert "Error" in result.stderr


def test_sweep_in_blocks_writes_a_folder_that_opens_and_plots_as_the_one_file(tmp_path):
    """--block-size: the grid of the test above in blocks of at most 12 points (4 rotations x 3 forces),
    each a netCDF file with the sweep's attributes; opened together (`ctr.open_sweep`) they are the
    single file's dataset, and `ctr-jax plot` takes the folder."""
    import ctr_jax as ctr

    args = ["sweep", "huang2017", "--rotation-deg", "-30,0", "--grid", "rotation_deg[inner]=-90:150:9", "--grid",
            "tip_force[y]=0,2.5,5", "--chunk-size", "16"]
    one_file, folder = tmp_path / "results.nc", tmp_path / "blocks"
    assert invoke(*args, "--out", one_file).exit_code == 0
    result = invoke(*args, "--out", folder, "--block-size", "12")
    assert result.exit_code == 0, result.output
    assert "(3 block files): 27 points (9 x 3), 27 converged, 27 stable" in result.stdout
    blocks = sorted(folder.glob("block-*.nc"))
    with xr.open_dataset(blocks[1]) as block:
        assert block.sizes["rotation_deg_1"] == 4 and block.attrs["robot_name"] == "huang2017"
        assert parse_robot_toml(block.attrs["robot_toml"]).robot.num_tubes == 2
    with xr.open_dataset(one_file) as opened:
        expected = opened.load()
    back = ctr.open_sweep(folder).load()
    xr.testing.assert_allclose(back, expected, rtol=0, atol=0)  # the same points, the same programs
    assert back.attrs["robot_toml"] == expected.attrs["robot_toml"]
    figure = tmp_path / "blocks.png"
    result = invoke("plot", folder, "--out", figure)
    assert result.exit_code == 0, result.output
    assert figure.read_bytes().startswith(PNG_SIGNATURE)
    # a folder that holds blocks already, a file name for the folder, a block size below 1
    result = invoke(*args, "--out", folder, "--block-size", "12")
    assert result.exit_code == 1 and re.match(r"Error: --out: .*already holds block files", result.stderr)
    result = invoke(*args, "--out", one_file, "--block-size", "12")
    assert result.exit_code == 1 and result.stderr.startswith("Error: --out: with --block-size, a folder")
    result = invoke(*args, "--out", tmp_path / "other", "--block-size", "0")
    assert result.exit_code == 1 and result.stderr.startswith("Error: --block-size: must be >= 1")


def test_sweep_marks_invalid_joints_and_solves_the_rest(tmp_path):
    out = tmp_path / "translation.nc"
    # translation[1] = -10 mm puts the inner tube's end behind the outer tube's: not a valid configuration
    result = invoke("sweep", "huang2017", "--grid", "translation[inner]=-0.01,0", "--grid",
                    "rotation_deg[1]=-90:90:9", "--out", out, "--no-progress")
    assert result.exit_code == 0, result.output
    assert result.stderr.startswith("warning: 9 not solved: Joints.translation: nesting order broken")
    with xr.open_dataset(out) as ds:
        valid = ds["valid"].values
        np.testing.assert_array_equal(valid, np.array([[False] * 9, [True] * 9]))
        assert bool(ds["converged"][1].all()) and not bool(ds["converged"][0].any())
        assert np.isnan(ds["tip_position"][0]).all() and np.isfinite(ds["tip_position"][1]).all()
        assert ds["translation_1"].attrs["units"] == "m"


def test_solve_that_does_not_converge_exits_3(monkeypatch):
    import equinox as eqx

    import ctr_jax._shooting._solve as shooting

    real_solve = shooting.solve

    def failing_solve(*args, **kwargs):
        eq = real_solve(*args, **kwargs)
        return eqx.tree_at(lambda e: e.converged, eq, np.asarray(False))

    monkeypatch.setattr(shooting, "solve", failing_solve)
    result = invoke("solve", "huang2017", "--json")
    assert result.exit_code == 3
    assert json.loads(result.stdout)["converged"] is False
    assert result.stderr.startswith("Error: the equilibrium solve did not converge")


# ------------------------------------------------------------------ issue 17: what a new user trips over

def exposed_weight(content, joint_set):
    """The tubes' weight in front of the base (N): rho_i g (beta_i + L_i) summed over the tubes."""
    robot, joints = content.robot, content.joints[joint_set]
    exposed = np.asarray(joints.translation) + np.asarray(robot.lengths)
    return float(np.sum(np.asarray(robot.linear_density) * exposed)) * 9.80665


@pytest.mark.parametrize("args, source", [
    (["--loads", "gravity"], "load set 'gravity'"),
    (["--gravity"], "--gravity"),
    (["--loads", "gravity", "--gravity"], "load set 'gravity' and --gravity (applied once)"),
])
def test_gravity_is_applied_once_and_reported(args, source):
    from ctr_jax._io._robot_file import load_robot_file

    result = invoke("solve", "nitinol3", "--joints", "home", "--num-steps", 16, *args, "--json")
    assert result.exit_code == 0, result.output
    data = json.loads(result.stdout)
    weight = exposed_weight(load_robot_file("nitinol3"), "home")
    assert 0.0107 < weight < 0.0109
    np.testing.assert_allclose(data["base_force"], [0.0, 0.0, -weight], rtol=1e-9, atol=1e-12)
    assert data["gravity"] == [0.0, 0.0, -9.80665] and data["gravity_source"] == source


def test_gravity_flag_and_a_different_load_set_gravity_is_an_error():
    result = invoke("solve", "comet_nylon", "--loads", "gravity_horizontal", "--gravity")
    assert result.exit_code == 1
    assert result.stderr.startswith("Error: --gravity: the load set 'gravity_horizontal' already applies gravity")
    result = invoke("solve", "huang2017", "--num-steps", 16, "--json")
    assert json.loads(result.stdout)["gravity"] is None


GPA_ROBOT = """
[[tubes]]
name = "only"
length = 0.1
curved_length = 0.04
curvature = 6.666666666666667
youngs_modulus = 55.0              # GPa by mistake: should be 55e9 Pa
poisson_ratio = 0.33
outer_diameter = 2.0e-3
inner_diameter = 1.7e-3
density = 6450.0
[joints.home]
translation = [-0.03]
[loads.weight]
gravity = true
"""


def test_solve_that_fails_says_the_likely_cause(tmp_path):
    path = tmp_path / "gpa.toml"
    path.write_text(GPA_ROBOT)
    result = invoke("solve", path, "--loads", "weight", "--num-steps", 8)
    assert result.exit_code == 3, result.output
    assert result.stderr.startswith("Error: the equilibrium solve did not converge")
    assert "Likely causes:" in result.stderr
    assert "tube 'only': EI = 2.06e-11 N m^2 with OD/ID 2/1.7 mm means E = 55 Pa" in result.stderr
    assert "was E given in GPa instead of Pa" in result.stderr
    # `info` shows the same warning before anything is solved
    result = invoke("info", path)
    assert result.exit_code == 0 and "warning: tube 'only': EI = 2.06e-11" in result.stdout


def test_unsupported_figure_type_is_reported_before_solving(monkeypatch):
    import ctr_jax._shooting._solve as shooting

    def no_solve(*args, **kwargs):
        raise AssertionError("solved before checking the output file names")

    monkeypatch.setattr(shooting, "solve", no_solve)
    for option in ("--plot", "--plot-profiles"):
        result = invoke("solve", "huang2017", option, "x.jpgg")
        assert result.exit_code == 1, result.output
        assert result.stderr.startswith(f"Error: {option}: unsupported figure file type '.jpgg'")
        assert result.stderr.count("\n") == 1


def assert_fits_80_columns(text):
    for line in text.splitlines():
        assert len(line.rstrip()) <= 80, line


def test_info_and_solve_tables_fit_80_columns_and_read_plainly():
    for name in ("nitinol3", "huang2017", "comet_nylon"):
        result = invoke("info", name)
        assert result.exit_code == 0, result.output
        assert_fits_80_columns(result.stdout)
        assert "Error" not in result.stdout and "warning" not in result.stdout
    text = invoke("info", "nitinol3").stdout
    # each row on one line: no cell wraps
    assert re.search(r"outer +100 +0-60 mm: straight; 60-100 mm: 6\.667 1/m", text)
    assert re.search(r"home +-30, -70, -120 +0, 0, 0", text)
    assert re.search(r"gravity +tubes' weight \(g = \(0, 0, -9\.81\) m/s\^2\)", text)
    assert "0-84 mm: 16.67 1/m" in invoke("info", "huang2017").stdout  # fully curved: no empty section

    result = invoke("solve", "nitinol3", "--joints", "home", "--loads", "gravity", "--gravity", "--num-steps", 16)
    assert result.exit_code == 0, result.output
    assert_fits_80_columns(result.stdout)
    text = result.stdout
    assert re.search(r"joint set +'home' *\n", text) and re.search(r"translation \[mm\] +\(-30\.000, -70", text)
    assert re.search(r"loads +set 'gravity': tubes' weight", text)
    assert re.search(r"gravity \[m/s\^2\] +\(0, 0, -9\.807\): set 'gravity' and --gravity, once", text)
    assert re.search(r"converged +yes, \d+ Newton steps, residual", text)


def clean_env(**changes):
    """This process's environment without cache settings, plus `changes`."""
    env = {k: v for k, v in os.environ.items()
           if k not in ("JAX_COMPILATION_CACHE_DIR", "EQX_ON_ERROR", "CTR_JAX_CACHE_DIR", "XDG_CACHE_HOME")}
    return {**env, **changes}


def test_the_command_line_keeps_its_compiled_programs(tmp_path):
    """The real `ctr-jax` process (`python -m ctr_jax`) uses JAX's persistent compilation cache."""
    args = ["solve", "huang2017", "--rotation-deg", "-30,30", "--tip-force", "0,5,0", "--num-steps", "8", "--json"]
    env = clean_env(XDG_CACHE_HOME=str(tmp_path / "xdg"))
    runs = [subprocess.run([sys.executable, "-m", "ctr_jax", *args], env=env, cwd=tmp_path, capture_output=True,
                           text=True, timeout=300) for _ in range(2)]
    for run in runs:
        assert run.returncode == 0, run.stderr
    folder = tmp_path / "xdg" / "ctr_jax" / "jax"
    # the solver's search program is cached (no host callbacks in it), not only the small eager ones
    assert any(path.name.startswith("jit__solve_search") for path in folder.iterdir()), sorted(folder.iterdir())
    assert json.loads(runs[1].stdout)["tip_position"] == json.loads(runs[0].stdout)["tip_position"]

    # CTR_JAX_CACHE_DIR moves the cache, CTR_JAX_CACHE_DIR=off turns it off
    check = ("import jax, ctr_jax._cli._app as cli; folder = cli._enable_compilation_cache(); "
             "print(folder, jax.config.jax_compilation_cache_dir)")
    elsewhere = tmp_path / "elsewhere"
    for setting, expected in ((str(elsewhere), f"{elsewhere} {elsewhere}"), ("off", "None None")):
        out = subprocess.run([sys.executable, "-c", check], capture_output=True, text=True, timeout=120,
                             env=clean_env(CTR_JAX_CACHE_DIR=setting))
        assert out.stdout.strip() == expected, out.stderr


def test_ik_reaches_a_reference_tip_under_its_load_and_flags_an_unreachable_one():
    # the tip of the paper's Table 1 row (-30, 30 deg, tip force 0, 5, 0 N), from another start
    target = "0,-0.0314903,0.0742967"
    result = invoke("ik", "huang2017", "--target", target, "--tip-force", "0,5,0", "--rotation-deg", "0,60",
                    "--table-size", "16", "--json")
    assert result.exit_code == 0, result.output
    data = json.loads(result.stdout)
    assert data["converged"] is True and data["stable"] is True and data["position_error"] <= 1e-6
    # an independent solve at the joints found puts the loaded tip on the target
    check = invoke("solve", "huang2017", "--translation", ",".join(map(repr, data["translation"])),
                   "--rotation-deg", ",".join(repr(float(np.rad2deg(a))) for a in data["rotation"]),
                   "--tip-force", "0,5,0", "--json")
    assert check.exit_code == 0, check.output
    np.testing.assert_allclose(json.loads(check.stdout)["tip_position"], [0, -0.0314903, 0.0742967], atol=2e-6)
    far = invoke("ik", "huang2017", "--target", "0,0,0.5", "--table-size", "16")
    assert far.exit_code == 3 and "not reached" in far.stderr
