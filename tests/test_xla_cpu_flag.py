"""`import ctr_jax` keeps XLA's CPU thread pool out of the batched-LAPACK deadlock (see _xla_cpu.py):
it sets the flag before JAX starts, leaves a user's own choice alone, and warns when it is too late."""

import os
import subprocess
import sys


def run(code: str, **env) -> subprocess.CompletedProcess:
    environment = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "CTR_JAX_KEEP_XLA_FLAGS")}
    environment.update(env)
    return subprocess.run([sys.executable, "-W", "always", "-c", code], capture_output=True, text=True,
                          env=environment, timeout=120, check=True)


def test_import_sets_the_flag_and_keeps_the_users_own():
    code = "import os, ctr_jax; print(os.environ['XLA_FLAGS'])"
    out = run(code, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    assert out.stdout.split() == ["--xla_force_host_platform_device_count=2", "--xla_cpu_multi_thread_eigen=false"]
    out = run("import os, ctr_jax; print(os.environ['XLA_FLAGS'])", XLA_FLAGS="--xla_cpu_multi_thread_eigen=true")
    assert out.stdout.split() == ["--xla_cpu_multi_thread_eigen=true"]
    out = run("import os, ctr_jax; print(os.environ.get('XLA_FLAGS', 'unset'))", CTR_JAX_KEEP_XLA_FLAGS="1")
    assert out.stdout.split() == ["unset"]


def test_import_after_jax_started_warns():
    out = run("import jax.numpy as jnp; jnp.ones(1).block_until_ready(); import ctr_jax")
    assert "JAX started before `import ctr_jax`" in out.stderr and "RuntimeWarning" in out.stderr
    out = run("import jax; import ctr_jax")  # imported, not started: no warning
    assert "RuntimeWarning" not in out.stderr
