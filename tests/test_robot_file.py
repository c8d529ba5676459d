"""Robot files: presets, save -> load round trips, and errors that name the file, the key and the rule."""

import math
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import rich.console

import ctr_jax as ctr
import ctr_jax._io._robot_file as robot_file
from ctr_jax._io._robot_file import (
    RobotFileError,
    list_presets,
    load_robot,
    load_robot_file,
    parse_robot_toml,
    save_robot,
)
from helpers import REFERENCE_EI, REFERENCE_GJ, REFERENCE_KAPPA, REFERENCE_LENGTH, reference_robot


def assert_same_tree(a, b):
    leaves_a, tree_a = jax.tree_util.tree_flatten(a)
    leaves_b, tree_b = jax.tree_util.tree_flatten(b)
    assert tree_a == tree_b
    for x, y in zip(leaves_a, leaves_b):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def named(robot, names):
    """`robot` with these tube names (a robot file passes its names into Tube.name)."""
    return ctr.Robot(tubes=[tube.with_name(name) for tube, name in zip(robot.tubes, names)])


def test_presets_are_listed_and_load():
    assert {"huang2017", "nitinol3", "comet_nylon"} <= set(list_presets())
    for name in list_presets():
        content = load_robot_file(name)
        assert content.name == name and content.description
        assert len(content.tube_names) == content.robot.num_tubes
        assert content.joints, f"preset {name} has no joint set"


def test_huang2017_preset_is_the_papers_robot():
    content = load_robot_file("huang2017")
    assert_same_tree(content.robot, named(reference_robot(), ("outer", "inner")))
    for tube in content.robot.tubes:
        assert float(tube.length) == REFERENCE_LENGTH
        assert float(tube.section_curvatures[1, 0]) == REFERENCE_KAPPA
        assert float(tube.bending_stiffness) == REFERENCE_EI
        assert float(tube.torsional_stiffness) == REFERENCE_GJ
    np.testing.assert_allclose(np.rad2deg(content.joints["reference"].rotation), [-30, 30])
    np.testing.assert_array_equal(content.loads["fy_5N"].tip_force, [0, 5, 0])
    assert list(content.loads) == ["unloaded", "fy_1N", "fy_5N", "fy_minus_5N", "fx_1N", "fx_5N",
                                   "fz_minus_1N"]


def test_nylon_preset_uses_the_nominal_values():
    content = load_robot_file("comet_nylon")
    e, g = 1935e6, 1935e6 / 4
    nominal = zip((3.30e-3, 2.64e-3, 1.98e-3), (2.792e-3, 2.132e-3, 1.472e-3), (0.09, 0.17, 0.25),
                  (17, 22, 29))
    for tube, (od, id_, straight, kappa) in zip(content.robot.tubes, nominal):
        second_moment = math.pi * (od**4 - id_**4) / 64
        np.testing.assert_allclose(float(tube.bending_stiffness), e * second_moment, rtol=1e-12)
        np.testing.assert_allclose(float(tube.torsional_stiffness), g * 2 * second_moment, rtol=1e-12)
        area = math.pi * (od**2 - id_**2) / 4
        np.testing.assert_allclose(float(tube.linear_density), 1010 * area, rtol=1e-12)
        np.testing.assert_allclose(float(tube.length), straight + 0.05, rtol=1e-12)
        np.testing.assert_allclose(float(tube.length - tube.section_starts[1]), 0.05, atol=1e-15)
        assert float(tube.section_curvatures[1, 0]) == kappa
    assert content.loads["gravity"].tube_distributed_force is not None


def test_nitinol_preset_is_nested_and_realistic():
    robot = load_robot("nitinol3")
    assert robot.num_tubes == 3
    for tube in robot.tubes:
        assert 0.4e-3 <= float(tube.outer_diameter) <= 2.1e-3
        assert 0.1 <= float(tube.length) <= 0.25
        g_over_e = float(tube.torsional_stiffness / tube.bending_stiffness) / 2  # GJ/EI = 2G/E
        np.testing.assert_allclose(g_over_e, 1 / (2 * 1.33), rtol=1e-12)


