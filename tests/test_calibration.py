"""Calibration from measured tip positions, and the loader for the COMET lab's NDI recordings.

The data under tests/data/comet_synthetic are synthetic recordings in the lab's CSV format, generated
from the model by tests/data/comet_synthetic/make_synthetic.py (truth in truth.json): a nylon
three-tube robot under gravity, a known registration, 0.1 mm noise per configuration. They test the
loader and the bookkeeping of a fit (registration, sessions, gravity, left-out measurements) on data of
the lab's format; the fits against data the library did not make (the SciPy solver's) are the tests
of the last part of this file.
"""

import dataclasses
import json
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ctr_jax as ctr
from ctr_jax._inverse._calibration import _parse_fit, calibrate, predict_tip_positions, rigid_registration
from ctr_jax.datasets import comet_joints, load_comet_dataset, load_comet_session
from helpers import reference_robot, tube_specs

DATA = Path(__file__).parent / "data" / "comet_synthetic"
TRUTH = json.loads((DATA / "truth.json").read_text())
THREE_TUBES = "3Tube_rotation/2000-01-01_00-00-00"
TWO_TUBES = "2Tube_rotation/2000-01-02_00-00-00"
# the fits here test recovery and bookkeeping at stable configurations: the search and the stability
# test only (no stabilising stages compiled); the default stability="ensure" is tested by
# test_a_starting_equilibrium_that_is_unstable_is_fitted_on_its_stable_shape and, on the recordings, by
# the calibration guide's example (tests/test_docs_examples.py)
SEARCH_ONLY = ctr.ShootingSolver(num_steps=16, stability="check")


def nylon_robot(curvatures) -> ctr.Robot:
    """The generator's robot (COMET geometry, nylon-12) with the given precurvatures (1/m)."""
    geometry = ((0.140, 3.30e-3, 2.792e-3), (0.220, 2.64e-3, 2.132e-3), (0.300, 1.98e-3, 1.472e-3))
    return ctr.Robot([ctr.Tube.from_geometry(length, 0.05, kappa, od, id_, 1935e6, shear_modulus=1935e6 / 4,
                                             density=1010.0)
                      for (length, od, id_), kappa in zip(geometry, curvatures)])


def rotation_angle_deg(a, b) -> float:
    cosine = (np.trace(np.asarray(a).T @ np.asarray(b)) - 1) / 2
    return float(np.rad2deg(np.arccos(np.clip(cosine, -1, 1))))


# --------------------------------------------------------------------------------------------- loader


def test_loader_reads_synthetic_sessions():
    sessions = load_comet_dataset(DATA)
    assert sorted(sessions) == sorted(TRUTH["sessions"])
    for name, session in sessions.items():
        truth = TRUTH["sessions"][name]
        assert session.name == name
        assert session.num_tubes == (3 if name == THREE_TUBES else 2)
        assert session.skipped == tuple(truth["skipped"])  # every frame PartiallyOutOfVolume: dropped
        assert session.num_configurations == len(truth["tip_positions"])
        assert sorted(set(session.index) | set(session.skipped)) == list(range(len(session.sequence_rho)))
        np.testing.assert_array_equal(session.sequence_rho[session.index], session.rho)
        assert np.all(session.num_frames == 20)
        np.testing.assert_allclose(session.rho, truth["rho"], atol=1e-12)  # mm -> m
        np.testing.assert_allclose(session.theta, truth["theta"], atol=1e-12)  # deg -> rad
        # tip in the home frame, averaged over 20 frames of 0.02 mm noise (std of the mean 4.5 um)
        np.testing.assert_allclose(session.tip_positions, truth["tip_positions"], atol=2e-5)
        assert 1e-5 < np.median(session.tip_spread) < 6e-5
        assert session.gcode[0] == "G0 X0 Y0 Z0 A0 B0 C0\\n"
    two = sessions[TWO_TUBES]
    np.testing.assert_array_equal(two.rho[:, 2], two.rho[:, 1])


