"""asv benchmarks: the headline sweep workloads (`workloads.py`), float64, on this machine's default device.

    asv continuous abf1fb7 HEAD          # both commits, each in its own environment, and their ratios
    asv run HEAD^! && asv publish        # one commit

Each case is a workload of `workloads.py` with a `ShootingSolver(stability=...)` setting (a commit
without the setting runs its only one). `time_sweep` is the steady state (the first call, which
compiles, runs in `setup`), `track_first_call` the first call of a fresh process (compilation and one
run), `track_unstable` how many answers are not stable equilibria (not converged, or not shown stable).
"""

from __future__ import annotations

import time

from . import workloads

CASES = ["table1", "table1-off", "three_tube", "comet_nylon", "continuation"]
_warm: dict[str, tuple] = {}


def _workload(case):
    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    import ctr_jax as ctr

    name, _, stability = case.partition("-")
    return ctr, workloads.WORKLOADS[name](ctr, jnp, stability=stability or "ensure")


def _run(ctr, work):
    import jax

    return jax.block_until_ready(work.run(ctr))


class Sweep:
    params = CASES
    param_names = ["workload"]
    number = 1
    repeat = 3
    rounds = 1
    warmup_time = 0
    timeout = 1800

    def setup(self, case):
        if case not in _warm:
            ctr, work = _workload(case)
            _warm[case] = (ctr, work, _run(ctr, work))  # the first call compiles
        self.ctr, self.work, self.result = _warm[case]

    def time_sweep(self, case):
        _run(self.ctr, self.work)

    def track_unstable(self, case):
        import numpy as np

        stable = getattr(self.result, "stable", None)
        flags = self.result.converged if stable is None or case.endswith("-off") else stable
        return int(np.sum(~np.asarray(flags)))

    track_unstable.unit = "elements"


class FirstCall:
    params = CASES
    param_names = ["workload"]
    number = 1
    repeat = 1
    rounds = 1
    timeout = 1800

    def track_first_call(self, case):
        ctr, work = _workload(case)
        start = time.perf_counter()
        _run(ctr, work)
        return time.perf_counter() - start

    track_first_call.unit = "seconds"
