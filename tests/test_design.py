"""`ctr.design` against analytic design answers (the twin-tube snap thresholds, a circular arc), its
derivatives against central finite differences, infeasible tasks and bad input."""

import jax.numpy as jnp
import numpy as np
import pytest

import ctr_jax as ctr
from ctr_jax._design._evaluate import evaluate
from ctr_jax._design._space import design_space

KAPPA, EI, GJ = 10.0, 0.02, 0.015
LAMBDA = KAPPA * np.sqrt(EI / GJ)  # 1/m: the relative twist's wavenumber at the half-turn
CRITICAL_OVERLAP = np.pi / 2 / LAMBDA  # m: two fully curved identical tubes snap beyond it
SOLVER = ctr.ShootingSolver(num_steps=48)  # one setting for every design here: one compiled model per shape
NO_TARGETS = ctr.DesignTask(np.zeros((0, 3)), translation_min=[0.0, 0.0], translation_max=[0.0, 0.0])


def twin(length, curved_length, curvature=KAPPA):
    tube = ctr.Tube(length=length, curved_length=curved_length, curvature=curvature, bending_stiffness=EI,
                    torsional_stiffness=GJ)
    return ctr.Robot((tube, tube))


def test_longest_snap_free_twin_with_a_straight_part_is_the_analytic_critical_length():
    """Two identical tubes, curved length L = 0.6 L_crit at their tips, the straight length T free (through
    the tubes' length): the half-turn is stable iff lambda T tan(lambda L) < 1. Asked for the longest
    snap-free robot, `design` lands on T* = 1 / (lambda tan(lambda L)); the certificate (independent of
    the surrogate) agrees on both sides of it (2% off: at the limit itself the bifurcation is marginal)."""
    curved = 0.6 * CRITICAL_OVERLAP
    expected = curved + 1 / (LAMBDA * np.tan(LAMBDA * curved))
    result = ctr.design(twin(1.2 * curved, curved), NO_TARGETS, free=["length[0,1]"],
                        bounds={"length[0,1]": (1.05 * curved, 3 * curved)}, maximise="length[0,1]", solver=SOLVER,
                        certify=False)
    assert result.converged and not result.violated
    np.testing.assert_allclose(result.parameters["length[0,1]"], expected, rtol=1e-3)
    within, beyond = (ctr.snap_free_certificate(twin(factor * expected, curved), [0.0, 0.0], [0.0, 0.0],
                                                rotations_per_tube=8, num_starts=12) for factor in (0.98, 1.02))
    assert within.snap_free and within.fraction == 1.0 and within.num_stable.shape == (1, 8)
    assert not beyond.snap_free and beyond.num_stable.max() >= 2


def test_largest_snap_free_curvature_of_fully_curved_twins_is_the_analytic_one():
    """No straight part: the half-turn is stable iff L kappa sqrt(EI/GJ) < pi/2, so for L fixed the largest
    snap-free precurvature is pi / (2 L sqrt(EI/GJ))."""
    length = 0.1
    expected = np.pi / 2 / (length * np.sqrt(EI / GJ))
    result = ctr.design(twin(length, length, 0.5 * expected), NO_TARGETS, free=["curvature[0,1]"],
                        bounds={"curvature[0,1]": (1.0, 2 * expected)}, maximise="curvature[0,1]", solver=SOLVER,
                        certify=False)
    assert result.converged and not result.violated
    np.testing.assert_allclose(result.parameters["curvature[0,1]"], expected, rtol=1e-3)
    assert result.certificate is None and not result.snap_free  # not checked: never reported snap-free


def arc_tip(curvature, length, rotation):
    """The tip of a fully curved tube (a circular arc; ctr_jax bends it towards -y at rotation 0)."""
    local = np.array([0.0, -(1 - np.cos(curvature * length)) / curvature, np.sin(curvature * length) / curvature])
    c, s = np.cos(rotation), np.sin(rotation)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ local


