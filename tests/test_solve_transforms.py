"""`jax.vmap`, `jax.jit`, forward/reverse derivatives and warm starts of `ctr.solve`.

Every solve here uses one tight `ShootingSolver`, and the robots share their structure (two tubes,
two precurvature sections each), so the few compilations are shared between tests. The solver
runs the search and the stability test (`stability="check"`): transformations are tested here, and
the energy descent of the default "ensure" would triple every compilation under `jit` / `vmap`
(it is tested under them in test_physical_equilibria.py and test_validation.py).
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.flatten_util import ravel_pytree

import ctr_jax as ctr

SOLVER = ctr.ShootingSolver(num_steps=32, rtol=1e-13, atol=1e-13, stability="check")
STIFFNESS = dict(curvature=1 / 0.060, bending_stiffness=0.0202, torsional_stiffness=0.0156)


@pytest.fixture(scope="module")
def robot():
    """The reference robot: two identical tubes, curved over their whole length."""
    t = ctr.Tube(length=0.084, curved_length=0.084, **STIFFNESS)
    return ctr.Robot(tubes=(t, t))


@pytest.fixture(scope="module")
def long_robot():
    """Tubes of 0.10 and 0.12 m (curved over their last 0.04 and 0.06 m): room for translations."""
    return ctr.Robot(tubes=(ctr.Tube(length=0.10, curved_length=0.04, **STIFFNESS),
                            ctr.Tube(length=0.12, curved_length=0.06, **STIFFNESS)))


def solve(robot, joints, loads=None, **kwargs):
    return ctr.solve(robot, joints, loads, solver=SOLVER, **kwargs)


def stack(items):
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *items)


def unstack(tree, i):
    return jax.tree_util.tree_map(lambda x: x[i], tree)


def assert_same_equilibrium(a, b, atol=1e-12):
    for name in ("positions", "rotations", "tube_twist", "tip_position", "tip_rotation"):
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), rtol=0, atol=atol, err_msg=name)
    np.testing.assert_array_equal(a.converged, b.converged)


# ---------------------------------------------------------------------------------------------
# Batching


@pytest.fixture(scope="module")
def batch():
    """6 configurations of the long robot: random rotations (relative angle within +/-100 deg),
    translations and tip forces up to 2 N."""
    rng = np.random.default_rng(20240607)
    translation = np.array([(0.0, 0.0), (-0.01, -0.02), (-0.005, -0.015), (-0.02, -0.03),
                            (-0.01, -0.01), (0.0, -0.01)])
    outer = rng.uniform(-np.pi, np.pi, 6)
    relative = np.deg2rad(rng.uniform(-100, 100, 6))
    relative[:2] = np.deg2rad([100.0, -100.0])
    rotation = np.stack([outer, outer + relative], axis=1)
    direction = rng.normal(size=(6, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    tip_force = direction * np.array([0.0, 2.0, 0.5, 1.0, 1.5, 2.0])[:, None]
    joints = [ctr.Joints(b, a) for b, a in zip(translation, rotation)]
    loads = [ctr.Loads(tip_force=f) for f in tip_force]
    return joints, loads


@pytest.fixture(scope="module")
def looped(long_robot, batch):
    joints, loads = batch
    single = [solve(long_robot, j, f) for j, f in zip(joints, loads)]
    assert all(bool(eq.converged) for eq in single)
    return single


def test_vmap_over_joints_and_loads_equals_loop(long_robot, batch, looped):
    joints, loads = batch
    batched = jax.vmap(lambda j, f: solve(long_robot, j, f))(stack(joints), stack(loads))
    assert batched.tip_position.shape == (6, 3)
    assert batched.positions.shape == (6, SOLVER.num_steps + 1, 3)
    for i, single in enumerate(looped):
        assert_same_equilibrium(unstack(batched, i), single)


def test_vmap_over_joints_only_and_loads_only(long_robot, batch):
    """in_axes=None: the inner vmap batches the joints only (robot and loads unbatched), the outer one
    the loads only (robot and joints unbatched); one compilation for both, a 6 x 6 grid of solves."""
    joints, loads = batch
    over_joints = jax.vmap(solve, in_axes=(None, 0, None))
    grid = jax.vmap(over_joints, in_axes=(None, None, 0))(long_robot, stack(joints), stack(loads))
    assert grid.tip_position.shape == (6, 6, 3)
    for k, f in enumerate(loads):
        for i, j in enumerate(joints):
            assert_same_equilibrium(unstack(unstack(grid, k), i), solve(long_robot, j, f))


def test_jit_equals_eager(long_robot, batch, looped):
    joints, loads = batch
    jitted = jax.jit(solve)
    for i in (1, 4):
        eq = jitted(long_robot, joints[i], loads[i])
        assert_same_equilibrium(eq, looped[i], atol=1e-13)
        np.testing.assert_allclose(eq.shooting_unknowns, looped[i].shooting_unknowns, rtol=0, atol=1e-13)


# ---------------------------------------------------------------------------------------------
# Derivatives: forward and reverse mode against central finite differences of converged solves


def _with_parameters(robot, p):
    """`robot` with each tube's curvature, EI and GJ replaced by the entries of `p`."""
    for i in range(robot.num_tubes):
        curvatures = robot.tubes[i].section_curvatures.at[1:, 0].set(p["curvature"][i])
        robot = eqx.tree_at(
            lambda r: (r.tubes[i].section_curvatures, r.tubes[i].bending_stiffness,
                       r.tubes[i].torsional_stiffness),
            robot, (curvatures, p["bending_stiffness"][i], p["torsional_stiffness"][i]),
        )
    return robot


