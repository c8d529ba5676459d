import os
import pathlib

# The suite's time is mostly XLA compiling programs that then run a few times, so compile for speed of
# compilation: XLA's CPU fusion emitters off (1.2x-2x faster compiles, runs as fast or faster) and LLVM's
# optimisation level 0 (the 3-tube solve compiles in 16 s instead of 27 s; a vmapped program runs up to
# 5x slower). experiments/compile_flags.py measures both; on two test files the wall went 409 -> 251 s.
# And no parallel LLVM code generation: the two pytest-xdist workers keep both cores busy, where splitting
# the module is overhead (one core: the stabilising solve's compile 9.7 -> 8.4 s). Tests only: the library
# leaves XLA's defaults to its users. Set before JAX starts its CPU backend, inherited by the subprocess tests.
os.environ["XLA_FLAGS"] = (
    os.environ.get("XLA_FLAGS", "") + " --xla_cpu_use_fusion_emitters=false --xla_backend_optimization_level=0"
    " --xla_cpu_parallel_codegen_split_count=1"
).strip()

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_enable_x64", True)

# JAX's persistent compilation cache, shared by the test modules and the pytest-xdist workers: the
# same solver programs are compiled by many modules (and again after a module's cache release
# below), and compilation dominates the suite's time. Programs with host callbacks (traced checks)
# are not cached, so those still compile. CTR_JAX_TEST_CACHE=off turns it off.
_TEST_CACHE = os.environ.get("CTR_JAX_TEST_CACHE", str(pathlib.Path(__file__).parent.parent / ".pytest_cache" / "jax"))
if _TEST_CACHE.strip().lower() not in ("off", "0", "none", ""):
    jax.config.update("jax_compilation_cache_dir", _TEST_CACHE)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


# a worker keeps its traced and compiled programs from module to module (later modules reuse the same
# solver programs without tracing them again) until its resident memory passes this, and after a release
# until it has grown by the second figure: freed memory stays with the process (its resident size
# hardly drops), so releasing after every module past the first figure would only retrace programs
_RELEASE_ABOVE_GIB = 4.0
_RELEASE_AFTER_GROWTH_GIB = 1.0
_last_release_gib = [0.0]


def _resident_gib() -> float:
    """This process's resident memory (GiB); +inf where /proc is not there (then every module releases)."""
    try:
        with open("/proc/self/statm") as statm:
            pages = int(statm.read().split()[1])
    except (OSError, ValueError, IndexError):
        return float("inf")
    return pages * os.sysconf("SC_PAGE_SIZE") / 2**30


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    """Drop JAX's compiled programs after a test module when the worker's memory has grown past
    `_RELEASE_ABOVE_GIB` (and by `_RELEASE_AFTER_GROWTH_GIB` since the last release): a worker runs many
    modules, and their programs (the stabilising solves are large) would otherwise pile up in memory."""
    yield
    resident = _resident_gib()
    if resident == float("inf") or resident > max(_RELEASE_ABOVE_GIB, _last_release_gib[0] + _RELEASE_AFTER_GROWTH_GIB):
        jax.clear_caches()
        _last_release_gib[0] = resident