def test_loader_tip_rotations_are_the_tip_tool_in_the_home_frame():
    from scipy.spatial.transform import Rotation

    for name, session in load_comet_dataset(DATA).items():
        rows = [line.split(",") for line in (DATA / name).with_suffix(".csv").read_text().splitlines()]
        first_frames = [rows[20 * k] for k in session.index]  # the generator keeps each tool still
        quaternion = lambda row, i: [float(row[j]) for j in (i + 1, i + 2, i + 3, i)]  # noqa: E731 (scalar last)
        expected = np.stack([(Rotation.from_quat(quaternion(r, 20)).inv() * Rotation.from_quat(quaternion(r, 11)))
                             .as_matrix() for r in first_frames])
        np.testing.assert_allclose(session.tip_rotations, expected, atol=1e-6)
        np.testing.assert_allclose(np.einsum("kji,kjl->kil", session.tip_rotations, session.tip_rotations),
                                   np.broadcast_to(np.eye(3), expected.shape), atol=1e-12)


def test_mean_rotation_of_symmetric_perturbations_is_the_centre():
    from scipy.spatial.transform import Rotation

    from ctr_jax._rotation import nearest_rotation

    centre = Rotation.from_rotvec([0.3, -1.1, 0.7])
    wobble = Rotation.from_rotvec(np.array([[0.2, 0.0, 0.0], [0.0, 0.15, 0.05]]))
    frames = np.concatenate([(centre * wobble).as_matrix(), (centre * wobble.inv()).as_matrix()])
    np.testing.assert_allclose(nearest_rotation(frames.sum(axis=0)), centre.as_matrix(), atol=1e-12)
    assert np.linalg.det(nearest_rotation(-np.eye(3))) > 0  # a proper rotation even for a reflection


def test_loader_rejects_malformed_files(tmp_path):
    lines = (DATA / TWO_TUBES).with_suffix(".csv").read_text().splitlines()
    folder = tmp_path / "3Tube_x"
    folder.mkdir()
    short = folder / "short.csv"
    short.write_text("\n".join(lines[:19]) + "\n")
    with pytest.raises(ValueError, match="not a multiple of 20"):
        load_comet_session(short)
    columns = folder / "columns.csv"
    columns.write_text("\n".join([lines[0].rsplit(",", 3)[0]] + lines[1:20]) + "\n")
    with pytest.raises(ValueError, match="row 1 has 23 columns"):
        load_comet_session(columns)
    mixed = folder / "mixed.csv"
    mixed.write_text("\n".join(lines[:19] + [lines[20]]) + "\n")  # a row of the next configuration
    with pytest.raises(ValueError, match="different joint values"):
        load_comet_session(mixed)
    with pytest.raises(FileNotFoundError):
        load_comet_dataset(tmp_path / "nothing")


def test_lab_joints_map_to_flush_ends():
    robot = nylon_robot(TRUTH["curvatures"])
    rho = np.array([[0.0, 0.0, 0.0], [0.010, 0.030, 0.045]])
    theta = np.deg2rad([[0.0, 0.0, 0.0], [10.0, -20.0, 30.0]])
    joints = comet_joints(rho, theta, robot, exposed_length=0.05)
    ends = np.asarray(joints.translation) + np.asarray(robot.lengths)
    np.testing.assert_allclose(ends, 0.05 + rho, atol=1e-15)  # tube i's distal end at e + rho_i
    np.testing.assert_array_equal(np.asarray(joints.rotation), theta)
    with pytest.raises(ValueError, match="beta_i would be > 0"):
        comet_joints(np.array([[0.095, 0.095, 0.095]]), np.zeros((1, 3)), robot, exposed_length=0.05)


# ---------------------------------------------------------------------------------------- calibration


