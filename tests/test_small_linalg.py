"""The unrolled small-matrix routines that replace LAPACK in the batched solves agree with numpy's."""

import jax
import numpy as np
import pytest

from ctr_jax import _small_linalg as small


@pytest.mark.parametrize("n", [3, 4, 6, 8])
def test_solve_and_det_match_numpy_with_pivoting(n):
    rng = np.random.default_rng(n)
    a = rng.normal(size=(16, n, n))
    a[0, 0, 0] = 0.0  # the first pivot must come from another row
    a[1, :, 0] = [0.0] * (n - 1) + [1.0]  # ... from the last one
    b = rng.normal(size=(16, n))
    np.testing.assert_allclose(jax.vmap(small.solve)(a, b), np.linalg.solve(a, b[..., None])[..., 0],
                               rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(small.batched_det(a), np.linalg.det(a), rtol=1e-10, atol=1e-12)


def test_singular_matrix_gives_non_finite_solution_and_zero_determinant():
    a = np.array([[1.0, 2.0, 3.0], [2.0, 4.0, 6.0], [0.0, 1.0, 1.0]])
    assert not np.all(np.isfinite(np.asarray(small.solve(a, np.ones(3)))))
    assert abs(float(small.det(a))) < 1e-15


def test_positive_definite_test_matches_eigenvalues():
    rng = np.random.default_rng(0)
    m = rng.normal(size=(32, 5, 5))
    symmetric = m + np.swapaxes(m, 1, 2) + rng.uniform(-2.0, 6.0, (32, 1, 1)) * np.eye(5)
    expected = np.linalg.eigvalsh(symmetric).min(axis=1) > 0
    assert 0 < expected.sum() < 32  # both kinds present
    np.testing.assert_array_equal(small.batched_is_positive_definite(symmetric), expected)
    assert not bool(small.is_positive_definite(np.full((3, 3), np.nan)))


def test_small_lu_lineax_solver_solves_and_transposes():
    import lineax as lx

    rng = np.random.default_rng(1)
    a = rng.normal(size=(5, 5))
    b = rng.normal(size=5)
    operator = lx.MatrixLinearOperator(jax.numpy.asarray(a))
    np.testing.assert_allclose(lx.linear_solve(operator, b, small.SmallLU()).value, np.linalg.solve(a, b),
                               rtol=1e-10)
    np.testing.assert_allclose(lx.linear_solve(operator.T, b, small.SmallLU()).value, np.linalg.solve(a.T, b),
                               rtol=1e-10)
    # reverse mode through the solve uses the solver's transpose
    grad = jax.grad(lambda v: lx.linear_solve(operator, v, small.SmallLU()).value @ b)(jax.numpy.asarray(b))
    np.testing.assert_allclose(grad, np.linalg.solve(a.T, b), rtol=1e-10)
