"""Tests of the plain NumPy/SciPy reference solver ``tests/scipy_reference.py``."""

import numpy as np
import pytest

from helpers import REFERENCE
from scipy_reference import TubeSpec, solve_equilibrium

# Two identical tubes, fully overlapped, both bases at s = 0, curved over the whole length.
KAPPA = 1.0 / 0.060
TUBE = TubeSpec(
    length=0.084,
    bending_stiffness=0.0202,
    torsional_stiffness=0.0156,
    section_starts=(0.0, 0.0),
    section_curvatures=((0.0, 0.0), (KAPPA, 0.0)),
)



@pytest.mark.parametrize("force, alpha_deg, tip_mm, twist_deg", REFERENCE)
def test_reference_table(force, alpha_deg, tip_mm, twist_deg):
    res = solve_equilibrium(
        tubes=[TUBE, TUBE],
        translation=[0.0, 0.0],
        rotation=np.deg2rad(alpha_deg),
        tip_force=force,
    )
    assert res.success, res.message
    np.testing.assert_allclose(res.tip_position * 1e3, tip_mm, rtol=0, atol=1e-3)
    np.testing.assert_allclose(np.rad2deg(res.twist), twist_deg, rtol=0, atol=1e-3)
    assert np.max(np.abs(res.residual)) < 1e-12
    assert res.orthonormality_error < 1e-10
    np.testing.assert_allclose(res.positions[0], 0.0, atol=1e-15)
    np.testing.assert_allclose(res.positions[-1], res.tip_position, atol=1e-12)


def _straight(length=0.1, ei=0.02, gj=0.015):
    return TubeSpec(length=length, bending_stiffness=ei, torsional_stiffness=gj)


def test_tip_moment_gives_circular_arc():
    length, ei, moment = 0.1, 0.02, 0.1
    res = solve_equilibrium([_straight(length, ei)], [0.0], [0.0], tip_moment=(moment, 0, 0))
    assert res.success, res.message
    radius = ei / moment
    angle = length / radius
    expected = [0.0, -radius * (1 - np.cos(angle)), radius * np.sin(angle)]
    np.testing.assert_allclose(res.tip_position, expected, rtol=0, atol=1e-10)
    # every backbone sample lies on the circle centred at (0, -radius, 0) in the y-z plane
    dist = np.hypot(res.positions[:, 1] + radius, res.positions[:, 2])
    np.testing.assert_allclose(dist, radius, rtol=0, atol=1e-10)
    np.testing.assert_allclose(res.positions[:, 0], 0.0, atol=1e-12)


def test_small_tip_force_matches_beam_theory():
    length, ei, force = 0.1, 0.02, 0.01
    res = solve_equilibrium([_straight(length, ei)], [0.0], [0.0], tip_force=(0, force, 0))
    assert res.success, res.message
    np.testing.assert_allclose(res.tip_position[1], force * length**3 / (3 * ei), rtol=1e-2)


def test_small_distributed_and_point_loads_match_beam_theory():
    length, ei, w, force, a = 0.1, 0.02, 0.1, 0.01, 0.06
    tube = _straight(length, ei)
    res = solve_equilibrium([tube], [0.0], [0.0], distributed_force=(0, w, 0))
    np.testing.assert_allclose(res.tip_position[1], w * length**4 / (8 * ei), rtol=1e-2)
    per_tube = solve_equilibrium([tube], [0.0], [0.0], tube_distributed_force=[(0, w, 0)])
    np.testing.assert_allclose(per_tube.tip_position, res.tip_position, atol=1e-14)
    res = solve_equilibrium(
        [tube], [0.0], [0.0], point_force_positions=[a], point_forces=[(0, force, 0)]
    )
    expected = force * a**2 * (3 * length - a) / (6 * ei)
    np.testing.assert_allclose(res.tip_position[1], expected, rtol=1e-2)
    at_tip = solve_equilibrium(
        [tube], [0.0], [0.0], point_force_positions=[length], point_forces=[(0, force, 0)]
    )
    tip = solve_equilibrium([tube], [0.0], [0.0], tip_force=(0, force, 0))
    np.testing.assert_allclose(at_tip.tip_position, tip.tip_position, atol=1e-14)


def test_torsion_includes_transmission_and_distributed_moment():
    length, beta, gj, alpha = 0.1, -0.04, 0.015, 0.2
    tube = _straight(length, gj=gj)
    moment = 1e-3
    res = solve_equilibrium([tube], [beta], [alpha], tip_moment=(0, 0, moment))
    twist = moment * length / gj  # whole tube, transmission part included
    np.testing.assert_allclose(res.twist, [twist], rtol=1e-10)
    c, s = np.cos(alpha + twist), np.sin(alpha + twist)
    np.testing.assert_allclose(res.tip_rotation[:2, :2], [[c, -s], [s, c]], atol=1e-10)
    # uniform axial distributed moment l on [0, d]: m_z(s) = l (d - s), so
    # twist = l d (-beta) / GJ + l d^2 / (2 GJ)
    l_z, d = 0.02, length + beta
    res = solve_equilibrium([tube], [beta], [alpha], distributed_moment=(0, 0, l_z))
    np.testing.assert_allclose(res.twist, [l_z * d * (-beta + d / 2) / gj], rtol=1e-10)


def test_three_tubes_staggered_self_consistent():
    tubes = [
        TubeSpec(0.15, 0.30, 0.23, (0.0, 0.10), ((0.0, 0.0), (1 / 0.25, 0.0))),
        TubeSpec(0.20, 0.10, 0.077, (0.0, 0.13), ((0.0, 0.0), (1 / 0.15, 0.0))),
        TubeSpec(0.25, 0.03, 0.023, (0.0, 0.17), ((0.0, 0.0), (1 / 0.08, 2.0))),
    ]
    kwargs = dict(
        tubes=tubes,
        translation=[0.0, -0.03, -0.07],
        rotation=[0.3, -1.0, 2.0],
        tip_force=(0.2, -0.1, 0.05),
        tip_moment=(0.001, 0.0, 0.0005),
    )
    coarse = solve_equilibrium(**kwargs, rtol=1e-9, atol=1e-9)
    fine = solve_equilibrium(**kwargs, rtol=1e-12, atol=1e-12, guess=coarse.base_unknowns)
    for res in (coarse, fine):
        assert res.success, res.message
        assert np.max(np.abs(res.residual)) < 1e-10
    assert fine.orthonormality_error < 1e-11
    assert np.linalg.norm(fine.tip_position - coarse.tip_position) < 1e-6
    assert fine.nfev < coarse.nfev  # warm start from the converged unknowns
