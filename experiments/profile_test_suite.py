"""Where the test suite's time goes: every XLA compilation, per test, with its program and host callbacks.

    python experiments/profile_test_suite.py [pytest arguments]      # e.g. -n 2 --dist loadfile
    python experiments/profile_test_suite.py --report-only             # summarise the last run again

Runs pytest with this file as a plugin. The plugin wraps `jax._src.compiler.compile_or_get_cached` (a
private JAX function: this is a development tool, not part of the package) and writes one JSON line
per compilation (test, program name, a hash of its StableHLO text, number of host callbacks, seconds;
persistent-cache hits show up as fast compilations) and one per test (wall seconds) to
`.pytest_cache/compile_profile/`. The report prints, per test file, wall and compile seconds, the
programs that cost most, the share of compile time in programs with host callbacks (JAX's persistent
compilation cache does not keep those) and in programs compiled more than once.
"""

from __future__ import annotations

import collections
import glob
import hashlib
import json
import os
import pathlib
import subprocess
import sys
import time

OUTPUT = pathlib.Path(__file__).resolve().parents[1] / ".pytest_cache" / "compile_profile"
_current = {"test": "<collection>"}
_file = None


def _write(record: dict) -> None:
    global _file
    if _file is None:
        OUTPUT.mkdir(parents=True, exist_ok=True)
        _file = open(OUTPUT / f"{os.environ.get('PYTEST_XDIST_WORKER', 'main')}.jsonl", "a")
    _file.write(json.dumps(record) + "\n")
    _file.flush()


def pytest_configure(config):
    from jax._src import compiler

    original = compiler.compile_or_get_cached

    def profiled(backend, computation, devices, compile_options, host_callbacks, *args, **kwargs):
        text_hash = hashlib.sha1(str(computation).encode()).hexdigest()[:16]
        start = time.perf_counter()
        executable = original(backend, computation, devices, compile_options, host_callbacks, *args, **kwargs)
        _write({"test": _current["test"], "kind": "compile", "hash": text_hash, "callbacks": len(host_callbacks),
                "program": str(computation.operation.attributes["sym_name"]).strip('"'),
                "seconds": time.perf_counter() - start})
        return executable

    compiler.compile_or_get_cached = profiled


def pytest_runtest_protocol(item, nextitem):
    _current.update(test=item.nodeid, start=time.perf_counter())  # returns None: pytest runs the test


def pytest_runtest_teardown(item, nextitem):
    _write({"test": item.nodeid, "kind": "wall", "seconds": time.perf_counter() - _current["start"]})


def report(top: int = 25) -> None:
    records = [json.loads(line) for path in glob.glob(str(OUTPUT / "*.jsonl")) for line in open(path)]
    compiles = [r for r in records if r["kind"] == "compile"]
    wall = collections.defaultdict(float)
    for r in records:
        if r["kind"] == "wall":
            wall[r["test"]] += r["seconds"]
    total_compile = sum(r["seconds"] for r in compiles)
    print(f"{len(wall)} tests, {sum(wall.values()):.0f} s of test time (summed over workers), "
          f"{total_compile:.0f} s compiling ({len(compiles)} compilations)")
    with_callbacks = [r for r in compiles if r["callbacks"]]
    print(f"programs with host callbacks: {len(with_callbacks)} compilations, "
          f"{sum(r['seconds'] for r in with_callbacks):.0f} s (not kept by the persistent cache)")
    by_hash = collections.defaultdict(list)
    for r in compiles:
        by_hash[r["hash"]].append(r["seconds"])
    repeated = sum(sum(s) - max(s) for s in by_hash.values())
    print(f"distinct programs: {len(by_hash)}; seconds spent compiling a program again: {repeated:.0f}")
    per_file_wall, per_file_compile = collections.defaultdict(float), collections.defaultdict(float)
    for test, seconds in wall.items():
        per_file_wall[test.split("::")[0]] += seconds
    for r in compiles:
        per_file_compile[r["test"].split("::")[0]] += r["seconds"]
    print("\n  wall s  compile s  file")
    for name in sorted(per_file_wall, key=per_file_wall.get, reverse=True):
        print(f"{per_file_wall[name]:8.0f} {per_file_compile[name]:10.0f}  {name}")
    per_program = collections.defaultdict(lambda: [0, 0.0])
    for r in compiles:
        per_program[r["program"]][0] += 1
        per_program[r["program"]][1] += r["seconds"]
    print(f"\n  compile s  count  program (top {top})")
    for name, (count, seconds) in sorted(per_program.items(), key=lambda kv: -kv[1][1])[:top]:
        print(f"{seconds:11.0f} {count:6d}  {name}")


def main(argv: list[str]) -> int:
    if argv[:1] == ["--report-only"]:
        report()
        return 0
    for path in glob.glob(str(OUTPUT / "*.jsonl")):
        os.remove(path)
    here = pathlib.Path(__file__).resolve().parent
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(here), os.environ.get("PYTHONPATH")])))
    code = subprocess.call([sys.executable, "-m", "pytest", "-p", pathlib.Path(__file__).stem, *argv], env=env)
    report()
    return code


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
