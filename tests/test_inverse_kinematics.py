"""Inverse kinematics under load: the feasible joint set, hidden-truth targets (with and without a tip
force, position and pose), joint limits, unreachable targets, bad input, and the real-time step."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ctr_jax as ctr
from ctr_jax._inverse._joint_limits import feasible_joints
from helpers import as_joints, random_feasible, reference_robot, three_tube_robot, tube_specs
from scipy_reference import solve_equilibrium

SOLVER = ctr.ShootingSolver(num_steps=32)
TOLERANCE = 1e-6  # m: the IK's default position tolerance



def test_constrained_step_holds_what_it_would_cross_on_the_boundary():
    """The real-time step's constraint handling (hold_crossed=True): no constraint violated, the
    crossed ones met exactly, and the step is the damped least-squares optimum on that face (KKT)."""
    from ctr_jax._inverse._inverse_kinematics import constrained_step

    robot = three_tube_robot()
    limits = ctr.JointLimits(rotation_min=-1.0, rotation_max=1.0)
    feasible = feasible_joints(robot, limits)
    q = jnp.asarray([-0.01, -0.03, -0.05, 0.9, 0.0, -0.5])  # near the rotation bound of tube 0
    scale = jnp.asarray([0.25] * 3 + [1.0] * 3)
    rng = np.random.default_rng(3)
    jacobian = jnp.asarray(rng.normal(size=(3, 6)))
    want = jnp.asarray([0.0, 0.0, 0.0, 0.5, 0.1, 0.0])  # a move that crosses alpha_0 <= 1
    residual = -jacobian @ want
    damping = 1e-6
    d = np.asarray(constrained_step(jacobian, residual, damping, jnp.zeros(6), q, feasible, scale, hold_crossed=True))
    rows = np.asarray(feasible.rows) * np.asarray(scale)
    slack = np.asarray(feasible.bounds) - np.asarray(feasible.rows) @ np.asarray(q)
    assert np.all(rows @ d <= slack + 1e-7)
    held = np.abs(rows @ d - slack) < 1e-7
    assert held.any()  # the crossed bound is met exactly
    # KKT of min |r + J d|^2 + damping |d|^2 subject to the held rows as equalities
    a, r = np.asarray(jacobian), np.asarray(residual)
    c = rows[held]
    kkt = np.block([[a.T @ a + damping * np.eye(6), c.T], [c, np.zeros((c.shape[0], c.shape[0]))]])
    expected = np.linalg.solve(kkt, np.concatenate([-a.T @ r, slack[held]]))[:6]
    np.testing.assert_allclose(d, expected, atol=1e-6)
    # without hold_crossed only constraints already active are held: this step crosses the bound
    free = np.asarray(constrained_step(jacobian, residual, damping, jnp.zeros(6), q, feasible, scale))
    assert np.any(rows @ free > slack + 1e-6)


def test_feasible_set_is_the_nesting_rules_plus_the_limits():
    robot = three_tube_robot()
    limits = ctr.JointLimits(translation_min=[-0.05, -0.12, -0.2], translation_max=[0.0, -0.01, -0.02],
                             rotation_min=-1.0, rotation_max=[1.0, 2.0, 3.0])
    feasible, q = random_feasible(robot, 2000, 0, limits)
    lengths = np.asarray(robot.lengths)
    beta, alpha = np.asarray(q[:, :3]), np.asarray(q[:, 3:])
    # every mapped point obeys every rule, checked here from the rules themselves
    assert np.all(beta[:, 1:] <= beta[:, :-1] + 1e-12)  # base order
    assert np.all((beta + lengths)[:, 1:] >= (beta + lengths)[:, :-1] - 1e-12)  # tip order
    assert np.all(beta >= np.array([-0.05, -0.12, -0.2]) - 1e-12) and np.all(beta <= [1e-12, -0.01, -0.02])
    assert np.all(alpha >= -1.0) and np.all(alpha <= [1.0, 2.0, 3.0])
    valid = np.asarray(jax.vmap(lambda j: ctr._configuration.configuration_flags(robot, j, ctr.Loads()).all())(
        as_joints(q, 3)))
    assert valid.all()
    # clamping is a retraction: feasible points stay, any point lands in the set
    np.testing.assert_allclose(jax.vmap(feasible.clamp)(q), q, atol=1e-15)
    wild = jnp.asarray(np.random.default_rng(1).normal(scale=0.2, size=(2000, 6)))
    assert np.all(np.asarray(feasible.contains(jax.vmap(feasible.clamp)(wild))))
    # limits that leave no valid translation raise, naming the field
    with pytest.raises(ValueError, match="JointLimits.translation_min"):
        feasible_joints(robot, ctr.JointLimits(translation_min=[-0.01, -0.2, -0.2], translation_max=[0, -0.1, 0]))
    with pytest.raises(ValueError, match="JointLimits.rotation_min"):
        feasible_joints(robot, ctr.JointLimits(rotation_min=1.0, rotation_max=0.0))
    with pytest.raises(ValueError, match="JointLimits.translation_max"):
        feasible_joints(robot, ctr.JointLimits(translation_max=[0.0, 0.0]))


COUNT = 12  # every IK call on the paper's robot has this many targets: one compilation for all of them


@pytest.fixture(scope="module")
def paper():
    """The paper's robot, a seed table, and COUNT stable hidden-truth configurations (the first half
    at beta = -40 mm)."""
    robot = reference_robot()
    table = ctr.ik_seed_table(robot, count=64, solver=SOLVER)
    _, q = random_feasible(robot, COUNT, 2)
    q = q.at[: COUNT // 2, :2].set(-0.04)
    truth = ctr.sweep(robot, as_joints(q, 2), solver=SOLVER, progress=False).equilibrium
    assert np.all(np.asarray(truth.stable))
    return robot, table, q, truth


def test_hidden_truth_targets_and_unreachable_ones(paper):
    robot, table, _, truth = paper
    far = np.array([[0.0, 0.0, 1.0], [0.2, 0.0, 0.0]])  # beyond the 84 mm tubes
    targets = np.concatenate([np.asarray(truth.tip_position)[: COUNT - 2], far])
    ik = ctr.inverse_kinematics(robot, targets, solver=SOLVER, table=table, max_attempts=3)
    assert ik.position_error.shape == (COUNT,) and ik.joints.translation.shape == (COUNT, 2)
    reachable = slice(0, COUNT - 2)
    assert np.all(np.asarray(ik.converged)[reachable]) and np.all(np.asarray(ik.stable)[reachable])
    assert np.all(np.asarray(ik.position_error)[reachable] <= TOLERANCE)
    assert np.all(np.isnan(np.asarray(ik.orientation_error)))
    # the independent SciPy solver (adaptive integration, its own root finder) at the returned joints puts
    # the tip on the target: to the IK's tolerance plus the 32-step integration's error (measured <= 1e-7 m)
    specs = tube_specs(robot)
    for k in range(COUNT - 2):
        independent = solve_equilibrium(specs, np.asarray(ik.joints.translation[k]), np.asarray(ik.joints.rotation[k]),
                                        guess=np.asarray(ik.equilibrium.shooting_unknowns[k]))
        assert independent.success, k
        np.testing.assert_allclose(independent.tip_position, targets[k], rtol=0, atol=TOLERANCE + 2e-7)
    assert np.all(np.asarray(ik.stable)[reachable])
    # unreachable: flagged, with the closest point found and its true distance
    assert not np.any(np.asarray(ik.converged)[COUNT - 2:])
    error = np.asarray(ik.position_error)[COUNT - 2:]
    tips = np.asarray(ik.equilibrium.tip_position)[COUNT - 2:]
    np.testing.assert_allclose(np.linalg.norm(tips - far, axis=-1), error, rtol=1e-9)
    # and the closest one: no stable shape of a dense sweep of the joint space comes closer, and the IK's
    # point is within the sweep's resolution (the largest tip step between neighbouring grid points) of it
    grid = workspace_grid(robot)
    distance = np.linalg.norm(grid[..., None, :] - far, axis=-1)  # (..., 2 targets)
    closest = np.nanmin(distance.reshape(-1, 2), axis=0)
    resolution = np.nanmax(np.concatenate([np.linalg.norm(np.diff(grid, axis=a), axis=-1).ravel()
                                           for a in range(grid.ndim - 1)]))
    assert np.all(error <= closest + 1e-6), (error, closest)
    assert np.all(error >= closest - resolution), (error, closest, resolution)


def workspace_grid(robot, size=24):
    """Tip positions (m) of stable equilibria over a grid of the joint space: both translations on 5
    levels (nesting kept), both rotations on `size` levels; NaN where the root found is not stable."""
    levels = np.linspace(-0.08, 0.0, 5)
    angles = np.linspace(0.0, 2 * np.pi, size, endpoint=False)
    b0, b1, a0, a1 = np.meshgrid(levels, levels, angles, angles, indexing="ij")
    translation = np.stack([b0, np.maximum(b1, b0)], -1)  # the inner tube never behind the outer one
    # the searches' roots, tested (stability="check"): a stable shape for every stable root
    result = ctr.sweep(robot, ctr.Joints(jnp.asarray(translation), jnp.asarray(np.stack([a0, a1], -1))),
                       solver=dataclasses.replace(SOLVER, stability="check"), progress=False, samples="tip",
                       chunk_size=256)
    return np.where(np.asarray(result.stable)[..., None], np.asarray(result.equilibrium.tip_position), np.nan)


def test_joint_limits_hold_and_exclude_targets(paper):
    robot, table, q, truth = paper
    # beta >= -20 mm leaves at least 64 mm of both fully curved tubes out: the tip is then >= 61 mm
    # from the base (curvature <= kappa everywhere), while the targets of beta = -40 mm are <= 44 mm
    # from it: out of reach
    limits = ctr.JointLimits(translation_min=-0.02)
    limited = ctr.inverse_kinematics(robot, truth.tip_position, limits=limits, solver=SOLVER, max_attempts=2,
                                     table=table)
    half = COUNT // 2
    assert not np.any(np.asarray(limited.converged)[:half])
    assert np.all(np.asarray(limited.position_error)[:half] > 1e-3)
    assert np.all(np.linalg.norm(np.asarray(limited.equilibrium.tip_position), axis=-1) > 0.06)
    assert np.all(np.asarray(limited.joints.translation) >= -0.02 - 1e-12)
    converged = np.asarray(limited.converged)
    assert np.all(np.asarray(limited.position_error)[converged] <= TOLERANCE)
    # from a guess near the truth the target is reached at the first attempt
    guess = as_joints(q + jnp.asarray([0.003, 0.003, 0.05, -0.05]), 2)
    reached = ctr.inverse_kinematics(robot, truth.tip_position, guess=guess, solver=SOLVER, max_attempts=1)
    assert np.all(np.asarray(reached.converged)) and np.all(np.asarray(reached.attempt) == 0)


def test_pose_targets(paper):
    robot, table, _, truth = paper
    # position and orientation: 6 conditions, 4 joints; consistent because the targets are reachable
    pose = ctr.inverse_kinematics(robot, truth.tip_position, target_orientation=truth.tip_rotation, solver=SOLVER,
                                  table=table)
    assert np.all(np.asarray(pose.converged)), pose.position_error
    assert np.all(np.asarray(pose.position_error) <= TOLERANCE)
    assert np.all(np.asarray(pose.orientation_error) <= 1e-4)


def test_bad_input_raises_naming_the_field(paper):
    robot, table, _, _ = paper
    with pytest.raises(ValueError, match="target_position: must be finite"):
        ctr.inverse_kinematics(robot, jnp.array([0.0, jnp.nan, 0.05]), table=table)
    with pytest.raises(ValueError, match="target_position: expected shape"):
        ctr.inverse_kinematics(robot, jnp.zeros(2), table=table)
    with pytest.raises(ValueError, match="target_orientation: must be rotation"):
        ctr.inverse_kinematics(robot, jnp.zeros(3), target_orientation=2 * jnp.eye(3), table=table)
    with pytest.raises(ValueError, match="JointLimits.translation_min"):
        ctr.inverse_kinematics(robot, jnp.zeros(3), limits=ctr.JointLimits(translation_min=0.01))
    with pytest.raises(ValueError, match="position_tolerance"):
        ctr.inverse_kinematics(robot, jnp.zeros(3), position_tolerance=0.0, table=table)


# the control step of a 1 kHz loop, jitted once (the two ik_step tests share it)
STEP_LIMITS = ctr.JointLimits(translation_min=-0.05)
IK_STEP = jax.jit(lambda robot, joints, target, guess: ctr.ik_step(robot, joints, target, guess=guess,
                                                                  limits=STEP_LIMITS, solver=SOLVER))


def test_ik_step_converges_in_a_loop_without_recompiling(paper):
    robot = paper[0]
    target = ctr.solve(robot, ctr.Joints(jnp.array([-0.01, -0.01]), jnp.array([0.3, 1.2])), solver=SOLVER).tip_position
    joints = ctr.Joints(jnp.array([-0.03, -0.03]), jnp.array([0.0, 1.0]))
    guess = ctr.solve(robot, joints, solver=SOLVER).shooting_unknowns
    errors = []
    for _ in range(25):
        out = IK_STEP(robot, joints, target, guess)
        errors.append(float(out.position_error))
        joints, guess = out.joints, out.equilibrium.shooting_unknowns
        assert float(joints.translation[0]) >= -0.05 - 1e-12
    assert IK_STEP._cache_size() == 1
    assert errors[-1] < 1e-8 < errors[0], errors
    assert bool(out.equilibrium.stable)


def test_ik_step_equilibrium_and_jacobian_are_the_solvers():
    """ik_step's own solve (Newton passes carrying the joint directions, `_control.py`): its equilibrium
    and tip Jacobian at the input joints are `ctr.solve`'s and `ctr.jacobian`'s (to the tolerance), the
    stability verdict is the conjugate-point test's, with "ensure" an unstable root (the straight
    saddle at a half turn) is replaced by the stable bent equilibrium, and it is not differentiable."""
    from ctr_jax._shooting._warm_solve import control_solve

    robot = reference_robot()
    loads = ctr.Loads(tip_force=jnp.array([0.1, -0.2, 0.0]))
    joints = ctr.Joints(jnp.array([-0.02, -0.02]), jnp.array([0.3, 1.2]))
    check = dataclasses.replace(SOLVER, stability="check")
    reference = ctr.solve(robot, joints, loads, solver=check)
    jacobian = ctr.jacobian(robot, joints, loads, solver=check)
    warm = reference.shooting_unknowns * (1.0 + 1e-3)
    for stability in ("off", "check"):
        settings = dataclasses.replace(SOLVER, stability=stability)
        # the public face of that solve: the equilibrium and the whole 6 x 2N tip Jacobian
        eq, tip_jacobian = ctr.solve_with_jacobian(robot, joints, loads, guess=warm, solver=settings)
        assert bool(eq.converged) and int(eq.num_newton_steps) <= 3
        np.testing.assert_allclose(eq.tip_position, reference.tip_position, atol=1e-10)
        np.testing.assert_allclose(eq.tip_rotation, reference.tip_rotation, atol=1e-9)
        np.testing.assert_allclose(eq.shooting_unknowns, reference.shooting_unknowns, rtol=1e-6, atol=1e-9)
        assert tip_jacobian.shape == (6, 4)
        np.testing.assert_allclose(tip_jacobian, jacobian, rtol=1e-6, atol=1e-9)
        if stability == "off":
            assert not bool(eq.stable) and np.isnan(float(eq.margin))
        else:
            assert bool(eq.stable) and not bool(eq.stabilised)
            np.testing.assert_allclose(float(eq.margin), float(reference.margin), rtol=1e-6)
    # the straight saddle: reported as unstable by "check", replaced by "ensure"
    half_turn = ctr.Joints(jnp.zeros(2), jnp.array([0.0, jnp.pi]))
    saddle = ctr.solve(robot, half_turn, solver=check)
    assert bool(saddle.converged) and not bool(saddle.stable)
    found = control_solve(robot, half_turn, ctr.Loads(), saddle.shooting_unknowns, check)[0]
    assert bool(found.converged) and not bool(found.stable)
    # not converged (two Newton passes from the zero guess: the second one's step is not yet small): flagged,
    # and the Jacobian is NaN
    two_passes = dataclasses.replace(check, max_steps=2)
    far, far_jacobian = ctr.solve_with_jacobian(robot, joints, loads, guess=jnp.zeros(4), solver=two_passes)
    assert not bool(far.converged) and np.all(np.isnan(far_jacobian))
    with pytest.raises(ValueError, match=r"ShootingSolver\.max_steps: .* need >= 2"):
        ctr.solve_with_jacobian(robot, joints, loads, solver=dataclasses.replace(check, max_steps=1))
    target = jnp.array([0.0, 0.0, 0.08])
    step = IK_STEP(robot, half_turn, target, saddle.shooting_unknowns)
    assert bool(step.equilibrium.stable) and bool(step.equilibrium.stabilised)
    np.testing.assert_allclose(abs(float(step.equilibrium.tip_position[0])) * 1e3, 6.4068, atol=0.01)
    with pytest.raises(Exception, match="not differentiable"):
        jax.jacfwd(lambda b: ctr.ik_step(robot, ctr.Joints(b, joints.rotation), target, solver=check).joints.rotation)(
            joints.translation)


def test_constrained_step_is_finite_under_jit_without_rotation_bounds():
    """Unbounded rotations have an infinite bound; no 0 * inf may reach the held rows (it did under jit)."""
    from ctr_jax._inverse._inverse_kinematics import constrained_step

    robot = reference_robot()
    feasible = feasible_joints(robot, None)
    rng = np.random.default_rng(0)
    jacobian, residual = jnp.asarray(rng.normal(size=(3, 4))), jnp.asarray(0.01 * rng.normal(size=3))
    q, scale = jnp.array([-0.02, -0.02, 0.1, 0.2]), jnp.array([0.2, 0.2, 1.0, 1.0])

    def step(jacobian, residual, q):
        return constrained_step(jacobian, residual, 1e-4, None, q, feasible, scale, hold_crossed=True)

    jitted = np.asarray(jax.jit(step)(jacobian, residual, q))
    assert np.all(np.isfinite(jitted))
    np.testing.assert_allclose(jitted, step(jacobian, residual, q), rtol=1e-12, atol=1e-15)


# -------------------------------------------------------------------- under a tip force, 3 tubes

SOLVER_16 = ctr.ShootingSolver(num_steps=16)  # the 3-tube robot under a tip force


def test_ik_under_a_tip_force_on_a_three_tube_robot():
    robot = three_tube_robot()
    loads = ctr.Loads(tip_force=jnp.array([0.0, 0.5, 0.0]))
    limits = ctr.JointLimits(translation_min=-0.2)
    _, q = random_feasible(robot, 64, 3, limits)
    truth = ctr.sweep(robot, as_joints(q, 3), loads, solver=SOLVER_16, progress=False).equilibrium
    stable = np.asarray(truth.stable)
    targets = np.asarray(truth.tip_position)[stable][:16]
    # the seed table has the truth sweep's size: the same compiled sweep
    table = ctr.ik_seed_table(robot, loads, limits=limits, count=64, solver=SOLVER_16, seed=7)
    ik = ctr.inverse_kinematics(robot, targets, loads, limits=limits, solver=SOLVER_16, table=table)
    assert np.all(np.asarray(ik.converged)), ik.position_error
    assert np.all(np.asarray(ik.position_error) <= TOLERANCE)
    q_ik = np.concatenate([ik.joints.translation, ik.joints.rotation], -1)
    assert np.all(np.asarray(feasible_joints(robot, limits).contains(jnp.asarray(q_ik))))
    # redundancy (6 joints, 3 conditions): secondary="start" returns the solution nearest the guess (scaled
    # joints: translations in units of the longest tube, rotations in rad), "none" the first one reached.
    # The guesses: the hidden truth plus noise (not the answers above, whose last digits depend on the path)
    scale = np.array([0.25] * 3 + [1.0] * 3)
    q_truth = np.asarray(q)[stable][:16]
    start = np.asarray(jax.vmap(feasible_joints(robot, limits).clamp)(jnp.asarray(
        q_truth + np.random.default_rng(4).normal(size=q_truth.shape) * np.array([0.005] * 3 + [0.3] * 3))))
    guess = as_joints(jnp.asarray(start), 3)
    near, plain = (ctr.inverse_kinematics(robot, targets, loads, guess=guess, limits=limits, solver=SOLVER_16,
                                          table=table, secondary=mode) for mode in ("start", "none"))
    assert np.all(np.asarray(near.converged)) and np.all(np.asarray(plain.converged))
    assert np.all(np.asarray(near.position_error) <= TOLERANCE)

    def joints_of(result):
        return np.asarray(jnp.concatenate([result.joints.translation, result.joints.rotation], -1))

    near_distance, plain_distance = (np.linalg.norm((joints_of(r) - start) / scale, axis=-1) for r in (near, plain))
    # from the guess the two iterations agree until the tip is within tolerance, where "none" stops and
    # "start" goes on towards the guess and answers with the nearest point within tolerance: never farther
    from_guess = (np.asarray(near.attempt) == 0) & (np.asarray(plain.attempt) == 0)
    # a precondition: the comparison needs most of the 16 to be solved from the guess in both modes (12 is
    # a floor; the distances below are the test)
    assert np.count_nonzero(from_guess) >= 12, (near.attempt, plain.attempt)
    assert np.all(near_distance[from_guess] <= plain_distance[from_guess] + 1e-12), (near_distance, plain_distance)
    assert np.sum(near_distance[from_guess]) < np.sum(plain_distance[from_guess]) - 1e-3
    # and it is the nearest solution where it settles: (q - guess) has no part left in the null space of the
    # tip Jacobian (measured: 4 of 16 below 1e-4, none of "none"'s; the others stop at a joint limit, at
    # max_steps, or where two transition points of the tubes meet: the tip's derivative has a kink there)

    def null_part(result, i):
        q = joints_of(result)[i]
        jac = np.asarray(ctr.jacobian(robot, as_joints(jnp.asarray(q), 3), loads, solver=SOLVER_16))[:3] * scale
        v = (q - start[i]) / scale
        return np.linalg.norm(v - np.linalg.pinv(jac) @ (jac @ v))

    near_null, plain_null = (np.array([null_part(r, i) for i in np.flatnonzero(from_guess)]) for r in (near, plain))
    # a regression pin (4 of "start"'s against none of "none"'s when measured): at least 3 more nearest
    # solutions than "none" finds by chance; fewer means "start" stopped reaching the nearest point
    assert np.count_nonzero(near_null < 1e-4) >= 3 + np.count_nonzero(plain_null < 1e-4), (near_null, plain_null)
    # the load matters: the same joints without the force put the tip elsewhere (mm, not um)
    unloaded = ctr.sweep(robot, ik.joints, solver=SOLVER_16, progress=False).equilibrium
    assert np.min(np.linalg.norm(np.asarray(unloaded.tip_position) - targets, axis=-1)) > 1e-3
