"""Keep XLA's CPU thread pool out of a deadlock that batched LAPACK calls fall into.

On CPU, a batched LAPACK call (LU, Cholesky, eigh: `jnp.linalg` under `jax.vmap`, hence inside every
batched solve, its stability test and its derivatives) runs on a worker of XLA's intra-op thread pool
and splits its batch into tasks for that same pool, then blocks until they are done. When every
worker does so at once (two such calls side by side on this project's 2-core machine), no worker is
left to run the tasks and the program hangs at 0% CPU (seen here as `jax.jit(jax.vmap(ctr.solve))`
over 1,000 configurations hanging at random on its first or second call; gdb shows both pool workers
in `jax::ParallelBatchMap` -> `BlockingCounter::Wait`). The same mechanism is documented for XLA's FFT
thunk (PyAutoLabs/PyAutoFit#1528, #1530). `--xla_cpu_multi_thread_eigen=false` gives the calls no pool
to fan out into; measured here it costs nothing (that batch: 0.71-0.77 s with it, 0.82-0.85 s without,
in the runs that did not hang; `ctr.sweep(devices=...)` parallelises over host devices in any case).

XLA reads the flag when JAX creates its CPU backend, so `import ctr_jax` adds it to `XLA_FLAGS` if JAX
has not started yet and the flag is not set either way; where JAX has already started, it warns.
Set `CTR_JAX_KEEP_XLA_FLAGS=1` to leave `XLA_FLAGS` alone.
"""

from __future__ import annotations

import os
import warnings

FLAG = "--xla_cpu_multi_thread_eigen=false"


def _backends_started() -> bool:
    try:
        from jax._src import xla_bridge
    except ImportError:  # pragma: no cover - private module moved: assume not started
        return False
    started = getattr(xla_bridge, "backends_are_initialized", None)
    return bool(started()) if started is not None else False


def configure() -> None:
    """Add `FLAG` to `XLA_FLAGS` before JAX's backends start (see the module docstring)."""
    if os.environ.get("CTR_JAX_KEEP_XLA_FLAGS") or "xla_cpu_multi_thread_eigen" in os.environ.get("XLA_FLAGS", ""):
        return
    if _backends_started():
        warnings.warn(
            "ctr_jax: JAX started before `import ctr_jax`, so XLA_FLAGS could not get "
            f"{FLAG}; without it, batched solves on CPU can hang (a thread-pool deadlock of batched "
            "LAPACK calls, see the README's 'Known issues'). Import ctr_jax first, or set "
            f"XLA_FLAGS={FLAG} (or =true to keep the pool and the risk) before starting Python.",
            RuntimeWarning, stacklevel=3)
        return
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + FLAG).strip()


configure()