def one_tube(curvature):
    return ctr.Robot((ctr.Tube.from_geometry(0.1, 0.1, curvature, 1.2e-3, 1.0e-3, 60e9, poisson_ratio=0.33),))


ONE_TUBE_TASK_RANGE = dict(translation_min=[0.0], translation_max=[0.0])
# one target's starting joints (the default, inverse kinematics, has tests of its own)
START = ctr.Joints([[0.0]], [[0.0]])


def test_one_tube_task_whose_answer_is_a_circular_arc_recovers_the_curvature():
    target = arc_tip(8.0, 0.1, 0.3)
    task = ctr.DesignTask(target, **ONE_TUBE_TASK_RANGE, position_tolerance=1e-6)
    result = ctr.design(one_tube(5.0), task, free=["curvature"], bounds={"curvature": (2.0, 20.0)}, solver=SOLVER,
                        certify=False, joints=START)
    assert result.converged and result.reached.all() and not result.violated
    np.testing.assert_allclose(result.parameters["curvature[0]"], 8.0, rtol=1e-6)
    np.testing.assert_allclose(np.mod(float(result.joints.rotation[0, 0]), 2 * np.pi), 0.3, atol=1e-6)
    assert result.position_error[0] < 1e-6


def test_a_task_no_design_in_the_bounds_meets_is_reported_infeasible_naming_the_constraint():
    """A target beyond the tube's reach for every curvature in the bounds (the arc's chord is at most
    the tube length): not reached, the violated constraint named, the closest design returned."""
    task = ctr.DesignTask([0.09, 0.0, 0.05], **ONE_TUBE_TASK_RANGE)
    result = ctr.design(one_tube(5.0), task, free=["curvature"], bounds={"curvature": (2.0, 20.0)}, solver=SOLVER,
                        certify=False, max_evaluations=60, joints=START, reseed_joints=0)
    assert not result.feasible and not result.reached[0]
    assert "reach[0]" in result.violated
    assert result.position_error[0] > 0.01


def test_the_strain_limit_binds_where_the_target_asks_for_more_curvature():
    """The arc through the target needs curvature 8/m; with a strain limit that allows only 5/m
    (kappa D / 2 <= max_strain, D = 1.2 mm) the design keeps kappa <= 5/m and reports the target missed."""
    task = ctr.DesignTask(arc_tip(8.0, 0.1, 0.3), **ONE_TUBE_TASK_RANGE)
    material = ctr.Material(max_strain=5.0 * 1.2e-3 / 2)
    result = ctr.design(one_tube(3.0), task, free=["curvature"], bounds={"curvature": (2.0, 20.0)}, solver=SOLVER,
                        materials=material, certify=False, max_evaluations=60, joints=START, reseed_joints=0)
    assert result.parameters["curvature[0]"] <= 5.0 * (1 + 1e-4)
    assert not result.feasible and "reach[0]" in result.violated
    assert result.constraints["strain[0]"] <= 1e-2


def two_tube_geometry():
    outer = ctr.Tube.from_geometry(0.09, 0.04, 12.0, 2.2e-3, 1.8e-3, 60e9, poisson_ratio=0.33)
    inner = ctr.Tube.from_geometry(0.14, 0.05, 16.0, 1.6e-3, 1.2e-3, 60e9, poisson_ratio=0.33)
    return ctr.Robot((outer, inner))