def _tip_position(p, robot):
    joints = ctr.Joints(p["translation"], p["rotation"])
    loads = ctr.Loads(tip_force=p["tip_force"])
    return solve(_with_parameters(robot, p), joints, loads, samples="tip").tip_position


_jacfwd = jax.jit(jax.jacfwd(_tip_position))
_jacrev = jax.jit(jax.jacrev(_tip_position))

# typical magnitude of each parameter: the finite-difference step is 1e-6 of max(|value|, typical)
TYPICAL = dict(rotation=1.0, translation=0.01, tip_force=1.0, curvature=10.0, bending_stiffness=0.01,
               torsional_stiffness=0.01)

CASES = {
    # the reference robot loaded at the tip; no translation (beta = 0 is on the boundary)
    "loaded": ("robot", dict(translation=(0.0, 0.0), rotation=np.deg2rad([-30.0, 30.0]),
                             tip_force=(0.5, 1.0, -0.3)),
               ("rotation", "tip_force", "curvature", "bending_stiffness", "torsional_stiffness")),
    # the long robot with translations and a smaller load
    "translated": ("long_robot", dict(translation=(-0.01, -0.025), rotation=(0.4, -0.9),
                                      tip_force=(-0.2, 0.3, 0.1)),
                   ("rotation", "translation", "tip_force", "curvature", "bending_stiffness",
                    "torsional_stiffness")),
}


def _parameters(robot, values):
    p = {key: jnp.asarray(value, jnp.float64) for key, value in values.items()}
    p["curvature"] = jnp.stack([t.section_curvatures[-1, 0] for t in robot.tubes])
    p["bending_stiffness"] = robot.bending_stiffness
    p["torsional_stiffness"] = robot.torsional_stiffness
    return p


def _finite_differences(p, robot, keys):
    """Central differences of the eager (converged) solve, {key: (3, n)}."""
    flat, unravel = ravel_pytree(p)
    scale, _ = ravel_pytree({k: jnp.full_like(v, TYPICAL[k]) for k, v in p.items()})
    names, _ = ravel_pytree({k: jnp.full(v.shape, i) for i, (k, v) in enumerate(p.items())})
    key_of_index = [list(p)[int(i)] for i in names]
    columns = {}
    for k in range(flat.shape[0]):
        if key_of_index[k] not in keys:
            continue
        h = 1e-6 * max(abs(float(flat[k])), float(scale[k]))
        sides = []
        for sign in (1.0, -1.0):
            q = unravel(flat.at[k].add(sign * h))
            joints = ctr.Joints(q["translation"], q["rotation"])
            eq = solve(_with_parameters(robot, q), joints, ctr.Loads(tip_force=q["tip_force"]))
            assert bool(eq.converged)
            sides.append(np.asarray(eq.tip_position))
        columns.setdefault(key_of_index[k], []).append((sides[0] - sides[1]) / (2 * h))
    return {key: np.stack(cols, axis=1) for key, cols in columns.items()}


@pytest.fixture(scope="module", params=list(CASES))
def derivative_case(request):
    robot_name, values, keys = CASES[request.param]
    robot = request.getfixturevalue(robot_name)
    p = _parameters(robot, values)
    return robot, p, keys, _finite_differences(p, robot, keys)


