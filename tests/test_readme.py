"""Every Python block of the README runs, in order, in one namespace (as a reader would paste them), and
gives converged results. Blocks that read a dataset from ../shared run only where it is there."""

import pathlib
import re

import jax
import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
SHARED = ROOT.parent / "shared"


def python_blocks():
    return re.findall(r"```python\n(.*?)```", README.read_text(), re.S)


def needs_shared(block: str) -> bool:
    return "../shared/" in block


def run(block: str, namespace: dict) -> None:
    # paths into ../shared are relative to the repository, the test runs in a temporary folder
    block = block.replace('"../shared/', f'"{SHARED}/')
    exec(compile(block, str(README), "exec"), namespace)


def test_readme_has_python_blocks():
    blocks = python_blocks()
    assert len(blocks) >= 2 and any(needs_shared(b) for b in blocks)


def test_readme_example_runs(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # the example writes sweep.nc
    namespace: dict = {}
    blocks = [b for b in python_blocks() if not needs_shared(b)]
    for block in blocks:
        run(block, namespace)
    assert bool(namespace["eq"].converged)
    assert bool(namespace["eqs"].converged.all())
    assert namespace["jac"].shape == (3, 2)
    assert namespace["minimum"].energy.shape == () and (tmp_path / "sweep.nc").is_file()
    assert namespace["q"].shape == (4,) and bool(jax.numpy.all(jax.numpy.isfinite(namespace["q"])))


@pytest.mark.skipif(not (SHARED / "datasets" / "comet-ctr-ndi").is_dir(),
                    reason="the comet-ctr-ndi dataset is not in ../shared/datasets")
def test_readme_dataset_blocks_run(tmp_path, monkeypatch):
    import jax
    import jax.numpy as jnp
    import numpy as np

    import ctr_jax as ctr

    monkeypatch.chdir(tmp_path)
    namespace: dict = {"jax": jax, "jnp": jnp, "ctr": ctr}  # the imports of the first block
    for block in python_blocks():
        if needs_shared(block):
            run(block, namespace)
    assert np.isfinite(float(namespace["cal"].rms))
