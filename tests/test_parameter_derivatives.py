"""Derivatives with respect to geometric and material parameters (lengths, diameters, moduli) through
Tube.from_geometry, against central finite differences of converged solves."""

import jax
import jax.numpy as jnp
import numpy as np

import ctr_jax as ctr

SOLVER = ctr.ShootingSolver(num_steps=32, rtol=1e-13, atol=1e-13)


def tip(params):
    inner_length, outer_diameter, inner_modulus = params[0], params[1], params[2]
    outer = ctr.Tube.from_geometry(length=0.1, curved_length=0.04, curvature=10.0, outer_diameter=outer_diameter,
                                   inner_diameter=1.6e-3, youngs_modulus=50e9, poisson_ratio=0.33)
    inner = ctr.Tube.from_geometry(length=inner_length, curved_length=0.05, curvature=15.0, outer_diameter=1.4e-3,
                                   inner_diameter=1.0e-3, youngs_modulus=inner_modulus, poisson_ratio=0.33)
    joints = ctr.Joints(jnp.array([-0.01, -0.03]), jnp.array([0.3, -0.8]))
    loads = ctr.Loads(tip_force=jnp.array([0.1, 0.2, 0.0]))
    return ctr.solve(ctr.Robot(tubes=(outer, inner)), joints, loads, solver=SOLVER, samples="tip").tip_position


def test_length_diameter_and_modulus_derivatives_match_finite_differences():
    params = np.array([0.14, 2.0e-3, 55e9])
    jac = np.asarray(jax.jacfwd(tip)(jnp.asarray(params)))
    solve = tip  # eager: concrete inputs solve without compiling the energy descent (jacfwd above traces it)
    columns = []
    for k in range(3):
        step = np.zeros(3)
        step[k] = 1e-6 * params[k]
        columns.append((np.asarray(solve(jnp.asarray(params + step))) - np.asarray(solve(jnp.asarray(params - step))))
                       / (2 * step[k]))
    expected = np.stack(columns, axis=1)
    scale = np.max(np.abs(expected), axis=0, keepdims=True)
    assert np.all(scale > 0)
    assert np.max(np.abs(jac - expected) / scale) < 1e-5
