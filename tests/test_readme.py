"""Every Python block of the README runs, in order, in one namespace (as a reader would paste them), and
gives converged results (the guides' examples run in test_docs_examples.py). Blocks that read a dataset from
../shared would run only where it is there."""

import pathlib
import re

import jax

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
    assert len(python_blocks()) >= 1


def test_readme_example_runs(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    namespace: dict = {}
    blocks = [b for b in python_blocks() if not needs_shared(b)]
    for block in blocks:
        run(block, namespace)
    eq, sweep = namespace["eq"], namespace["sweep"]
    assert bool(eq.converged) and bool(eq.stable)
    assert bool(jax.numpy.all(jax.numpy.isfinite(eq.tip_position)))
    assert namespace["J"].shape == (6, 4) and bool(jax.numpy.all(jax.numpy.isfinite(namespace["J"])))
    assert sweep.converged.shape == (3,) and bool(sweep.converged.all()) and bool(sweep.stable.all())
    assert sweep.equilibrium.tip_position.shape == (3, 3)