@pytest.mark.parametrize("name", ["huang2017", "nitinol3", "comet_nylon"])
def test_presets_round_trip(tmp_path, name):
    content = load_robot_file(name)
    path = tmp_path / f"{name}.toml"
    content.save(path)
    again = load_robot_file(path)
    assert_same_tree(again.robot, content.robot)
    assert list(again.joints) == list(content.joints) and list(again.loads) == list(content.loads)
    for key in content.joints:
        assert_same_tree(again.joints[key], content.joints[key])
    for key in content.loads:
        assert_same_tree(again.loads[key], content.loads[key])
    assert (again.name, again.description, again.tube_names) == (content.name, content.description,
                                                                  content.tube_names)


def test_general_robot_round_trips_and_solves_the_same(tmp_path):
    outer = ctr.Tube(length=0.084, curved_length=0.084, curvature=1 / 0.060, bending_stiffness=0.0202,
                     torsional_stiffness=0.0156)
    inner = ctr.Tube.from_sections(0.1, [0.0, 0.03, 0.07], [[0.0, 0.0], [5.0, -1.5], [1 / 0.06, 0.3]],
                                   0.0202, 0.0156, outer_diameter=1.1e-3, inner_diameter=0.3e-3,
                                   linear_density=0.0123)
    robot = ctr.Robot(tubes=(outer, inner))
    joints = {"a": ctr.Joints(jnp.array([0.0, -0.016]), jnp.array([-0.1, 2.9]))}
    loads = {"mixed": ctr.Loads(
        tip_force=jnp.array([0.1, -0.2, 0.3]), tip_moment=jnp.array([0.0, 0.01, 0.002]),
        point_force_positions=jnp.array([0.03]), point_forces=jnp.array([[0.0, 0.2, 0.0]]),
        distributed_force=jnp.array([0.0, 0.0, -0.5]),
        tube_distributed_force=jnp.array([[0.0, 0.1, 0.0], [0.0, 0.0, -0.2]]))}
    path = tmp_path / "general.toml"
    save_robot(robot, path, joints=joints, loads=loads, description='quotes " and \\ and ü',
               tube_names=("o", "i"))
    content = load_robot_file(path)
    assert_same_tree(content.robot, named(robot, ("o", "i")))
    assert_same_tree(content.joints["a"], joints["a"])
    assert_same_tree(content.loads["mixed"], loads["mixed"])
    assert content.description == 'quotes " and \\ and ü' and content.name == "general"
    assert "# N m^2" in path.read_text()  # units in comments


def test_saved_robot_gives_the_same_equilibrium(tmp_path):
    content = load_robot_file("huang2017")
    path = tmp_path / "copy.toml"
    save_robot(content.robot, path, joints=content.joints, loads=content.loads)
    again = load_robot_file(path)
    for key in ("reference",):
        a = ctr.solve(content.robot, content.joints[key], content.loads["fy_5N"])
        b = ctr.solve(again.robot, again.joints[key], again.loads["fy_5N"])
        np.testing.assert_array_equal(a.tip_position, b.tip_position)
        np.testing.assert_allclose(np.asarray(b.tip_position) * 1e3, [0, -31.4903, 74.2967], atol=1e-3)


def test_the_documented_example_file_parses():
    example = re.search(r"```toml\n(.*?)```", robot_file.__doc__, re.S).group(1)
    content = parse_robot_toml(example, "example.toml")
    assert content.tube_names == ("outer", "inner")
    inner = content.robot.tubes[1]
    np.testing.assert_array_equal(inner.section_curvatures, [[0.0, 0.0], [8.0, 0.0], [12.0, 2.0]])
    np.testing.assert_allclose(float(inner.bending_stiffness), 50e9 * math.pi * (1e-3**4 - 0.8e-3**4) / 64)
    assert content.loads["pushed"].tube_distributed_force.shape == (2, 3)
    np.testing.assert_allclose(np.rad2deg(content.default_joints().rotation), [0.0, 90.0])


GOOD_TUBE = "length = 0.1\ncurved_length = 0.05\ncurvature = 10.0\nbending_stiffness = 0.02\n" \
            "torsional_stiffness = 0.015\n"


def two_tubes(second: str, extra: str = "") -> str:
    return f"[[tubes]]\n{GOOD_TUBE}\n[[tubes]]\n{second}\n{extra}"