def test_calibration_recovers_curvatures_and_registration():
    """80 configurations, 0.1 mm noise, curvatures started 15% off, registration unknown."""
    session = load_comet_session(DATA / f"{THREE_TUBES}.csv")
    truth = TRUTH["sessions"][THREE_TUBES]
    true_curvatures = np.array(TRUTH["curvatures"])
    start = nylon_robot(true_curvatures * np.array([1.15, 0.85, 1.15]))
    joints = session.joints(start, TRUTH["exposed_length"])
    m = session.num_configurations
    assert m == 80
    cal = calibrate(start, joints, jnp.asarray(session.tip_positions), fit=("curvature",),
                    gravity=jnp.asarray(TRUTH["gravity"]), registration=True,
                    guesses=jnp.zeros((m, 5)), solver=SEARCH_ONLY)
    assert bool(cal.converged)
    # a measurement whose equilibrium is not found at the starting values is left out, visibly
    assert np.sum(~np.asarray(cal.used)) <= 2
    np.testing.assert_array_equal(cal.solve_converged, cal.used)
    assert np.all(np.isnan(np.asarray(cal.residuals)[~np.asarray(cal.used)]))
    fitted = np.asarray(cal.parameters["curvature"])
    np.testing.assert_allclose(fitted, true_curvatures, rtol=0.01)
    np.testing.assert_allclose([t.section_curvatures[-1, 0] for t in cal.robot.tubes], fitted)
    # residual at the noise level: E|r|^2 = 3 sigma^2 (1 - P / 3M), sigma = 0.1 mm, P = 9
    expected = np.sqrt(3 * TRUTH["noise"] ** 2 * (1 - 9 / (3 * m)))
    assert 0.75 * expected < float(cal.rms) < 1.25 * expected
    assert float(cal.max_error) < 5 * expected
    np.testing.assert_allclose(np.linalg.norm(np.asarray(cal.residuals), axis=1) ** 2,
                               np.sum((np.asarray(cal.predictions) - session.tip_positions) ** 2, axis=1))
    assert rotation_angle_deg(cal.registration_rotation[0], truth["registration_rotation"]) < 0.2
    np.testing.assert_allclose(cal.registration_translation[0], truth["registration_translation"], atol=3e-4)
    # the covariance is consistent with the actual errors and says the fit is tight
    sigma = np.asarray(cal.standard_errors["curvature"])
    assert np.all(sigma > 0) and np.all(sigma < 0.01 * true_curvatures)
    assert np.all(np.abs(fitted - true_curvatures) < 4 * sigma), (fitted, sigma, float(cal.rms))
    assert cal.covariance.shape == (9, 9) and cal.parameter_names[-1] == "log curvature[2]"
    np.testing.assert_allclose(cal.covariance, cal.covariance.T, atol=1e-18)
    # the fitted model predicts the same tips again (registration and gravity included)
    predicted = predict_tip_positions(cal, joints, guesses=jnp.zeros((m, 5)), solver=SEARCH_ONLY)
    used = np.asarray(cal.used)
    np.testing.assert_allclose(np.asarray(predicted)[used], np.asarray(cal.predictions)[used], atol=1e-9)


def test_rigid_registration_is_exact_for_a_rigid_motion():
    rng = np.random.default_rng(3)
    points = rng.normal(size=(8, 3))
    w = np.array([0.3, -0.2, 0.9])
    angle = np.linalg.norm(w)
    k = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]]) / angle
    rotation = np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k
    targets = points @ rotation.T + np.array([1.0, -2.0, 0.5])
    targets[5] = np.nan  # ignored
    r, t = rigid_registration(jnp.asarray(points), jnp.asarray(targets))
    np.testing.assert_allclose(r, rotation, atol=1e-12)
    np.testing.assert_allclose(t, [1.0, -2.0, 0.5], atol=1e-12)


def test_fit_names():
    robot = nylon_robot(TRUTH["curvatures"])
    spec = _parse_fit(("torsion_ratio[0,1,2]", "tip_offset[1]", "tip_offset_z[2]", "rotation_offset"), robot, False)
    assert spec.names() == ("log torsion_ratio[0,1,2]", "tip_offset_x[1]", "tip_offset_y[1]", "tip_offset_z[1]",
                            "tip_offset_z[2]", "rotation_offset[0]", "rotation_offset[1]", "rotation_offset[2]")
    assert _parse_fit(("gravity_direction",), robot, True).size == 2


