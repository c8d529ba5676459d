import jax
import pytest

jax.config.update("jax_enable_x64", True)


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    """Drop JAX's compiled programs after every test module: a worker runs many modules, and the
    programs of the earlier ones (the stabilising solves are large) would otherwise pile up in memory."""
    yield
    jax.clear_caches()
