import jax
import pytest

jax.config.update("jax_enable_x64", True)
# JAX's asynchronous CPU dispatch can deadlock a program that holds host callbacks (equinox's traced
# checks) next to while loops (jax-ml/jax#25861; measured here: the second call of a jitted, vmapped
# default solve of 1,000 configurations hangs): see "Known issues" in the README
jax.config.update("jax_cpu_enable_async_dispatch", False)


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    """Drop JAX's compiled programs after every test module: a worker runs many modules, and the
    programs of the earlier ones (the stabilising solves are large) would otherwise pile up in memory."""
    yield
    jax.clear_caches()
