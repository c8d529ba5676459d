"""Properties over random valid robots, joints and loads (hypothesis, derandomised so that CI runs the same
examples every time): every converged solve is a true equilibrium of the loads, by checks that do not use
the solver's own residual (frames orthonormal, the backbone inextensible, the internal wrench at the tip
equal to the tip load and at the base balancing all of it), and every invalid input raises a ValueError
naming the field, never an error from inside JAX or a NaN passed off as converged.

All examples share one structure (two tubes, each straight then curved) and one solver, so that the
solve compiles once."""

import math

import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import ctr_jax as ctr

SOLVER = ctr.ShootingSolver(num_steps=16, stability="check")
EXAMPLES = settings(max_examples=40, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])


@st.composite
def robots(draw):
    """Two tubes (outer first), each a straight part then a curved one; SI units."""
    outer_length = draw(st.floats(0.08, 0.15))
    lengths = (outer_length, outer_length + draw(st.floats(0.01, 0.06)))
    tubes = []
    for length in lengths:
        bending = draw(st.floats(0.005, 0.05))
        tubes.append(ctr.Tube(length=length, curved_length=draw(st.floats(0.3, 0.9)) * length,
                              curvature=draw(st.floats(2.0, 15.0)), bending_stiffness=bending,
                              torsional_stiffness=draw(st.floats(0.6, 0.9)) * bending))
    return ctr.Robot(tubes=tuple(tubes))


@st.composite
def configurations(draw):
    """A robot, joints within the nesting rules (outer base at beta_0 in [-30, 0] mm, the inner base behind
    it but its tip beyond the outer tip) and a tip wrench of up to 0.5 N and 5 mN m."""
    robot = draw(robots())
    outer, inner = (float(length) for length in robot.lengths)
    beta_outer = draw(st.floats(-0.03, 0.0))
    beta_inner = beta_outer - draw(st.floats(0.0, 1.0)) * (inner - outer)
    rotation = [draw(st.floats(-math.pi, math.pi)) for _ in range(2)]
    force = [draw(st.floats(-0.5, 0.5)) for _ in range(3)]
    moment = [draw(st.floats(-0.005, 0.005)) for _ in range(3)]
    joints = ctr.Joints(jnp.array([beta_outer, beta_inner]), jnp.array(rotation))
    return robot, joints, ctr.Loads(tip_force=jnp.array(force), tip_moment=jnp.array(moment))


@EXAMPLES
@given(configurations())
def test_every_converged_solve_is_an_equilibrium_of_its_loads(case):
    robot, joints, loads = case
    eq = ctr.solve(robot, joints, loads, solver=SOLVER)
    if not bool(eq.converged):
        # failure is visible: flagged, and not called stable
        assert not bool(eq.stable)
        return
    positions, rotations = np.asarray(eq.positions), np.asarray(eq.rotations)
    assert np.all(np.isfinite(positions)) and np.all(np.isfinite(rotations))
    # the base frame at the origin, frames orthonormal and right-handed along the whole backbone
    np.testing.assert_allclose(positions[0], 0.0, atol=1e-15)
    np.testing.assert_allclose(rotations[0], np.eye(3), atol=1e-15)
    gram = np.einsum("kji,kjl->kil", rotations, rotations)
    assert np.max(np.abs(gram - np.eye(3))) < 1e-9
    assert np.all(np.linalg.det(rotations) > 0)
    # inextensible: consecutive samples a chord apart that is the arc length, to the step's curvature error
    arc = np.diff(np.asarray(eq.arc_length))
    chord = np.linalg.norm(np.diff(positions, axis=0), axis=1)
    assert np.all(chord <= arc + 1e-12) and np.all(arc - chord <= 15.0**2 * arc**3 / 24 * 4 + 1e-9)
    # the tip carries exactly the applied wrench ...
    force, moment = np.asarray(loads.tip_force), np.asarray(loads.tip_moment)
    np.testing.assert_allclose(np.asarray(eq.internal_force)[-1], force, atol=1e-9)
    np.testing.assert_allclose(np.asarray(eq.internal_moment)[-1], moment, atol=1e-6 * (1 + np.abs(moment).max()))
    # ... and the base balances it: the whole tip load, and its moment about the base
    np.testing.assert_allclose(np.asarray(eq.base_force), force, atol=1e-9)
    np.testing.assert_allclose(np.asarray(eq.base_moment), np.cross(np.asarray(eq.tip_position), force) + moment,
                               atol=1e-6)


INVALID = st.sampled_from([
    ("translation_positive", r"Joints\.translation"),
    ("inner_ahead_of_outer", r"Joints\.translation: nesting order broken"),
    ("rotation_nan", r"Joints.*rotation.*finite"),
    ("force_nan", r"Loads\.tip_force: must be finite"),
    ("moment_inf", r"Loads\.tip_moment: must be finite"),
])


@EXAMPLES
@given(configurations(), INVALID)
def test_every_invalid_input_raises_a_value_error_naming_the_field(case, broken):
    robot, joints, loads = case
    kind, pattern = broken
    translation, rotation = np.asarray(joints.translation), np.asarray(joints.rotation)
    force, moment = np.asarray(loads.tip_force), np.asarray(loads.tip_moment)
    if kind == "translation_positive":
        translation = translation + 0.001 - translation.max()
    elif kind == "inner_ahead_of_outer":
        outer = min(translation[0], -0.004)
        translation = np.array([outer, outer + 0.002])  # the inner tube's base ahead of the outer one's
    elif kind == "rotation_nan":
        rotation = np.array([rotation[0], np.nan])
    elif kind == "force_nan":
        force = np.array([force[0], np.nan, force[2]])
    else:
        moment = np.array([np.inf, moment[1], moment[2]])
    with pytest.raises(ValueError, match=pattern):
        ctr.solve(robot, ctr.Joints(jnp.asarray(translation), jnp.asarray(rotation)),
                  ctr.Loads(tip_force=jnp.asarray(force), tip_moment=jnp.asarray(moment)), solver=SOLVER)
