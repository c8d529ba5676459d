"""The README's Python example runs and gives converged results."""

import pathlib
import re

README = pathlib.Path(__file__).resolve().parents[1] / "README.md"


def test_readme_example_runs(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # the example writes sweep.nc
    block = re.search(r"```python\n(.*?)```", README.read_text(), re.S).group(1)
    namespace: dict = {}
    exec(compile(block, str(README), "exec"), namespace)
    assert bool(namespace["eq"].converged)
    assert bool(namespace["eqs"].converged.all())
    assert namespace["jac"].shape == (3, 2)