def test_derivatives_of_the_constraints_agree_with_central_finite_differences():
    """Tip position, tangent, keep-out gap and margin at a loaded target, and the margin at a snap sample,
    with respect to every free parameter and the target's joints: the implicit derivatives against
    central differences of re-solved equilibria (step 1e-6 relative), relative 1e-5."""
    robot = two_tube_geometry()
    free = ["curvature[0]", "curved_length[1]", "length[0]", "outer_diameter[1]", "inner_diameter[0]"]
    space = design_space(robot, free, {name: (1e-4, 1.0) if "diameter" in name else (1e-3, 50.0) for name in free})
    x0 = jnp.asarray(space.start)
    q0 = jnp.array([[-0.01, -0.03, 0.2, 1.4]])
    force = jnp.array([[0.1, -0.15, 0.05]])
    keep = (jnp.array([[0.0, 0.02, 0.06]]), jnp.array([[0.01, 0.03, 0.08]]), jnp.array([0.004]))
    snap_q = jnp.array([[-0.005, -0.02, 0.0, np.pi]])
    loads = ctr.Loads()
    solver = ctr.ShootingSolver(num_steps=48, rtol=1e-13, atol=1e-13)

    def run(x, q, guesses):
        return evaluate(x, q, guesses, force, keep, snap_q, loads, space.map, robot, solver)

    targets, snaps, _, _ = run(x0, q0, jnp.full((1, 4), jnp.nan))
    assert bool(targets.converged[0]) and bool(targets.stable[0]) and bool(snaps.converged[0])
    guesses = targets.unknowns
    z0 = np.concatenate([np.asarray(x0), np.asarray(q0[0])])
    p = x0.shape[0]
    for column in range(z0.shape[0]):
        step = 1e-6 * max(abs(z0[column]), 1e-2)
        values = []
        for sign in (1, -1):
            z = z0.copy()
            z[column] += sign * step
            t, s, _, _ = run(jnp.asarray(z[:p]), jnp.asarray(z[None, p:]), guesses)
            values.append((t.position[0], t.tangent[0], t.keep_out[0], t.margin[0], s.margin[0]))
        fd = [(a - b) / (2 * step) for a, b in zip(*values)]
        exact = (targets.d_position[0, :, column], targets.d_tangent[0, :, column], targets.d_keep_out[0, :, column],
                 targets.d_margin[0, column], snaps.d_margin[0, column] if column < p else 0.0)
        for name, f, e, size in zip(("position", "tangent", "keep_out", "margin", "snap margin"), fd, exact,
                                    (1e-3, 1e-2, 1e-3, 1.0, 1.0)):
            np.testing.assert_allclose(e, f, rtol=1e-5, atol=1e-6 * size / max(abs(z0[column]), 1e-2),
                                       err_msg=f"{name} by {(free + ['beta0', 'beta1', 'alpha0', 'alpha1'])[column]}")


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        (dict(free=["curvture"], bounds={}), "did you mean 'curvature'"),
        (dict(free=["curvature"], bounds={"curvature": (9.0, 3.0)}), "bounds inverted"),
        (dict(free=["curvature"], bounds={}), "no bounds for the free parameter 'curvature'"),
        (dict(free=["curvature[3]"], bounds={}), "tube index out of range"),
        (dict(free=["curvature"], bounds={"curvature": (1.0, 9.0), "length": (0.1, 0.2)}), "not free parameters"),
        (dict(free=["curvature"], bounds={"curvature": (1.0, 9.0)}, maximise="length"), "is not one free parameter"),
        (dict(free=["curvature"], bounds={"curvature": (1.0, 9.0)}, clearance=-1e-4), "clearance"),
        (dict(free=["curvature"], bounds={"curvature": (1.0, 9.0)}, snap_rotations=0), "design.snap_rotations"),
        (dict(free=["outer_diameter"], bounds={"outer_diameter": (-1.0, 9.0)}), "must be > 0 m"),
    ],
)
def test_bad_design_arguments_raise_errors_naming_the_field(kwargs, message):
    task = ctr.DesignTask([0.0, 0.0, 0.1], **ONE_TUBE_TASK_RANGE)
    with pytest.raises(ValueError, match=message):
        ctr.design(one_tube(5.0), task, **kwargs)


