"""Mutation check of the test suite (issue 44): does each test fail on a deliberately broken library?

For each mutation below, `ctr_jax/`, `tests/` and `pyproject.toml` are copied to a temporary
directory, one exact text replacement is applied to one file there (the original text must occur
exactly once, so the script fails loudly when the code has moved on), and the mutation's tests run
against the copy in a subprocess pinned to core 1 (`taskset -c 1 python -c RUNNER`: `pytest.main` with
`-q --tb=line -p no:cacheprovider -p no:xdist`, cwd, PYTHONPATH and sys.path[0] the copy; after
collection it asserts that the `ctr_jax` the tests imported is the copy's, not the editable install's).
A test that fails "caught" the mutation, one that passes let it "survive". The unmutated copy runs
every test first and must pass.

All tests of one mutation run in one pytest process without -x (the compiled programs are shared and
every test's outcome is recorded); JAX's persistent compilation cache is shared between the runs
(`--cache`; its keys are the compiled programs, so a mutated program is never served an unmutated one).

    python experiments/mutations.py [--only NAME] [--list] [--tests NODEID ...] [--skip-baseline]
                                    [--results FILE] [--cache DIR] [--keep]
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import shutil
import subprocess
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parent.parent

STABILITY_HESSIAN = "tests/test_stability.py::test_conjugate_point_test_agrees_with_the_energy_hessian"
STABLE_UNDER_LOAD = "tests/test_stability.py::test_reference_configuration_is_stable_under_load"
THREE_TUBE_CASE_0 = ("tests/test_convergence_and_transitions.py::test_three_tubes_with_transitions_match_independent"
                     "_adaptive_solve[translation0-rotation_deg0-force0-moment0-None]")
SOFT_SWEEP = ("tests/test_physical_equilibria.py::test_soft_robot_sweep_finds_unstable_roots_and_ends_on_stable"
              "_equilibria")
IK_TRUTH = "tests/test_inverse_kinematics.py::test_hidden_truth_targets_and_unreachable_ones"
FORCE_TRUTH = "tests/test_force_estimation.py::test_hidden_forces_are_recovered_and_the_covariance_is_calibrated"
FORCE_MISMATCH = "tests/test_force_estimation.py::test_pose_measured_force_only_fit_flags_a_stiffness_mismatch"
CALIBRATION_TRUTH = ("tests/test_calibration.py::test_torsion_ratio_and_tip_offset_from_independent_data_and_held"
                     "_out_prediction")
CALIBRATION_JACOBIAN = "tests/test_calibration.py::test_residual_jacobian_of_the_fit_matches_finite_differences"
CALIBRATION_UNSTABLE_START = ("tests/test_calibration.py::test_a_starting_equilibrium_that_is_unstable_is_fitted_on"
                              "_its_stable_shape")
JACOBIAN_FD = "tests/test_derivatives.py::test_jacobian_matches_finite_differences[three-tube]"
FORCE_POSE_THREE_TUBES = "tests/test_force_estimation.py::test_force_and_moment_from_a_measured_pose_on_three_tubes"

# name, what it breaks, file, original text, replacement, tests
MUTATIONS = [
    ("M1", "stability margin sign flipped (conjugate-point test)", "ctr_jax/_shooting/_conjugate_point.py",
     "    return determinant, jnp.where(positive, smallest, -jnp.abs(smallest))",
     "    return determinant, -jnp.where(positive, smallest, -jnp.abs(smallest))",
     [STABILITY_HESSIAN, STABLE_UNDER_LOAD, THREE_TUBE_CASE_0, SOFT_SWEEP]),
    ("M2", "EI 5% high in the independent SciPy truth (tests/helpers.py tube_specs)", "tests/helpers.py",
     "TubeSpec(length=float(t.length), bending_stiffness=float(t.bending_stiffness),",
     "TubeSpec(length=float(t.length), bending_stiffness=1.05 * float(t.bending_stiffness),",
     [IK_TRUTH, FORCE_TRUTH, CALIBRATION_TRUTH, THREE_TUBE_CASE_0]),
    ("M3a", "implicit term of the tip rotation's derivative dropped (IFT: dR/dx only)", "ctr_jax/_rod/_problem.py",
     "            partials.d_rotation[..., m:] + partials.d_rotation[..., :m] @ d_unknowns)",
     "            partials.d_rotation[..., m:])",
     [JACOBIAN_FD, CALIBRATION_JACOBIAN, FORCE_TRUTH, FORCE_MISMATCH, FORCE_POSE_THREE_TUBES]),
    ("M3b", "calibration's tip Jacobian without the tool-offset term dR/dz t", "ctr_jax/_inverse/_calibration.py",
     "        d_tip = d_position + jnp.einsum(\"ijk,j->ik\", d_rotation, tool) + rotation @ d_tool",
     "        d_tip = d_position + rotation @ d_tool",
     [CALIBRATION_JACOBIAN, CALIBRATION_TRUTH]),
    ("M4a", "force estimation: degrees of freedom forget the estimated unknowns",
     "ctr_jax/_inverse/_force_estimation.py",
     "    degrees = measured.shape[0] - measured_rank",
     "    degrees = measured.shape[0]",
     [FORCE_MISMATCH]),
    ("M4b", "force estimation: chi-squared from the position residual only",
     "ctr_jax/_inverse/_force_estimation.py",
     "chi_squared=jnp.sum(measured**2),",
     "chi_squared=jnp.sum(measured[:3]**2),",
     [FORCE_MISMATCH]),
    ("M5a", "_descend_to_stable keeps the root it was given", "ctr_jax/_shooting/_solve.py",
     "    energy = moments_are_zero(loads)\n    if \"nearby\" in stages:",
     "    return root\n    energy = moments_are_zero(loads)\n    if \"nearby\" in stages:",
     [SOFT_SWEEP, CALIBRATION_UNSTABLE_START]),
    ("M5b", "the energy descent's 'better' rule never accepts", "ctr_jax/_shooting/_solve.py",
     "        better = new.stable | (new.converged & jnp.logical_not(current.converged))",
     "        better = jnp.zeros_like(new.stable)",
     [SOFT_SWEEP, CALIBRATION_UNSTABLE_START]),
]

# run inside the subprocess: the copy first on sys.path, pytest in-process, and a plugin that checks
# where ctr_jax came from and records every test's outcome (JSON, to the file named by argv[1])
_RUNNER = r"""
import json, os, sys
root = os.path.realpath(os.getcwd())
sys.path.insert(0, root)
import pytest

