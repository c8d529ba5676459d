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


def test_implicit_derivative_is_the_implicit_function_theorem_forward_and_reverse():
    """The root y of A(p) y = b(p) (A 4x4, pivoting needed) found without derivatives: its attached
    derivative is d y / d p = -A^-1 (dA/dp y - db/dp), in forward and reverse mode; a singular A gives
    a non-finite derivative, not an error."""
    import jax.numpy as jnp

    from ctr_jax._shooting._root_finders import attach_implicit_derivative

    rng = np.random.default_rng(2)
    a0, a1 = rng.normal(size=(2, 4, 4))
    a0[0, 0] = 0.0
    b0, b1 = rng.normal(size=(2, 4))

    def residual(y, args):
        p, scale = args  # scale: an argument without a tangent
        return (a0 + p * a1) @ y - scale * (b0 + p * b1)

    def root(p):
        y = jnp.linalg.solve(a0 + p * a1, b0 + p * b1)
        return attach_implicit_derivative(jax.lax.stop_gradient(y), (p, 1.0), residual)

    p = 0.3
    y = np.linalg.solve(a0 + p * a1, b0 + p * b1)
    expected = np.linalg.solve(a0 + p * a1, b1 - a1 @ y)
    np.testing.assert_allclose(jax.jacfwd(root)(p), expected, rtol=1e-10)
    np.testing.assert_allclose(jax.jacrev(root)(p), expected, rtol=1e-10)
    step = 1e-6
    np.testing.assert_allclose((root(p + step) - root(p - step)) / (2 * step), expected, rtol=1e-6)
    singular = lambda q: attach_implicit_derivative(jnp.zeros(4), (q, 1.0), lambda y, args: 0.0 * y + args[0])  # noqa: E731
    assert not np.all(np.isfinite(np.asarray(jax.jacfwd(singular)(p))))