@pytest.mark.parametrize(
    ("build", "message"),
    [
        (lambda: ctr.DesignTask([np.nan, 0.0, 0.1], [0.0], [0.0]), "DesignTask.targets: must be finite"),
        (lambda: ctr.DesignTask([0.0, 0.0, 0.1], [-0.01], [-0.02]), "bounds inverted"),
        (lambda: ctr.DesignTask([0.0, 0.0, 0.1], [0.01], [0.02]), "translations are <= 0"),
        (lambda: ctr.DesignTask([0.0, 0.0, 0.1], [0.0], [0.0], cone_deg=95), "DesignTask.cone_deg"),
        (lambda: ctr.DesignTask([0.0, 0.0, 0.1], [0.0], [0.0], min_margin=-1), "DesignTask.min_margin"),
        (lambda: ctr.Material(max_strain=-0.01), "Material.max_strain"),
        (lambda: ctr.KeepOut([0, 0, 0], radius=0), "DesignTask.keep_out.radius"),
    ],
)
def test_bad_task_input_raises_errors_naming_the_field(build, message):
    with pytest.raises(ValueError, match=message):
        build()


def test_task_from_toml(tmp_path):
    path = tmp_path / "task.toml"
    path.write_text("targets = [[0.01, 0.0, 0.09], [0.0, 0.01, 0.1]]\napproach = [0.0, 0.0, 1.0]\n"
                    "tip_forces = [0.2, 0.0, 0.0]\ntranslation_min = [-0.05, -0.08]\ntranslation_max = [0.0, 0.0]\n"
                    "min_margin = 0.05\n[[keep_out]]\nstart = [0.0, 0.02, 0.05]\nradius = 0.005\n")
    task = ctr.DesignTask.from_toml(path)
    assert task.num_targets == 2 and task.num_tubes == 2
    np.testing.assert_array_equal(task.tip_forces, [[0.2, 0.0, 0.0]] * 2)
    np.testing.assert_array_equal(task.approach, [[0.0, 0.0, 1.0]] * 2)
    assert task.keep_out[0].radius == 0.005 and np.array_equal(task.keep_out[0].end, [0.0, 0.02, 0.05])
    path.write_text("targets = [0.0, 0.0, 0.1]\ntranslation_min = [0.0]\ntranslation_max = [0.0]\ncone = 3\n")
    with pytest.raises(ValueError, match="unknown key"):
        ctr.DesignTask.from_toml(path)



def test_cli_designs_from_a_design_file_and_writes_the_robot_report_and_figure(tmp_path):
    """`ctr-jax design`: the circular-arc task from a design file (robot file beside it, inverse kinematics
    for the starting joints): exit 0, the designed robot file with curvature 8/m and the target's joints,
    a report that says the task is met, a PNG."""
    from typer.testing import CliRunner

    from ctr_jax._cli._app import app

    ctr.save_robot(one_tube(5.0), tmp_path / "start.toml")
    target = arc_tip(8.0, 0.1, 0.3)
    (tmp_path / "task.toml").write_text(
        f"targets = [{', '.join(map(repr, target.tolist()))}]\ntranslation_min = [0.0]\ntranslation_max = [0.0]\n"
        "position_tolerance = 1e-6\n[design]\nrobot = \"start.toml\"\nfree = [\"curvature\"]\n"
        "[design.bounds]\ncurvature = [2.0, 20.0]\n")
    result = CliRunner().invoke(app, ["design", str(tmp_path / "task.toml"), "--out", str(tmp_path / "out"),
                                      "--num-steps", "48", "--no-certify", "--no-progress"])
    assert result.exit_code == 0, result.output
    assert "design meets the task: 1 / 1 targets reached" in result.output
    designed = ctr.load_robot_file(tmp_path / "out" / "designed.toml")
    np.testing.assert_allclose(float(designed.robot.tubes[0].curvature), 8.0, rtol=1e-6)
    assert "target_0" in designed.joints
    assert (tmp_path / "out" / "design.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "reached" in (tmp_path / "out" / "report.txt").read_text()
    missing = CliRunner().invoke(app, ["design", str(tmp_path / "start.toml"), "--out", str(tmp_path / "x")])
    assert missing.exit_code == 1 and "missing the [design] table" in missing.output + str(missing.stderr)
