"""Likely causes of a failed solve that can be seen in the inputs: unit mistakes and loads out of scale.

`diagnose(robot, joints, loads)` looks at concrete values only (no solve, no tracing) and returns one
sentence per suspicious input, naming the tube and the values; an empty list when nothing stands out.
The thresholds are deliberately wide: every hint is a factor of 10 or more outside what concentric-tube
robots are made of, so that a hint is worth reading.
"""

from __future__ import annotations

import math

import numpy as np

from ._joints import ROTATION_WARNING_LIMIT, Joints
from ._loads import Loads
from ._robot import Robot
from ._validation import is_concrete

__all__ = ["diagnose"]

# Young's modulus of any tube material (Pa): soft polymers ~1e8 (PTFE 5e8, nylon 2e9), nitinol 4-8e10,
# steel 2e11, tungsten 4e11
YOUNGS_MODULUS_RANGE = (1e8, 1e12)
# GJ / EI = 1 / (1 + nu) for an isotropic round tube: 0.67 (nu = 0.5) to 1 (nu = 0)
TORSION_RATIO_RANGE = (0.1, 10.0)
# EI (N m^2) of tubes of 0.1-10 mm diameter in any tube material, when no diameters are given
BENDING_STIFFNESS_RANGE = (1e-9, 10.0)
# tube lengths (m)
LENGTH_RANGE = (1e-3, 5.0)
# dimensionless loads (F L^2 / EI, M L / EI, w L^3 / EI) beyond which a solve from the default guess
# has little chance (the tip force bends the robot through many radians)
LOAD_LIMIT = 50.0
# precurvature kappa * curved length (rad of arc) beyond which the tube coils on itself
ARC_LIMIT = 2 * math.pi


def diagnose(robot: Robot, joints: Joints, loads: Loads | None = None) -> list[str]:
    """Likely causes of a solve that does not converge (or of a surprising result), read from the inputs.

    **Arguments:** `robot`, `joints` and `loads` as for `ctr.solve` (batched joints and loads are
    summarised by their largest values; traced values are skipped).

    **Returns:** a list of hints, one sentence each, naming the tube and the values, e.g.
    `"tube 'inner': EI = 1.42e-12 N m^2 with OD/ID 0.9/0.6 mm means E = 55 Pa; tube materials have E in
    1e8-1e12 Pa (nitinol ~5e10 Pa): was E given in GPa instead of Pa?"`. Empty when nothing stands out.

    Checks: Young's modulus implied by EI and the diameters (or EI itself without diameters), GJ / EI,
    tube lengths, precurvature x curved length, rotations of many turns (degrees passed as radians?),
    and the loads against the robot's stiffness (F L^2 / EI, M L / EI, w L^3 / EI with L the robot's
    length in front of the base and EI the sum over its tubes).
    """
    loads = Loads() if loads is None else loads
    if not is_concrete(robot, joints, loads):
        return []
    hints: list[str] = []
    names = robot.tube_names
    for tube, name in zip(robot.tubes, names):
        hints += _tube_hints(tube, f"tube {name!r}")
    hints += _joint_hints(robot, joints)
    hints += _load_hints(robot, joints, loads)
    return hints


def _e(value: float) -> str:
    """`1e-9`, not `1e-09`."""
    mantissa, exponent = f"{value:.0e}".split("e")
    return f"{mantissa}e{int(exponent)}"