def test_parameters_reach_the_robot(robot):
    p = _parameters(robot, dict(translation=(0.0, 0.0), rotation=(0.0, 0.0), tip_force=(0.0, 0.0, 0.0)))
    p["curvature"] = jnp.array([11.0, 12.0])
    p["bending_stiffness"] = jnp.array([0.01, 0.02])
    p["torsional_stiffness"] = jnp.array([0.03, 0.04])
    changed = _with_parameters(robot, p)
    np.testing.assert_array_equal(changed.tubes[0].section_curvatures, [[0.0, 0.0], [11.0, 0.0]])
    np.testing.assert_array_equal(changed.tubes[1].section_curvatures, [[0.0, 0.0], [12.0, 0.0]])
    np.testing.assert_array_equal(changed.bending_stiffness, [0.01, 0.02])
    np.testing.assert_array_equal(changed.torsional_stiffness, [0.03, 0.04])
    np.testing.assert_array_equal(robot.tubes[0].section_curvatures, [[0.0, 0.0], [1 / 0.060, 0.0]])


@pytest.mark.parametrize("mode", ["jacfwd", "jacrev"])
def test_jacobian_matches_finite_differences(derivative_case, mode):
    robot, p, keys, fd = derivative_case
    jacobian = (_jacfwd if mode == "jacfwd" else _jacrev)(p, robot)
    for key in keys:
        ad = np.asarray(jacobian[key])
        assert ad.shape == (3,) + p[key].shape
        assert np.all(np.isfinite(ad)), key
        for column in range(ad.shape[1]):
            expected = fd[key][:, column]
            error = np.linalg.norm(ad[:, column] - expected) / np.linalg.norm(expected)
            assert error <= 1e-5, (key, column, ad[:, column], expected, error)


def test_forward_and_reverse_jacobians_agree(derivative_case):
    robot, p, keys, _ = derivative_case
    forward, reverse = _jacfwd(p, robot), _jacrev(p, robot)
    for key in keys:
        np.testing.assert_allclose(forward[key], reverse[key], rtol=1e-9, atol=1e-12, err_msg=key)


def test_tip_jacobian_and_compliance_equal_jacfwd_through_the_solve(derivative_case):
    """`ctr.jacobian` / `ctr.compliance` take the tip's derivatives at the root in one integration
    (`tip_pose_derivatives`); `jax.jacfwd` of `ctr.solve` goes through its implicit derivative and the
    backbone integration: two computations of the same derivative."""
    robot, p, keys, _ = derivative_case
    forward = _jacfwd(p, robot)
    joints, loads = ctr.Joints(p["translation"], p["rotation"]), ctr.Loads(tip_force=p["tip_force"])
    n = robot.num_tubes
    jacobian = np.asarray(ctr.jacobian(robot, joints, loads, solver=SOLVER))
    compliance = np.asarray(ctr.compliance(robot, joints, loads, solver=SOLVER))
    pairs = [(compliance[:3, :3], forward["tip_force"]), (jacobian[:3, n:], forward["rotation"])]
    if "translation" in keys:  # (the loaded case's translations sit on the boundary beta = 0)
        pairs.append((jacobian[:3, :n], forward["translation"]))
    for ours, expected in pairs:
        np.testing.assert_allclose(ours, expected, rtol=1e-9, atol=1e-12 * np.max(np.abs(expected)))


# ---------------------------------------------------------------------------------------------
# Warm start


@pytest.mark.parametrize("robot_name, translation, rotation, tip_force", [
    ("robot", (0.0, 0.0), np.deg2rad([-30.0, 30.0]), (0.5, 1.0, -0.3)),
    ("long_robot", (-0.01, -0.025), (0.4, -0.9), (0.0, 0.0, 0.0)),
])
def test_warm_start_from_converged_equilibrium(request, robot_name, translation, rotation, tip_force):
    robot = request.getfixturevalue(robot_name)
    joints, loads = ctr.Joints(translation, rotation), ctr.Loads(tip_force=tip_force)
    cold = solve(robot, joints, loads)
    assert bool(cold.converged)
    warm = solve(robot, joints, loads, guess=cold)
    assert bool(warm.converged)
    assert int(warm.num_newton_steps) <= 2
    assert int(warm.num_newton_steps) <= int(cold.num_newton_steps)
    assert_same_equilibrium(warm, cold, atol=1e-13)
    # a guess given as the (N + 2,) array of base moments works the same way
    warm = solve(robot, joints, loads, guess=cold.shooting_unknowns)
    assert int(warm.num_newton_steps) <= 2
    assert_same_equilibrium(warm, cold, atol=1e-13)