def test_calibrate_rejects_bad_arguments():
    robot = nylon_robot(TRUTH["curvatures"])
    joints = ctr.Joints(jnp.full((4, 3), -0.1), jnp.zeros((4, 3)))
    tips = jnp.zeros((4, 3))
    with pytest.raises(ValueError, match="unknown parameter 'stiffness'"):
        calibrate(robot, joints, tips, fit=("stiffness",))
    with pytest.raises(ValueError, match="tube index out of range"):
        calibrate(robot, joints, tips, fit=("curvature[3]",))
    with pytest.raises(ValueError, match="named twice"):
        calibrate(robot, joints, tips, fit=("curvature", "curvature[1]"))
    with pytest.raises(ValueError, match="needs gravity="):
        calibrate(robot, joints, tips, fit=("gravity_direction",))
    with pytest.raises(ValueError, match="'tip_mass' takes no tube index"):
        calibrate(robot, joints, tips, fit=("tip_mass[0]",), gravity=jnp.array([0.0, 0.0, -9.8]))
    with pytest.raises(ValueError, match="tip_mass: a tip mass needs gravity="):
        calibrate(robot, joints, tips, tip_mass=0.01)
    with pytest.raises(ValueError, match=r"measured_tip_positions: expected shape \(4, 3\)"):
        calibrate(robot, joints, tips[:3])
    with pytest.raises(ValueError, match="weights"):
        calibrate(robot, joints, tips, weights=-np.ones(4))
    with pytest.raises(ValueError, match="sessions"):
        calibrate(robot, joints, tips, sessions=np.zeros(3, int))
    with pytest.raises(ValueError, match="guesses"):
        calibrate(robot, joints, tips, guesses=jnp.zeros((4, 4)))
    with pytest.raises(ValueError, match="4 tubes, but the robot has 3"):
        calibrate(robot, ctr.Joints(jnp.full((4, 4), -0.1), jnp.zeros((4, 4))), tips)


def test_a_measurement_whose_solve_fails_is_left_out_and_the_fit_goes_on():
    # one measurement under a tip force no shooting solve survives (1 kN on nylon tubes): it must be
    # reported unused, not turn the derivatives into NaN or spoil the fit,
    # also while a rotation offset is fitted (the left-out measurement is solved at aligned planes)
    robot = nylon_robot(TRUTH["curvatures"])
    sub = ctr.Robot(robot.tubes[:2])
    rng = np.random.default_rng(5)
    m = 8
    rho = rng.uniform(0.0, 0.03, m)[:, None] + np.stack([np.zeros(m), rng.uniform(0.005, 0.04, m)], 1)
    joints = comet_joints(rho, rng.uniform(-0.5, 0.5, (m, 2)), sub, 0.05)
    force = np.zeros((m, 3))
    force[3] = [1e3, 0.0, 0.0]
    loads = ctr.Loads(tip_force=jnp.asarray(force))
    solver = ctr.ShootingSolver(num_steps=16, max_steps=12, stability="check")
    offset = jnp.asarray([0.0, 0.15])
    true_tips = np.asarray(jax.vmap(lambda j: ctr.solve(sub, ctr.Joints(j.translation, j.rotation + offset),
                                                        solver=solver, samples="tip").tip_position)(joints))
    start = ctr.Robot([eqx.tree_at(lambda t: t.section_curvatures, t, 1.1 * t.section_curvatures) for t in sub.tubes])
    cal = calibrate(start, joints, jnp.asarray(true_tips), fit=("curvature", "rotation_offset[1]"), loads=loads,
                    solver=solver)
    used = np.asarray(cal.used)
    assert not used[3] and used.sum() == m - 1
    assert np.all(np.isfinite(np.asarray(cal.covariance)))
    # the other seven measurements (no load) are fitted exactly
    np.testing.assert_allclose(cal.parameters["curvature"], [float(jnp.linalg.norm(t.section_curvatures[-1]))
                                                             for t in sub.tubes], rtol=1e-6)
    np.testing.assert_allclose(cal.parameters["rotation_offset"], offset, atol=1e-7)


