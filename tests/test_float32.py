"""float32 (JAX's default precision; the rest of the suite runs in float64): in a subprocess without
jax_enable_x64, Table 1 is reproduced within the README's stated float32 accuracy, a sweep raises no dtype
warning, and derivatives are finite and agree with float64 ones."""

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
print(json.dumps({"dtype": str(eq.tip_position.dtype), "tip_mm": (np.asarray(eq.tip_position) * 1e3).tolist(),
                  "converged": np.asarray(eq.converged).tolist(), "stable": np.asarray(eq.stable).tolist(),
                  "jacobian": np.asarray(jac).tolist(), "jacobian_dtype": str(jac.dtype)}))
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