def _tube_hints(tube, label: str) -> list[str]:
    hints = []
    ei, gj = float(tube.bending_stiffness), float(tube.torsional_stiffness)
    length = float(tube.length)
    od, id_ = float(tube.outer_diameter), float(tube.inner_diameter)
    low, high = YOUNGS_MODULUS_RANGE
    if not (math.isnan(od) or math.isnan(id_)):
        second_moment = math.pi * (od**4 - id_**4) / 64
        modulus = ei / second_moment
        if not low <= modulus <= high:
            guess = ("was E given in GPa instead of Pa (55 for 55e9)?" if modulus < low
                     else "were the diameters given in mm instead of m, or E in kPa?")
            hints.append(f"{label}: EI = {ei:.3g} N m^2 with OD/ID {od * 1e3:.3g}/{id_ * 1e3:.3g} mm means "
                         f"E = {modulus:.3g} Pa; tube materials have E in {_e(low)}-{_e(high)} Pa (nitinol "
                         f"~5e10 Pa): {guess}")
    else:
        low_ei, high_ei = BENDING_STIFFNESS_RANGE
        if not low_ei <= ei <= high_ei:
            hints.append(f"{label}: EI = {ei:.3g} N m^2 is outside {_e(low_ei)}-{_e(high_ei)} N m^2, the "
                         "bending stiffness of tubes of 0.1-10 mm in any material: check the units (N m^2)")
    ratio = gj / ei
    if not TORSION_RATIO_RANGE[0] <= ratio <= TORSION_RATIO_RANGE[1]:
        hints.append(f"{label}: GJ / EI = {ratio:.3g} (GJ = {gj:.3g}, EI = {ei:.3g} N m^2); a round tube has "
                     "GJ / EI = 1 / (1 + nu), about 0.75: is one of them in other units, or are they "
                     "swapped with another tube's?")
    if not LENGTH_RANGE[0] <= length <= LENGTH_RANGE[1]:
        hints.append(f"{label}: length {length:.4g} m is outside {LENGTH_RANGE[0]:g}-{LENGTH_RANGE[1]:g} m: "
                     "lengths are in m (mm given?)")
    starts = np.asarray(tube.section_starts, float)
    kappa = np.hypot(*np.asarray(tube.section_curvatures, float).T)
    spans = np.diff(np.append(starts, length))
    arcs = kappa * spans
    if arcs.size and float(arcs.max()) > ARC_LIMIT:
        j = int(np.argmax(arcs))
        hints.append(f"{label}: precurvature {kappa[j]:.4g} 1/m over {spans[j] * 1e3:.4g} mm bends it through "
                     f"{arcs[j]:.3g} rad ({arcs[j] / (2 * math.pi):.2g} full circles): curvature is 1 / radius "
                     "in 1/m (a radius, or 1/mm, given?)")
    return hints


def _joint_hints(robot: Robot, joints: Joints) -> list[str]:
    rotation = np.asarray(joints.rotation, float).reshape(-1, robot.num_tubes)
    hints = []
    if rotation.size:
        largest = np.max(np.abs(rotation), axis=0)
        for name, value in zip(robot.tube_names, largest):
            if value > ROTATION_WARNING_LIMIT:
                hints.append(f"tube {name!r}: rotation up to {value:.4g} rad ({value / (2 * math.pi):.3g} "
                             "turns); rotations are in radians: were degrees passed (use jnp.deg2rad)?")
    translation = np.asarray(joints.translation, float)
    if translation.size and float(np.max(np.abs(translation))) > LENGTH_RANGE[1]:
        hints.append(f"Joints.translation: |beta| up to {float(np.max(np.abs(translation))):.4g} m; "
                     "translations are in m (mm given?)")
    return hints


def _load_hints(robot: Robot, joints: Joints, loads: Loads) -> list[str]:
    translation = np.asarray(joints.translation, float).reshape(-1, robot.num_tubes)
    ends = translation + np.asarray(robot.lengths, float)[None, :]
    reach = float(np.max(ends[:, -1])) if ends.size else float(np.asarray(robot.lengths)[-1])
    if not reach > 0:
        return []
    stiffness = float(np.sum(np.asarray(robot.bending_stiffness, float)))

    def largest_norm(value) -> float:
        array = np.asarray(value, float)
        return float(np.max(np.linalg.norm(array, axis=-1))) if array.size else 0.0

    point = np.asarray(loads.point_forces, float)
    checks = [
        ("tip force", largest_norm(loads.tip_force), "N", reach**2, "F L^2 / EI"),
        ("point forces", float(np.max(np.sum(np.linalg.norm(point, axis=-1), axis=-1))) if point.size else 0.0,
         "N (sum)", reach**2, "F L^2 / EI"),
        ("tip moment", largest_norm(loads.tip_moment), "N m", reach, "M L / EI"),
        ("distributed force", largest_norm(loads.distributed_force), "N/m", reach**3, "w L^3 / EI"),
        ("distributed moment", largest_norm(loads.distributed_moment), "N m/m", reach**2, "m L^2 / EI"),
    ]
    if loads.tube_distributed_force is not None:
        weight = np.asarray(loads.tube_distributed_force, float)
        checks.append(("tube distributed force (e.g. gravity)",
                       float(np.max(np.sum(np.linalg.norm(weight, axis=-1), axis=-1))), "N/m (sum over tubes)",
                       reach**3, "w L^3 / EI"))
    hints = []
    for what, size, unit, scale, formula in checks:
        ratio = size * scale / stiffness
        if ratio > LOAD_LIMIT:
            hints.append(f"Loads: {what} {size:.3g} {unit} is huge against the robot's stiffness: {formula} = "
                         f"{ratio:.3g} (L = {reach * 1e3:.4g} mm, EI = {stiffness:.3g} N m^2 summed over the "
                         f"tubes; above ~{LOAD_LIMIT:g} the robot bends through many radians): check the units "
                         "and the stiffness, or ramp the loads (ShootingSolver(load_steps=...))")
    return hints
