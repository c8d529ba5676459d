"""Dense linear algebra for the small matrices of the shooting method ((N + 2) x (N + 2) for N
tubes), in plain JAX operations unrolled over the static size instead of LAPACK custom calls.

Why: on CPU, jaxlib 0.10's batched LAPACK kernels (what `jnp.linalg.solve`, `det` and `cholesky`
become under `jax.vmap`) split the batch into tasks for XLA's intra-op thread pool from inside a
worker of that pool and block until they are done; when every worker does so at once, the program
deadlocks, idle (the documentation's FAQ describes the symptom). Here there is no custom call, so nothing can
wait on the pool; for matrices this small the unrolled code is also cheap. Used by the Newton steps,
the stability test and the implicit derivatives (`_shooting._root_finders.attach_implicit_derivative`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float


def lu_factor(a: Float[Array, "n n"]):
    """LU with partial pivoting: P a = L U. Returns (LU packed, L unit lower; the row permutation
    `perm` with (P a)[i] = a[perm[i]]; the permutation's sign)."""
    a = jnp.asarray(a)
    n = a.shape[-1]
    rows = jnp.arange(n)
    perm = rows
    sign = jnp.ones((), a.dtype)
    for k in range(n - 1):
        pivot = k + jnp.argmax(jnp.abs(a[k:, k]))
        swap = jnp.where(rows == k, pivot, jnp.where(rows == pivot, k, rows))
        a, perm = a[swap], perm[swap]
        sign = jnp.where(pivot != k, -sign, sign)
        factors = a[k + 1:, k] / a[k, k]
        a = a.at[k + 1:, k].set(factors)
        a = a.at[k + 1:, k + 1:].add(-factors[:, None] * a[k, k + 1:][None, :])
    return a, perm, sign


def solve(a: Float[Array, "n n"], b: Float[Array, " n"]) -> Float[Array, " n"]:
    """x with a x = b (partial pivoting; inf / NaN where a is singular, as LAPACK's solve gives)."""
    lu, perm, _ = lu_factor(a)
    n = a.shape[-1]
    y = jnp.asarray(b, lu.dtype)[perm]
    for i in range(1, n):
        y = y.at[i].add(-jnp.dot(lu[i, :i], y[:i]))
    for i in reversed(range(n)):
        y = y.at[i].set((y[i] - jnp.dot(lu[i, i + 1:], y[i + 1:])) / lu[i, i])
    return y


def det(a: Float[Array, "n n"]) -> Float[Array, ""]:
    """Determinant of a (from the pivoted LU)."""
    lu, _, sign = lu_factor(a)
    return sign * jnp.prod(jnp.diagonal(lu))


def is_positive_definite(a: Float[Array, "n n"]) -> Bool[Array, ""]:
    """Whether the symmetric matrix a is positive definite: its Cholesky factorisation succeeds
    (every pivot finite and > 0)."""
    a = jnp.asarray(a)
    n = a.shape[-1]
    lower = jnp.zeros_like(a)
    ok = jnp.array(True)
    for j in range(n):
        pivot = a[j, j] - jnp.dot(lower[j, :j], lower[j, :j])
        ok = ok & jnp.isfinite(pivot) & (pivot > 0)
        diagonal = jnp.sqrt(jnp.where(pivot > 0, pivot, 1.0))
        lower = lower.at[j, j].set(diagonal)
        if j + 1 < n:
            column = (a[j + 1:, j] - lower[j + 1:, :j] @ lower[j, :j]) / diagonal
            lower = lower.at[j + 1:, j].set(column)
    return ok


batched_det = jax.vmap(det)
batched_is_positive_definite = jax.vmap(is_positive_definite)