BAD_FILES = [
    (two_tubes(GOOD_TUBE.replace("10.0", '"abc"')), "tubes[1].curvature: must be a number (got 'abc')"),
    (two_tubes(GOOD_TUBE.replace("length = 0.1\n", "", 1)), "tubes[1].length: missing"),
    (two_tubes(GOOD_TUBE + "lenght = 0.2\n"), "tubes[1].lenght: unknown key (did you mean 'length'?)"),
    (two_tubes(GOOD_TUBE.replace("curved_length = 0.05", "curved_length = 0.5")),
     "tubes[1]: Tube.curved_length: must not exceed Tube.length"),
    (two_tubes("length = 0.05\ncurved_length = 0.01\ncurvature = 10.0\nbending_stiffness = 0.02\n"
               "torsional_stiffness = 0.015\n"),
     "tubes: Robot.tubes[1].length: an inner tube must be at least as long as its outer tube"),
    (two_tubes(GOOD_TUBE + "section_starts = [0.0]\nsection_curvatures = [[0.0, 0.0]]\n"),
     "tubes[1]: give the precurvature either as curved_length + curvature or as section_starts"),
    (two_tubes(GOOD_TUBE.replace("curved_length = 0.05\ncurvature = 10.0\n", "section_starts = [0.0, 0.05]\n"
                                 "section_curvatures = [[0.0, 0.0]]\n")),
     "tubes[1].section_curvatures: must be a list of lists of numbers (2 x 2)"),
    (two_tubes(GOOD_TUBE + "density = 6450.0\n"),
     "tubes[1].density: needs outer_diameter and inner_diameter"),
    (two_tubes(GOOD_TUBE.replace("bending_stiffness = 0.02\n", "")), "tubes[1].bending_stiffness: missing"),
    (two_tubes(GOOD_TUBE.replace("bending_stiffness = 0.02\ntorsional_stiffness = 0.015\n",
                                 "youngs_modulus = 50e9\nouter_diameter = 1e-3\ninner_diameter = 0.8e-3\n")),
     "tubes[1]: give exactly one of shear_modulus and poisson_ratio"),
    (two_tubes(GOOD_TUBE.replace("bending_stiffness = 0.02", "bending_stiffness = -0.02")),
     "tubes[1]: Tube.bending_stiffness: must be > 0 N m^2"),
    (two_tubes(GOOD_TUBE, "[joints.home]\nrotation_deg = [0.0, 1.0, 2.0]\n"),
     "joints.home.rotation_deg: must be a list of numbers (2)"),
    (two_tubes(GOOD_TUBE, "[joints.home]\ntranslation = [-0.01, 0.0]\n"),
     "joints.home: Joints.translation: nesting order broken"),
    (two_tubes(GOOD_TUBE, "[joints.home]\ntranslation = [0.0, 0.01]\n"),
     "joints.home: Joints.translation: every beta_i must be <= 0"),
    (two_tubes(GOOD_TUBE, "[joints.home]\nrotation = [0.0, 0.0]\nrotation_deg = [0.0, 0.0]\n"),
     "joints.home: give either rotation (rad) or rotation_deg (deg)"),
    (two_tubes(GOOD_TUBE, "[loads.push]\ntip_force = [0.0, 1.0]\n"),
     "loads.push.tip_force: must be a list of numbers (3)"),
    (two_tubes(GOOD_TUBE, "[loads.push]\ngravity = true\n"),
     "loads.push.gravity: Tube.linear_density: must be > 0 for gravity loads"),
    (two_tubes(GOOD_TUBE, "[loads.push]\npoint_forces = [[0.0, 1.0, 0.0]]\n"),
     "loads.push: point_force_positions and point_forces go together"),
    ("[[tubes]]\nlength = = 1\n", "invalid TOML: "),
    ("name = 'x'\n", "tubes: missing"),
    ("tube = []\n", "tube: unknown key (did you mean 'tubes'?)"),
]


@pytest.mark.parametrize("text, message", BAD_FILES, ids=[m.split(":")[0] + str(i) for i, (_, m) in
                                                          enumerate(BAD_FILES)])
def test_bad_files_name_file_key_and_rule(tmp_path, text, message):
    path = tmp_path / "robot.toml"
    path.write_text(text)
    with pytest.raises(RobotFileError) as error:
        load_robot(path)
    assert str(error.value).startswith(f"{path}: ")
    assert message in str(error.value)
    assert isinstance(error.value, ValueError)


