import jax
import pytest

import ctr_jax  # noqa: F401 (before JAX starts: it sets the XLA flag that keeps batched solves from hanging)

jax.config.update("jax_enable_x64", True)


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    """Drop JAX's compiled programs after every test module: a worker runs many modules, and the
    programs of the earlier ones (the stabilising solves are large) would otherwise pile up in memory."""
    yield
    jax.clear_caches()
