"""The installed package stands on its declared dependencies: SciPy is a test extra only."""

import subprocess
import sys

_WITHOUT_SCIPY = """
import importlib.abc, sys
class NoScipy(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path, target=None):
        if name == "scipy" or name.startswith("scipy."):
            raise ImportError(f"{name} is blocked by the test")
sys.meta_path.insert(0, NoScipy())
import ctr_jax, ctr_jax._cli._app, ctr_jax._io._plot, ctr_jax.datasets
assert "scipy" not in sys.modules
print("imported")
"""


def test_the_package_imports_without_scipy():
    result = subprocess.run([sys.executable, "-c", _WITHOUT_SCIPY], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "imported"


def test_dataset_loaders_live_in_ctr_jax_datasets_only():
    import pytest

    import ctr_jax as ctr
    import ctr_jax.datasets

    for name in ("CometSession", "comet_joints", "load_comet_dataset", "load_comet_session"):
        assert callable(getattr(ctr_jax.datasets, name)) and name not in dir(ctr)
        with pytest.raises(AttributeError, match=f"no attribute '{name}'"):
            getattr(ctr, name)
    with pytest.raises(AttributeError, match="no attribute 'load_comet'"):
        ctr.load_comet


def test_the_api_reference_covers_every_public_name():
    import pathlib
    import re
    import types

    import ctr_jax as ctr

    docs = pathlib.Path(__file__).resolve().parents[1] / "docs" / "api"
    pages = "\n".join(p.read_text() for p in docs.glob("*.md"))
    documented = set(re.findall(r"^::: ctr_jax\.(?:_io\._plot\.)?(\w+)", pages, re.M))
    public = {name for name in dir(ctr)
              if not name.startswith("_") and not isinstance(getattr(ctr, name), types.ModuleType)}
    public |= {"datasets"}
    assert public - documented == set()


def test_dir_lists_the_lazy_plotting_functions():
    import ctr_jax as ctr

    names = dir(ctr)
    for name in ("plot_backbone", "plot_tube_profiles", "plot_workspace", "plot_sweep", "solve", "diagnose",
                 "UnitWarning"):
        assert name in names
    assert callable(ctr.diagnose) and ctr.diagnose.__doc__
