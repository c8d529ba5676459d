"""Every guide's example runs: the ```python blocks of each page under docs/ run in order in one namespace
(as a reader would paste them) and give what the page says. A block whose fence reads ```python title="not
run" is shown but skipped (slow work: data files, several processes); blocks that read ../shared run only
where that folder is there."""

import pathlib
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
SHARED = ROOT.parent / "shared"
FENCE = re.compile(r"^```python([^\n]*)\n(.*?)^```", re.S | re.M)


def blocks(page: pathlib.Path) -> list[tuple[str, str]]:
    """(fence attributes, code) of each top-level ```python block of a page, in order."""
    return FENCE.findall(page.read_text())


def runnable(attributes: str, code: str) -> bool:
    if "not run" in attributes:
        return False
    return "../shared/" not in code or (SHARED / "datasets").is_dir()


def run_page(name: str, tmp_path, monkeypatch) -> dict:
    monkeypatch.chdir(tmp_path)  # examples write files (sweep.nc, robot files) where they run
    page = DOCS / name
    namespace: dict = {}
    for attributes, code in blocks(page):
        if runnable(attributes, code):
            code = code.replace('"../shared/', f'"{SHARED}/')
            exec(compile(code, str(page), "exec"), namespace)
    return namespace


def finite(x) -> bool:
    return bool(np.all(np.isfinite(np.asarray(x))))


def check_getting_started(ns, tmp_path):
    assert bool(ns["eq"].converged) and bool(ns["eq"].stable)
    assert ns["eq"].positions.shape == ns["eq"].arc_length.shape + (3,)
    assert ns["sweep"].converged.shape == (16,) and bool(ns["sweep"].converged.all())
    assert ns["grid"]["tip_position"].shape == (9, 2, 3) and (tmp_path / "sweep.nc").is_file()


def check_concepts(ns, tmp_path):
    assert bool(ns["eq"].converged)
    assert np.allclose(ns["eq"].rotations[0], np.eye(3))  # R(0) = identity
    assert float(ns["lone"].tip_position[1]) < 0.0  # a lone tube at rotation 0 bends toward -y


def check_solving(ns, tmp_path):
    assert bool(ns["eq"].converged) and bool(ns["eq"].stable)
    assert bool(ns["loaded"].converged) and bool(ns["fine"].converged)
    assert bool(ns["eqs"].converged.all()) and ns["eqs"].tip_position.shape == (3, 3)
    assert bool(ns["warm"].converged) and ns["causes"] == []


def check_derivatives(ns, tmp_path):
    assert ns["jac"].shape == (3, 2) and finite(ns["jac"])
    assert ns["J"].shape == (6, 4) and ns["C"].shape == (6, 6) and finite(ns["C"])
    assert np.allclose(ns["jac"], ns["J"][:3, 2:], atol=1e-6)  # the rotation block of the tip Jacobian
    assert finite(ns["dtip_dcurvature"])


def check_stability(ns, tmp_path):
    assert bool(ns["st"].stable) and bool(ns["minimum"].stable)
    assert ns["found"].num_stable >= 1
    assert ns["path"].stable.shape == (24,)


def check_sweeps(ns, tmp_path):
    assert bool(ns["line"].converged.all()) and ns["line"].equilibrium.tip_position.shape == (32, 3)
    assert ns["grid"]["tip_position"].shape == (9, 2, 3)
    assert ns["opened"]["tip_position"].shape == (9, 2, 3)
    assert np.allclose(ns["opened"]["tip_position"].values, ns["grid"]["tip_position"].values)


def check_devices(ns, tmp_path):
    assert bool(ns["sharded"].converged.all()) and ns["sharded"].converged.shape == (16,)


def check_inverse_kinematics(ns, tmp_path):
    assert bool(ns["ik"].converged.all()) and ns["ik"].joints.rotation.shape == (2, 2)
    assert finite(ns["q"]) and ns["q"].shape == (4,)


def check_force_estimation(ns, tmp_path):
    est = ns["est"]
    assert bool(est.converged) and est.force.shape == (3,) and est.covariance.shape == (3, 3)
    assert float(jnp.linalg.norm(est.equilibrium.tip_position - ns["measured"])) < 1e-6  # it explains the tip


def check_calibration(ns, tmp_path):
    assert bool(ns["cal"].converged)
    assert abs(float(ns["cal"].parameters["curvature"][1]) - ns["true_curvature"]) < 1e-3
    assert float(ns["cal"].rms) < 1e-6
    if (SHARED / "datasets" / "comet-ctr-ndi").is_dir():  # the fit on the recordings, default solver ("ensure")
        assert bool(ns["lab_cal"].converged)
        # regression pins with the documented figures (docs/guides/calibration.md) plus margins: the first
        # half of the session fits to 2.17 mm RMS, the held-out second half is predicted to 4.40 mm; a
        # change of the model or the solver that moves them past 3 mm / 5.5 mm is a change of results to
        # explain. Every held-out configuration is predicted (no NaN: a failed or unstable solve).
        assert float(ns["lab_cal"].rms) < 3e-3
        assert bool(jnp.all(jnp.isfinite(ns["predicted"])))
        assert ns["held_out_rms"] < 5.5e-3


def check_design(ns, tmp_path):
    expected = np.pi / 2 / (ns["L"] * np.sqrt(ns["EI"] / ns["GJ"]))
    assert ns["result"].converged and not ns["result"].violated
    assert abs(ns["kappa"] / expected - 1) < 1e-3
    assert ns["within"].fraction == 1.0 and ns["beyond"].fraction < 1.0


def check_cli(ns, tmp_path):
    assert (tmp_path / "my_robot.toml").is_file()
    assert ns["loaded"].robot.num_tubes == 2 and "home" in ns["loaded"].joints
    assert bool(ns["eq"].converged)


PAGES = {
    "getting-started.md": check_getting_started,
    "concepts.md": check_concepts,
    "guides/solving.md": check_solving,
    "guides/derivatives.md": check_derivatives,
    "guides/stability.md": check_stability,
    "guides/sweeps.md": check_sweeps,
    "guides/devices.md": check_devices,
    "guides/inverse-kinematics.md": check_inverse_kinematics,
    "guides/force-estimation.md": check_force_estimation,
    "guides/calibration.md": check_calibration,
    "guides/design.md": check_design,
    "guides/cli.md": check_cli,
}


def test_every_guide_is_checked():
    guides = {str(p.relative_to(DOCS)) for p in (DOCS / "guides").glob("*.md")}
    assert guides <= set(PAGES)
    for name in PAGES:
        assert any(runnable(*b) for b in blocks(DOCS / name)), name


@pytest.mark.parametrize("name", list(PAGES))
def test_page_examples_run(name, tmp_path, monkeypatch):
    namespace = run_page(name, tmp_path, monkeypatch)
    PAGES[name](namespace, tmp_path)
    assert jax.config.jax_enable_x64  # the pages turn float64 on, as the tests do
