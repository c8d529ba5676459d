"""float32 (JAX's default precision; the rest of the suite runs in float64): in a subprocess without
jax_enable_x64, Table 1 is reproduced within the documented float32 accuracy, a sweep raises no dtype
warning, derivatives are finite and agree with float64 ones, a stability verdict near a threshold is right,
and the force estimation recovers Table 1's forces from its tips. (The IK in float32 is measured by
experiments/inverse_kinematics.py --float32, not here: its programs would double this test's time.)"""

import json
import pathlib
import subprocess
import sys

import jax.numpy as jnp
import numpy as np

import ctr_jax as ctr
from helpers import REFERENCE, joints_deg, reference_robot

TESTS = pathlib.Path(__file__).resolve().parent

_SCRIPT = """
import json, sys, warnings
warnings.simplefilter("error")  # a dtype warning (e.g. float64 requested without x64) fails the run
import jax, jax.numpy as jnp, numpy as np
assert not jax.config.jax_enable_x64
import ctr_jax as ctr
from helpers import REFERENCE, reference_robot
robot = reference_robot()
force = jnp.array([case[0] for case in REFERENCE], jnp.float32)
rotation = jnp.deg2rad(jnp.array([case[1] for case in REFERENCE], jnp.float32))
sweep = ctr.sweep(robot, ctr.Joints(jnp.zeros_like(rotation), rotation), ctr.Loads(tip_force=force), progress=False)
eq = sweep.equilibrium
jac = ctr.jacobian(robot, ctr.Joints(jnp.zeros(2), rotation[4]), ctr.Loads(tip_force=force[4]))
# a verdict near a threshold: a straight tube under a dead compressive tip load 5% below and above Euler's
ei, length = 0.02, 0.1
rod = ctr.Robot((ctr.Tube(length=length, curved_length=length, curvature=0.0, bending_stiffness=ei,
                          torsional_stiffness=0.015),))
euler = [ctr.solve(rod, ctr.Joints(jnp.zeros(1), jnp.zeros(1)),
                   ctr.Loads(tip_force=jnp.array([0.0, 0.0, -r * np.pi**2 * ei / (4 * length**2)], jnp.float32)),
                   solver=ctr.ShootingSolver(stability="check")) for r in (0.95, 1.05)]  # eager: small programs
# the forces of Table 1 from its tips (the root found, tested: float32 arithmetic is what is checked here)
loaded = slice(1, 6)
check = ctr.ShootingSolver(stability="check")
estimate = ctr.estimate_tip_force(robot, ctr.Joints(jnp.zeros_like(rotation[loaded]), rotation[loaded]),
                                  eq.tip_position[loaded], solver=check)
print(json.dumps({"dtype": str(eq.tip_position.dtype), "tip_mm": (np.asarray(eq.tip_position) * 1e3).tolist(),
                  "converged": np.asarray(eq.converged).tolist(), "stable": np.asarray(eq.stable).tolist(),
                  "jacobian": np.asarray(jac).tolist(), "jacobian_dtype": str(jac.dtype),
                  "euler": [[bool(e.converged), bool(e.stable), float(e.margin)] for e in euler],
                  "force": np.asarray(estimate.force).tolist(), "force_dtype": str(estimate.force.dtype),
                  "force_converged": np.asarray(estimate.converged).tolist()}))
"""


def test_float32_reproduces_table_1_without_dtype_warnings_and_with_finite_derivatives():
    run = subprocess.run([sys.executable, "-c", _SCRIPT], cwd=TESTS, capture_output=True, text=True, timeout=900,
                         env={**__import__("os").environ, "JAX_ENABLE_X64": "0", "JAX_PLATFORMS": "cpu"})
    assert run.returncode == 0, run.stderr[-3000:]
    out = json.loads(run.stdout.strip().splitlines()[-1])
    assert out["dtype"] == out["jacobian_dtype"] == "float32"
    assert all(out["converged"]) and all(out["stable"])
    tips = np.array(out["tip_mm"])
    expected = np.array([case[2] for case in REFERENCE])
    # README "Precision": float32 max tip error 6.1e-5 mm on Table 1 with the default 32 steps; the
    # reference is rounded to 1e-4 mm
    assert np.max(np.abs(tips - expected)) < 2e-4
    jac32 = np.array(out["jacobian"])
    assert np.all(np.isfinite(jac32))
    force, rotation_deg = REFERENCE[4][0], REFERENCE[4][1]
    jac64 = np.asarray(ctr.jacobian(reference_robot(), joints_deg([0.0, 0.0], rotation_deg),
                                    ctr.Loads(tip_force=jnp.asarray(force, float))))
    assert np.max(np.abs(jac32 - jac64)) < 1e-3 * np.max(np.abs(jac64))
    # a verdict 5% on either side of the Euler load
    assert [e[:2] for e in out["euler"]] == [[True, True], [True, False]], out["euler"]
    assert out["euler"][0][2] > 0 > out["euler"][1][2]
    # the forces are recovered from the tips alone
    assert out["force_dtype"] == "float32" and all(out["force_converged"])
    np.testing.assert_allclose(out["force"], [case[0] for case in REFERENCE[1:6]], atol=1e-3)