def test_missing_file_and_unknown_preset():
    with pytest.raises(FileNotFoundError, match="no such robot file, and no preset of that name .*huang2017"):
        load_robot("no_such_robot.toml")
    with pytest.raises(FileNotFoundError, match="no preset named 'nope'"):
        robot_file.preset_path("nope")


def test_save_rejects_batched_joints(tmp_path):
    batched = ctr.Joints(jnp.zeros((3, 2)), jnp.zeros((3, 2)))
    with pytest.raises(ValueError, match=r"joints\['b'\]: expected arrays of shape \(2,\)"):
        save_robot(reference_robot(), tmp_path / "x.toml", joints={"b": batched})


def test_tube_names_pass_through_files_and_print_readably(tmp_path):
    content = load_robot_file("nitinol3")
    robot = content.robot
    assert tuple(t.name for t in robot.tubes) == ("outer", "middle", "inner") == content.tube_names
    assert robot.tube_names == content.tube_names
    text = str(robot)
    assert text.splitlines()[0] == "Robot: 3 tubes, outermost first"
    assert "L [mm]" in text and "EI [N m^2]" in text and "OD/ID [mm]" in text
    row = next(line for line in text.splitlines() if line.strip().startswith("outer"))
    assert "100" in row and "0-60 mm: straight; 60-100 mm: 6.667 1/m" in row and "2/1.7" in row
    assert "Tube('inner', L = 250 mm" in repr(robot.tubes[2])
    # in a rich console: the same rows as a table
    console = rich.console.Console(record=True, width=80)
    console.print(robot)
    console.print(ctr.load_robot("comet_nylon"))  # wider diameters
    rendered = console.export_text()
    assert "Robot: 3 tubes, outermost first" in rendered and "[N m^2]" in rendered and "[mm]" in rendered
    assert max(map(len, rendered.splitlines())) <= 80  # fits a default terminal
    assert "60-100 mm: 6.667 1/m" in rendered and "190-250 mm: 12.5 1/m" in rendered
    assert "2.64/2.132" in rendered and "…" not in rendered  # nothing cut short
    # names survive a save and load; an unnamed robot stays unnamed
    path = tmp_path / "named.toml"
    save_robot(robot, path)
    assert load_robot_file(path).robot.tube_names == ("outer", "middle", "inner")
    unnamed = ctr.Robot(tubes=[t.with_name(None) for t in robot.tubes])
    assert unnamed.tube_names == ("tube0", "tube1", "tube2") and "tube1" in str(unnamed)
    save_robot(unnamed, path)
    assert "name = " not in path.read_text().split("[[tubes]]", 1)[1]
    assert_same_tree(load_robot(path), unnamed)
    with pytest.raises(TypeError, match="Tube.name"):
        ctr.Tube(0.1, 0.05, 10.0, 0.02, 0.015, name=3)


def test_usual_tube_reads_back_its_curvature_and_curved_length():
    tube = ctr.Tube(0.1, 0.04, 12.5, 0.02, 0.015)
    assert float(tube.curvature) == 12.5 and float(tube.curved_length) == pytest.approx(0.04, abs=1e-15)
    straight = ctr.Tube(0.1, 0.0, 0.0, 0.02, 0.015)
    assert float(straight.curvature) == 0.0 and float(straight.curved_length) == 0.0
    # a copy with other arrays (as calibration makes) reads back its own values
    bent_more = ctr.Tube.from_sections(0.1, tube.section_starts, tube.section_curvatures * 2, 0.02, 0.015)
    assert float(bent_more.curvature) == 25.0
    # under jit the properties are traced values of the same meaning
    assert float(jax.jit(lambda t: t.curvature * t.curved_length)(tube)) == pytest.approx(0.5)
    general = ctr.Tube.from_sections(0.1, [0.0, 0.03, 0.07], [[0.0, 0.0], [5.0, -1.5], [1 / 0.06, 0.3]], 0.02, 0.015)
    with pytest.raises(ValueError, match=r"Tube.curvature: this tube has a general precurvature profile \(3 sections"):
        general.curvature
    twisted = ctr.Tube.from_sections(0.1, [0.0, 0.05], [[0.0, 0.0], [5.0, 1.0]], 0.02, 0.015)
    with pytest.raises(ValueError, match="Tube.curved_length: this tube has a general"):
        twisted.curved_length