def test_translation_offsets_that_break_the_nesting_order_are_rejected_steps_not_errors():
    # flush tube ends (the COMET robot's 2-tube sessions): a negative offset of the inner tube's
    # translation puts its end behind the outer one's, which `ctr.solve` refuses; the fit must treat
    # such a trial point as failed and still recover the true offset (+2 mm)
    sub = ctr.Robot(nylon_robot(TRUTH["curvatures"]).tubes[:2])
    rng = np.random.default_rng(8)
    m = 10
    rho = np.repeat(rng.uniform(0.0, 0.03, m)[:, None], 2, axis=1)
    rho[m // 2:, 1] += rng.uniform(0.005, 0.03, m - m // 2)  # half flush, half extended
    joints = comet_joints(rho, rng.uniform(-0.4, 0.4, (m, 2)), sub, 0.05)
    solver = SEARCH_ONLY
    shifted = ctr.Joints(joints.translation + jnp.asarray([0.0, 0.002]), joints.rotation)
    tips = jax.vmap(lambda j: ctr.solve(sub, j, solver=solver, samples="tip").tip_position)(shifted)
    cal = calibrate(sub, joints, tips, fit=("translation_offset[1]",), solver=solver, guesses=jnp.zeros((m, 4)))
    np.testing.assert_allclose(cal.parameters["translation_offset"], [0.0, 0.002], atol=1e-7)
    assert np.all(np.asarray(cal.used))
    broken = ctr.Joints(joints.translation.at[0, 1].add(-0.001), joints.rotation)
    with pytest.raises(ValueError, match=r"joints\[0\] \(or loads\), measurement 0: .*nesting order broken"):
        calibrate(sub, broken, tips, fit=("curvature",), solver=solver)


def test_tip_mass_and_rotation_gain_are_recovered():
    # a tracked tool's weight at the tip (6 g under gravity across the robot) and a rotary stage whose
    # transmission turns tube 2 by 0.9 of the commanded angle: noise-free tips from that truth, a fit
    # started from no mass and unit gains must find both (and only those: tube 1's gain stays 1)
    sub = ctr.Robot(nylon_robot(TRUTH["curvatures"]).tubes[:2])
    rng = np.random.default_rng(11)
    m = 10
    rho = rng.uniform(0.0, 0.03, m)[:, None] + np.stack([np.zeros(m), rng.uniform(0.005, 0.04, m)], 1)
    joints = comet_joints(rho, rng.uniform(-0.6, 0.6, (m, 2)), sub, 0.05)
    gravity = jnp.asarray([-ctr.STANDARD_GRAVITY, 0.0, 0.0])
    mass, gain = 0.006, 0.9
    solver = SEARCH_ONLY
    loads = ctr.Loads(tip_force=mass * gravity, tube_distributed_force=sub.linear_density[:, None] * gravity)
    true_joints = ctr.Joints(joints.translation, joints.rotation * jnp.asarray([1.0, gain]))
    tips = jax.vmap(lambda j: ctr.solve(sub, j, loads, solver=solver, samples="tip").tip_position)(true_joints)
    weightless = jax.vmap(lambda j: ctr.solve(sub, j, ctr.Loads(tube_distributed_force=loads.tube_distributed_force),
                                              solver=solver, samples="tip").tip_position)(true_joints)
    assert float(jnp.max(jnp.linalg.norm(tips - weightless, axis=1))) > 1e-3  # the tool's weight matters
    cal = calibrate(sub, joints, tips, fit=("tip_mass", "rotation_gain"), gravity=gravity, solver=solver,
                    guesses=jnp.zeros((m, 4)))
    assert bool(cal.converged)
    np.testing.assert_allclose(cal.parameters["tip_mass"], mass, rtol=1e-5)
    np.testing.assert_allclose(cal.parameters["rotation_gain"], [1.0, gain], rtol=1e-6)
    assert float(cal.rms) < 1e-8
    assert cal.parameter_names == ("tip_mass (kg)", "log rotation_gain[0]", "log rotation_gain[1]")
    predicted = predict_tip_positions(cal, joints, solver=solver, guesses=jnp.zeros((m, 4)))
    np.testing.assert_allclose(predicted, tips, atol=1e-9)
    with pytest.raises(ValueError, match="'tip_mass' needs gravity="):
        calibrate(sub, joints, tips, fit=("tip_mass",))


def test_residual_jacobian_of_the_fit_matches_finite_differences():
    """The custom JVP of the model tips (implicit derivatives at the fit's roots) and the registration
    chain rule, against central differences of the residual, with the parameters that enter differently:
    registration, gravity_direction, tip_mass, curved_length, torsion_ratio, curvature, translation_offset,
    with a tool offset at the tip."""
    from ctr_jax._inverse import _calibration as calibration

    robot = ctr.Robot(nylon_robot((12.5, 20.0, 25.0)).tubes[:2])
    rng = np.random.default_rng(5)
    m = 4
    beta1 = rng.uniform(-0.08, -0.06, m)
    joints = ctr.Joints(jnp.asarray(np.stack([beta1, beta1 - rng.uniform(0.02, 0.06, m)], 1)),
                        jnp.asarray(rng.uniform(-1.0, 1.0, (m, 2))))
    gravity = jnp.array([0.0, -9.81, -1.0])
    fit = ("curvature", "torsion_ratio[0,1]", "curved_length[1]", "translation_offset[1]", "gravity_direction",
           "tip_mass")
    spec = _parse_fit(fit, robot, True)
    solver = ctr.ShootingSolver(num_steps=16, rtol=1e-13, atol=1e-13, stability="check")
    # a tool offset on the inner tube's tip (m), so that the tool's term of the tip derivative (the tip
    # rotation's derivative times the offset) is checked too: with none it vanishes
    tool = jnp.array([[0.0, 0.0, 0.0], [0.002, -0.001, 0.005]])
    problem = calibration._starting(calibration._Problem(
        robot, calibration._groups(robot, joints, None), gravity, spec, solver, (), (), tool,
        jnp.asarray(0.002)), None)
    rotation0 = jnp.asarray(calibration.rotation_from_vector(jnp.array([0.3, -0.2, 0.5])))[None]
    data = calibration._Data(problem, jnp.zeros((m, 3)), jnp.ones((m, 3)), jnp.zeros(m, int), rotation0,
                             jnp.array([[0.01, -0.02, 0.03]]), True)
    y = {"robot": jnp.asarray(rng.normal(0, 0.05, spec.size)), "registration": jnp.asarray(rng.normal(0, 0.05, (1, 6)))}
    flat, unflatten = jax.flatten_util.ravel_pytree(y)

    def residual(x):
        return calibration._residual(unflatten(x), data)[0].reshape(-1)

    r0 = np.asarray(residual(flat))
    assert np.all(np.isfinite(r0)) and np.all(np.abs(r0) < 1e3)  # every solve converged (no penalty)
    exact = np.asarray(jax.jacfwd(residual)(flat))
    step = 1e-6
    numeric = np.stack([(np.asarray(residual(flat + step * e)) - np.asarray(residual(flat - step * e))) / (2 * step)
                        for e in np.eye(flat.size)], axis=1)
    scale = np.max(np.abs(numeric), axis=0, keepdims=True)
    assert np.all(scale > 0)  # every parameter moves some residual
    assert np.max(np.abs(exact - numeric) / scale) < 1e-5


def test_the_covariance_matches_the_scatter_of_fits_to_data_the_model_did_not_generate():
    """Tips from the independent SciPy solver (`tests/scipy_reference.py`: another formulation,
    adaptive DOP853 at rtol 1e-12) of the Table 1 robot at 16 random rotations, plus 0.1 mm noise,
    12 noise draws; curvatures fitted from 10% off with a 16-step model. A wrong residual Jacobian
    would still fit noise-free data from the model itself; here the reported covariance must describe
    the actual scatter: the squared Mahalanobis errors of the 12 fits, a chi-square with 2 x 12 degrees
    of freedom if the covariance is right, fall within its 0.1% and 99.9% quantiles, and the estimates
    are unbiased to within their standard error."""
    from scipy import stats

    from scipy_reference import solve_equilibrium

    truth = reference_robot()
    rng = np.random.default_rng(11)
    m, draws, noise = 16, 12, 1e-4
    outer = rng.uniform(-np.pi, np.pi, m)
    rotation = np.stack([outer, outer + rng.uniform(-np.pi / 2, np.pi / 2, m)], 1)
    tips = np.stack([solve_equilibrium(tube_specs(truth), (0.0, 0.0), r).tip_position for r in rotation])
    true_curvature = np.array([float(np.linalg.norm(t.section_curvatures[-1])) for t in truth.tubes])
    start = ctr.Robot(tubes=tuple(
        ctr.Tube(length=float(t.length), curved_length=float(t.length), curvature=k,
                 bending_stiffness=float(t.bending_stiffness), torsional_stiffness=float(t.torsional_stiffness))
        for t, k in zip(truth.tubes, true_curvature * np.array([1.1, 0.9]))))
    joints = ctr.Joints(jnp.zeros((m, 2)), jnp.asarray(rotation))
    mahalanobis, errors = [], []
    for _ in range(draws):
        measured = tips + rng.normal(0.0, noise, tips.shape)
        cal = calibrate(start, joints, jnp.asarray(measured), fit=("curvature",), solver=SEARCH_ONLY)
        assert bool(cal.converged) and bool(np.all(cal.used))
        error = np.log(np.asarray(cal.parameters["curvature"]) / true_curvature)  # the fit's log entries
        covariance = np.asarray(cal.covariance)
        assert covariance.shape == (2, 2) and np.all(np.linalg.eigvalsh(covariance) > 0)
        mahalanobis.append(float(error @ np.linalg.solve(covariance, error)))
        errors.append(error / np.sqrt(np.diag(covariance)))
    total = sum(mahalanobis)
    assert stats.chi2.ppf(0.001, 2 * draws) < total < stats.chi2.ppf(0.999, 2 * draws), mahalanobis
    # the mean of 12 standardised errors has standard deviation 1/sqrt(12): no bias beyond 4 of those
    assert np.all(np.abs(np.mean(errors, axis=0)) < 4 / np.sqrt(draws)), np.mean(errors, axis=0)


def test_torsion_ratio_and_tip_offset_from_independent_data_and_held_out_prediction():
    """Data the library did not make: the SciPy solver's tips of a Table 1 robot whose tubes are torsionally
    softer than nominal (GJ/EI 0.8 of it) with a tracker 5 mm beyond the tip, at 24 random rotations, plus
    0.1 mm noise. Curvatures, the shared torsion ratio and the tool offset, fitted from nominal: every one
    within 4 of its reported standard errors of the truth, and 20 held-out configurations predicted to
    better than the noise."""
    from scipy_reference import solve_equilibrium

    nominal = reference_robot()
    truth = ctr.Robot(tuple(ctr.Tube(length=t.length, curved_length=t.curved_length, curvature=t.curvature,
                                     bending_stiffness=t.bending_stiffness,
                                     torsional_stiffness=0.8 * t.torsional_stiffness) for t in nominal.tubes))
    offset = np.array([0.002, -0.001, 0.005])  # m, in the tip frame
    rng = np.random.default_rng(12)
    m, held, noise = 24, 20, 1e-4
    outer = rng.uniform(-np.pi, np.pi, m + held)
    rotation = np.stack([outer, outer + rng.uniform(-np.pi / 2, np.pi / 2, m + held)], 1)
    solved = [solve_equilibrium(tube_specs(truth), (0.0, 0.0), r) for r in rotation]
    tips = np.stack([r.tip_position + r.tip_rotation @ offset for r in solved])
    joints = ctr.Joints(jnp.zeros((m + held, 2)), jnp.asarray(rotation))
    train = ctr.Joints(joints.translation[:m], joints.rotation[:m])
    measured = tips[:m] + rng.normal(0.0, noise, (m, 3))
    cal = calibrate(nominal, train, jnp.asarray(measured), fit=("curvature", "torsion_ratio[0,1]", "tip_offset"),
                    solver=SEARCH_ONLY)
    assert bool(cal.converged) and bool(np.all(cal.used))
    truths = {"curvature": np.array([float(t.curvature) for t in truth.tubes]),
              "torsion_ratio": np.array([float(t.torsional_stiffness / t.bending_stiffness) for t in truth.tubes]),
              "tip_offset": offset}
    for name, value in truths.items():
        fitted, sigma = (np.asarray(d[name]) for d in (cal.parameters, cal.standard_errors))
        if name == "tip_offset":
            fitted, sigma = fitted[1], sigma[1]  # the innermost tube's row
        assert np.all(sigma > 0), (name, sigma)
        assert np.all(np.abs(fitted - value) < 4 * sigma), (name, fitted, value, sigma)
    predicted = predict_tip_positions(cal, ctr.Joints(joints.translation[m:], joints.rotation[m:]), solver=SEARCH_ONLY)
    rms = np.sqrt(np.mean(np.sum((np.asarray(predicted) - tips[m:]) ** 2, axis=-1)))
    assert rms < noise, rms


def test_a_starting_equilibrium_that_is_unstable_is_fitted_on_its_stable_shape():
    """The default stability="ensure": at the half turn (0 / 180 deg) under a 0.05 N tip force across
    it, the search from the default guess reaches no stable root (it stalls by the unstable straight
    saddle, tip 3 mm off the axis against the force); calibrate replaces that starting equilibrium by
    the stable one (bent with the force) and fits every measurement on its stable branch. Data: the
    SciPy solver's tips of a Table 1 robot whose inner tube is 3% more curved (the half turn continued
    there from 150 deg, along the shape bent with the force)."""
    from scipy_reference import solve_equilibrium

    nominal = reference_robot()
    inner = nominal.tubes[1]
    true_curvature = 1.03 * float(inner.curvature)
    truth = ctr.Robot((nominal.tubes[0], ctr.Tube(
        length=inner.length, curved_length=inner.length, curvature=true_curvature,
        bending_stiffness=inner.bending_stiffness, torsional_stiffness=inner.torsional_stiffness)))
    rotation = np.deg2rad([(-30.0, 30.0), (0.0, 90.0), (0.0, 180.0), (40.0, -60.0), (10.0, 120.0)])
    half = 2
    joints = ctr.Joints(jnp.zeros((5, 2)), jnp.asarray(rotation))
    force = np.array([0.05, 0.0, 0.0])
    loads = ctr.Loads(tip_force=jnp.asarray(force))
    solver = ctr.ShootingSolver(num_steps=16)
    at_half = ctr.Joints(jnp.zeros(2), jnp.asarray(rotation[half]))
    start = ctr.solve(nominal, at_half, loads, solver=dataclasses.replace(solver, stability="check"))
    assert not bool(start.stable) and float(start.tip_position[0]) < 0  # the test needs an unstable start
    specs = tube_specs(truth)
    tips = [solve_equilibrium(specs, (0.0, 0.0), r, tip_force=force).tip_position for r in rotation]
    guess = None  # the half turn continued from 150 deg, where the shape is bent with the force
    for inner_deg in (150.0, 165.0):
        guess = solve_equilibrium(specs, (0.0, 0.0), np.deg2rad([0.0, inner_deg]), tip_force=force,
                                  guess=guess).base_unknowns
    tips[half] = solve_equilibrium(specs, (0.0, 0.0), rotation[half], tip_force=force, guess=guess).tip_position
    tips = np.stack(tips)
    assert tips[half, 0] > 5e-3

    cal = calibrate(nominal, joints, jnp.asarray(tips), loads, fit=("curvature[1]",), solver=solver)
    assert bool(cal.converged) and bool(np.all(cal.used))
    np.testing.assert_allclose(float(cal.parameters["curvature"][1]), true_curvature, rtol=1e-5)
    assert float(cal.max_error) < 1e-6  # 16 RK4 steps against the adaptive SciPy solution
    assert float(cal.predictions[half, 0]) > 5e-3
