"""Issue 17: unit mistakes are named (UnitWarning, ctr.diagnose), joint fields broadcast, dir(ctr_jax)."""

import warnings

import jax.numpy as jnp
import numpy as np
import pytest

import ctr_jax as ctr

SOLVER = ctr.ShootingSolver(num_steps=16)


def nitinol3():
    content = ctr.load_robot_file("nitinol3")
    return content.robot, content.joints["home"], content.loads["gravity"]


def test_rotations_of_many_turns_warn_of_degrees():
    with pytest.warns(ctr.UnitWarning, match=r"Joints.rotation: \|alpha\| up to 30 rad .*degrees"):
        ctr.Joints(jnp.zeros(2), jnp.array([-30.0, 30.0]))  # 30 deg meant, 30 rad given
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ctr.Joints(jnp.zeros(2), jnp.deg2rad(jnp.array([-30.0, 30.0])))
        ctr.Joints(jnp.zeros(2), jnp.array([-4 * np.pi, 4 * np.pi]))  # two turns: still fine
    assert issubclass(ctr.UnitWarning, UserWarning)


def test_warning_is_eager_only():
    import jax

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        jax.jit(lambda r: ctr.Joints(jnp.zeros(2), r).rotation)(jnp.array([0.0, 30.0]))


def test_diagnose_names_the_likely_unit_mistakes():
    robot, joints, loads = nitinol3()
    assert ctr.diagnose(robot, joints, loads) == []
    assert ctr.diagnose(ctr.load_robot("huang2017"), ctr.load_robot_file("huang2017").joints["reference"]) == []

    # Young's modulus in GPa, as in issue 17: a NaN tip, not converged, and a hint that says why
    soft = ctr.Robot([ctr.Tube.from_geometry(0.1, 0.04, 6.67, 2e-3, 1.7e-3, 55.0, poisson_ratio=0.33,
                                             density=6450.0, name="outer")])
    one = ctr.Joints(jnp.array([-0.03]), jnp.array([0.0]))
    weight = ctr.Loads(tube_distributed_force=ctr.gravity_force(soft))
    assert not bool(ctr.solve(soft, one, weight, solver=SOLVER).converged)
    hints = ctr.diagnose(soft, one, weight)
    assert any("tube 'outer'" in h and "E = 55 Pa" in h and "GPa" in h for h in hints), hints
    assert any(h.startswith("Loads: tube distributed force (e.g. gravity)") and "w L^3 / EI" in h for h in hints)

    # no diameters: EI itself; GJ / EI; curvature given as a radius; lengths in mm
    odd = ctr.Robot([ctr.Tube(84.0, 84.0, 0.06, 2e-12, 0.0156)])
    hints = " | ".join(ctr.diagnose(odd, ctr.Joints(jnp.zeros(1), jnp.zeros(1))))
    for text in ("EI = 2e-12 N m^2 is outside 1e-9-1e1 N m^2", "GJ / EI = 7.8e+09", "length 84 m is outside"):
        assert text in hints, hints
    coiled = ctr.Robot([ctr.Tube(0.084, 0.084, 1 / 0.06e-3, 0.0202, 0.0156)])  # radius 0.06 mm, not 60 mm
    hints = ctr.diagnose(coiled, ctr.Joints(jnp.zeros(1), jnp.zeros(1)))
    assert len(hints) == 1 and "precurvature 1.667e+04 1/m over 84 mm" in hints[0] and "full circles" in hints[0]

    # rotations of many turns and loads huge against EI / L^2 (batched values: the largest counts)
    with pytest.warns(ctr.UnitWarning):
        turned = ctr.Joints(joints.translation, jnp.array([[0.0, 0.0, 0.0], [0.0, 90.0, -45.0]]))
    pushed = ctr.Loads(tip_force=jnp.array([[0.0, 0.0, 0.0], [0.0, 200.0, 0.0]]))
    hints = ctr.diagnose(robot, turned, pushed)
    assert any(h.startswith("tube 'middle': rotation up to 90 rad") for h in hints), hints
    assert not any(h.startswith("tube 'outer': rotation") for h in hints)
    assert any(h.startswith("Loads: tip force 200 N is huge") and "F L^2 / EI" in h for h in hints), hints


def test_joint_fields_broadcast_against_each_other():
    robot, joints, loads = nitinol3()
    rotation = jnp.deg2rad(jnp.stack([jnp.zeros(5), jnp.linspace(0, 90, 5), jnp.zeros(5)], axis=-1))
    batch = ctr.Joints(translation=joints.translation, rotation=rotation)  # (3,) with (5, 3)
    assert batch.translation.shape == batch.rotation.shape == (5, 3)
    np.testing.assert_array_equal(batch.translation[3], joints.translation)
    assert ctr.Joints(jnp.zeros((4, 1, 2)), jnp.zeros((3, 2))).rotation.shape == (4, 3, 2)
    with pytest.raises(ValueError, match=r"Joints.rotation: shape \(4, 2\) does not broadcast against "
                                         r"Joints.translation shape \(3,\)"):
        ctr.Joints(jnp.zeros(3), jnp.zeros((4, 2)))
    # ctr.sweep takes the broadcast batch and gives the single solves' results
    result = ctr.sweep(robot, batch, loads, solver=SOLVER, progress=False)
    assert result.equilibrium.tip_position.shape == (5, 3) and bool(np.all(result.converged))
    single = ctr.solve(robot, ctr.Joints(joints.translation, rotation[2]), loads, solver=SOLVER)
    np.testing.assert_allclose(result.equilibrium.tip_position[2], single.tip_position, atol=1e-9)


def test_dir_lists_the_lazy_plotting_functions():
    names = dir(ctr)
    for name in ("plot_backbone", "plot_tube_profiles", "plot_workspace", "plot_sweep", "solve", "diagnose",
                 "UnitWarning"):
        assert name in names
    assert callable(ctr.diagnose) and ctr.diagnose.__doc__