class Record:
    def __init__(self):
        self.outcomes, self.origin = {}, None

    def pytest_collection_finish(self, session):
        import ctr_jax
        self.origin = os.path.realpath(ctr_jax.__file__)
        if not self.origin.startswith(root + os.sep):
            raise SystemExit(f"ctr_jax imported from {self.origin}, not from the copy {root}")
        print(f"ctr_jax imported from {self.origin}", flush=True)

    def pytest_runtest_logreport(self, report):
        if report.failed:
            self.outcomes[report.nodeid] = "failed"
        elif report.when == "call" and report.nodeid not in self.outcomes:
            self.outcomes[report.nodeid] = report.outcome
        elif report.when == "setup" and report.skipped:
            self.outcomes[report.nodeid] = "skipped"

record = Record()
code = pytest.main(sys.argv[2:], plugins=[record])
with open(sys.argv[1], "w") as f:
    json.dump(dict(outcomes=record.outcomes, origin=record.origin, code=int(code)), f)
sys.exit(int(code))
"""


def copy_tree(destination: pathlib.Path) -> None:
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", ".pytest_cache")
    for name in ("ctr_jax", "tests"):
        shutil.copytree(ROOT / name, destination / name, ignore=ignore)
    shutil.copy2(ROOT / "pyproject.toml", destination / "pyproject.toml")


def apply(copy: pathlib.Path, path: str, original: str, replacement: str) -> None:
    target = copy / path
    text = target.read_text()
    count = text.count(original)
    if count != 1:
        raise SystemExit(f"{path}: the mutation's original text occurs {count} times, not once:\n{original}")
    target.write_text(text.replace(original, replacement))


def run_tests(copy: pathlib.Path, tests: list[str], cache: str, log) -> tuple[dict, float]:
    outcome_file = copy / "outcomes.json"
    env = dict(os.environ, PYTHONPATH=str(copy), CTR_JAX_TEST_CACHE=cache)
    command = ["taskset", "-c", "1", sys.executable, "-c", _RUNNER, str(outcome_file),
               "-q", "--tb=line", "-p", "no:cacheprovider", "-p", "no:xdist", *tests]
    start = time.perf_counter()
    process = subprocess.run(command, cwd=copy, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    wall = time.perf_counter() - start
    shown = []
    for line in process.stdout.strip().splitlines():
        if str(copy) in line and not line.startswith("ctr_jax imported"):  # --tb=line: where and why it failed
            shown.append("  " + line.replace(str(copy) + os.sep, "")[:400])
        elif line.startswith(("ctr_jax imported", "FAILED", "ERROR", "= ")) or " passed" in line or " failed" in line:
            shown.append(line)
    log("    | " + "\n    | ".join(shown))
    if not outcome_file.exists():
        log(process.stdout[-4000:])
        raise SystemExit("the pytest subprocess wrote no outcomes")
    result = json.loads(outcome_file.read_text())
    if not result["origin"] or not result["origin"].startswith(str(copy.resolve())):
        raise SystemExit(f"ctr_jax came from {result['origin']}")
    return result["outcomes"], wall


def expand(tests: list[str], outcomes: dict) -> list[str]:
    """The node ids of `tests`, a file or folder replaced by the tests collected from it."""
    return [n for t in tests for n in ([t] if "::" in t else [o for o in outcomes if o.startswith(t)] or [t])]


def short(test: str) -> str:
    file, _, name = test.partition("::")
    return f"{pathlib.Path(file).stem.removeprefix('test_')}::{name}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", action="append", help="run only this mutation (repeatable)")
    parser.add_argument("--list", action="store_true", help="list the mutations and their tests, run nothing")
    parser.add_argument("--tests", nargs="+", metavar="NODEID", help="run these tests instead of the mutations' own")
    parser.add_argument("--skip-baseline", action="store_true", help="do not run the unmutated copy first")
    parser.add_argument("--results", help="also write the output to this file")
    parser.add_argument("--cache", default=os.path.join(tempfile.gettempdir(), "ctr_jax_mutation_cache"),
                        help="JAX persistent compilation cache shared by the runs ('off': none)")
    parser.add_argument("--keep", action="store_true", help="keep the temporary copies")
    args = parser.parse_args()

    names = [m[0] for m in MUTATIONS]
    chosen = [m for m in MUTATIONS if not args.only or m[0] in args.only]
    if args.tests:
        chosen = [(*m[:5], list(args.tests)) for m in chosen]
    if args.only and len(chosen) != len(set(args.only)):
        raise SystemExit(f"unknown mutation in {args.only}; known: {names}")
    lines: list[str] = []

    def log(text: str = "") -> None:
        print(text, flush=True)
        lines.append(text)
        if args.results:
            pathlib.Path(args.results).write_text("\n".join(lines) + "\n")

    log("$ python " + " ".join([os.path.relpath(__file__, ROOT), *sys.argv[1:]]))
    for name, what, path, original, replacement, tests in chosen:
        found = (ROOT / path).read_text().count(original)
        if found != 1:
            raise SystemExit(f"{name}: {path}: the original text occurs {found} times, not once:\n{original}")
        log(f"{name}: {what}\n    {path}\n    - {original.strip()}\n    + {replacement.strip()}")
        for test in tests:
            log(f"      {test}")
    if args.list:
        return

    work = pathlib.Path(tempfile.mkdtemp(prefix="ctr_jax_mutations_"))
    rows = []
    total = time.perf_counter()
    try:
        if not args.skip_baseline:
            tests = sorted({t for m in chosen for t in m[5]})
            log(f"\nbaseline (unmutated copy): the {len(tests)} test arguments above")
            copy = work / "baseline"
            copy_tree(copy)
            outcomes, wall = run_tests(copy, tests, args.cache, log)
            tests = expand(tests, outcomes)
            failed = [t for t in tests if outcomes.get(t) != "passed"]
            log(f"    baseline: {len(tests) - len(failed)}/{len(tests)} passed, {wall:.0f} s")
            if failed:
                raise SystemExit(f"the baseline does not pass: {failed}")
        for name, what, path, original, replacement, tests in chosen:
            log(f"\n{name}: {what}")
            copy = work / name
            copy_tree(copy)
            apply(copy, path, original, replacement)
            outcomes, wall = run_tests(copy, tests, args.cache, log)
            for test in expand(tests, outcomes):
                state = outcomes.get(test, "not run")
                verdict = {"failed": "caught", "passed": "survived"}.get(state, state)
                rows.append((name, short(test), verdict))
                log(f"    {verdict:8s} {short(test)}")
            log(f"    {wall:.0f} s")
    finally:
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)

    width = max(len(r[1]) for r in rows) if rows else 10
    log(f"\n{'mutation':8s}  {'test':{width}s}  verdict")
    for name, test, verdict in rows:
        log(f"{name:8s}  {test:{width}s}  {verdict}")
    caught = sum(r[2] == "caught" for r in rows)
    log(f"\n{caught}/{len(rows)} (mutation, test) pairs caught; "
        f"mutations caught by at least one test: "
        f"{sum(any(r[0] == m[0] and r[2] == 'caught' for r in rows) for m in chosen)}/{len(chosen)}; "
        f"total {time.perf_counter() - total:.0f} s")


if __name__ == "__main__":
    main()
