"""Elastic stability of an equilibrium: the Jacobi (conjugate point) test on the shooting map.

Following Ha, Park and Dupont ("Elastic stability of concentric tube robots: a stability measure
and design test", IEEE T-RO 32(1), 2016, and their extension to external loads), an equilibrium
of the boundary-value problem is a strict minimum of the potential energy when the shooting map has
no conjugate point along the robot: with J(s) = d(moments at s) / d(moments at s = 0) (the bending
moment in the Bishop frame and every tube's torsional moment, frozen beyond its end; dead loads do
not vary with the state), det J(s) must not vanish on (0, tip]. At s = 0, J = I.

The margin is the smallest det J over the samples (dimensionless, scaled moments), negative also
where a symmetric test finds a conjugate point of even multiplicity (see `conjugate_point_test`):
it is positive for a stable equilibrium and crosses zero where stability is lost (for two identical tubes at 180
deg, at L kappa sqrt(EI / GJ) = pi / 2; for a straight cantilever under a compressive dead tip load,
at P = pi^2 EI / (4 L^2)). Its size is not a distance to instability in any physical unit; compare
it along a path or a design parameter.

`ctr.solve` runs this test on every equilibrium it returns (`Equilibrium.stable`, `.margin`);
`ctr.stability` (`_shooting/_stability.py`) also returns det J(s) along the robot.
"""

from __future__ import annotations

import diffrax
import jax
import jax.numpy as jnp

from .. import _small_linalg as small_linalg
from .._rod._problem import ShootingProblem, integrate_backbone, tip_residual
from .._rotation import quaternion_to_matrix, skew_vee
from .._small_linalg import batched_det, batched_is_positive_definite


def conjugate_point_test(unknowns, problem: ShootingProblem, integrator: diffrax.AbstractERK):
    """det J(s) at s = 0 and after every step (M + 1,), the margin, and the scaled boundary residual
    (N + 2,) at the tip, for the scaled shooting unknowns `unknowns` of `problem` (no derivative flows
    through any). The residual comes from the test's own integration of the backbone, so a caller that
    needs both (is this root converged, is it stable) integrates once.

    The margin is min_{s > 0} det J(s), made negative (-|min det J|) where a second, sign-robust
    test finds a conjugate point: det J only changes sign at a conjugate point of odd multiplicity,
    and symmetric configurations (a straight round rod under an axial load, whose two bending
    directions buckle at once) have even ones. With Q(s) the Jacobian of the rotation perturbation
    (Bishop frame, bending part) and of every tube's material angle, S(s) = Q(s)^T J(s) is symmetric
    (the Jacobi fields of the conservative rod span a Lagrangian subspace; here to the discretisation
    error), positive definite for small s > 0, and singular exactly where Q or J is; the first such
    point is a conjugate point of the free-end problem (they precede the fixed-end ones). So the
    equilibrium is stable iff S(s) is positive definite on every sample s > 0 (a Cholesky
    factorisation succeeds) and det J(s) > 0 there.
    """
    (moments, angles), residual = jacobi_fields_and_residual(unknowns, problem, integrator)
    return *margin_of_jacobi_fields(moments, angles), residual


def jacobi_fields_and_residual(unknowns, problem: ShootingProblem, integrator: diffrax.AbstractERK):
    """`jacobi_fields` and the scaled boundary residual (N + 2,) at the tip, from one integration."""
    unknowns = jax.lax.stop_gradient(unknowns)
    problem = jax.lax.stop_gradient(problem)

    def perturbations(x):
        states = integrate_backbone(x, problem, integrator)
        return jacobi_samples(states, problem), tip_residual(jax.tree_util.tree_map(lambda x: x[-1], states), problem)

    return jax.jacfwd(perturbations, has_aux=True)(unknowns)  # (M + 1, N + 2, N + 2) each, and (N + 2,)


def jacobi_samples(states, problem: ShootingProblem):
    """What the Jacobi fields are the derivatives of, at every sample of the integrated `states`: the
    scaled moments (bending in the Bishop frame, each tube's torsion) (M + 1, N + 2) and the rotation
    perturbation (Bishop frame) with every tube's material angle (M + 1, N + 2)."""
    rotations = jax.vmap(quaternion_to_matrix)(states.quaternion)
    bending = jnp.einsum("pji,pj->pi", rotations, states.moment)[:, :2]
    moments = jnp.concatenate([bending, states.torsional_moments], axis=1) / problem.moment_scale
    # rotation perturbation in the (unperturbed) Bishop frame: R = R0 (I + hat(phi)) to first order
    relative = jnp.einsum("pji,pjk->pik", jax.lax.stop_gradient(rotations), rotations)
    phi = skew_vee(jnp.moveaxis(relative, 0, -1)).T
    angles = jnp.concatenate([phi[:, :2], states.tube_angles + phi[:, 2:]], axis=1)
    return moments, angles


def margin_of_jacobi_fields(moments, angles):
    """det J(s) (M + 1,) and the margin (see `conjugate_point_test`) from the derivatives of
    `jacobi_samples`' outputs with respect to the scaled shooting unknowns, (M + 1, N + 2, N + 2) each."""
    determinant = batched_det(moments)
    positive = jnp.all(batched_is_positive_definite(_symmetric_crossing(moments[1:], angles[1:])))
    smallest = jnp.min(determinant[1:])
    return determinant, jnp.where(positive, smallest, -jnp.abs(smallest))


def _symmetric_crossing(moments, angles):
    """S(s) = Q(s)^T J(s), symmetrised, at every sample of the Jacobi fields (see `conjugate_point_test`)."""
    crossing = jnp.einsum("pki,pkj->pij", angles, moments)
    return 0.5 * (crossing + jnp.swapaxes(crossing, 1, 2))


def jacobi_fields(unknowns, problem: ShootingProblem, integrator: diffrax.AbstractERK):
    """The derivatives of `jacobi_samples`' outputs with respect to the scaled shooting `unknowns`,
    (M + 1, N + 2, N + 2) each (no derivative flows through them)."""
    unknowns, problem = jax.lax.stop_gradient((unknowns, problem))
    return jax.jacfwd(lambda x: jacobi_samples(integrate_backbone(x, problem, integrator), problem))(unknowns)


def unstable_mode(moments, angles, iterations: int = 6):
    """The direction (N + 2,) of the scaled shooting unknowns along which an unstable equilibrium loses
    its stability, from its Jacobi fields (`jacobi_fields`): at the first sample s > 0 where the
    conjugate-point test fails (det J(s) <= 0, or S(s) = Q(s)^T J(s) not positive definite), the
    eigenvector of S(s) whose eigenvalue is nearest zero (it has just crossed it), by inverse iteration.
    Scaled to a largest component of 1; its sign is arbitrary."""
    symmetric = _symmetric_crossing(moments, angles)
    holds = batched_is_positive_definite(symmetric) & (batched_det(moments) > 0)
    first_failure = jnp.argmin(holds.at[0].set(True))  # 0 where the test holds everywhere
    matrix = symmetric[first_failure]
    mode = jnp.sin(1.0 + jnp.arange(matrix.shape[0], dtype=matrix.dtype) * 2.399963229728653)  # no symmetry
    for _ in range(iterations):
        mode = small_linalg.solve(matrix, mode)
        mode = mode / jnp.max(jnp.abs(mode))
    return mode


