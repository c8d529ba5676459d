"""An augmented-Lagrangian Levenberg-Marquardt solver for smooth problems with a least-squares objective,
equality and inequality constraints, box bounds and a projection:

    minimise 1/2 |r(y)|^2   subject to   h(y) = 0,  g(y) <= 0,  y in the set `project` maps onto.

With multipliers (lambda, nu) and penalty mu, the augmented Lagrangian of Powell, Hestenes and
Rockafellar is again a sum of squares,
    1/2 |r|^2 + 1/2 mu |h + lambda / mu|^2 + 1/2 mu |max(0, g + nu / mu)|^2 + const,
so each outer iteration minimises it by Levenberg-Marquardt with the exact Jacobians the callback
gives, projecting every step; then lambda += mu h, nu = max(0, nu + mu g), and mu grows tenfold where
the violation is above the tolerance and did not fall by 4x. Host-side (NumPy): the callback is a
compiled JAX program, and the Jacobian it returns is the problem's own block structure (the design's
parameters and each target's joints), which a generic solver would form column by column over all of them.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np


@dataclasses.dataclass
class Evaluation:
    """What the callback returns at y: residuals r (R,), equalities h (E,), inequalities g (G,) and
    their Jacobians (rows x len(y)); `ok` False where the model could not be evaluated (a failed
    solve): the step that led there is rejected."""

    r: np.ndarray
    dr: np.ndarray
    h: np.ndarray
    dh: np.ndarray
    g: np.ndarray
    dg: np.ndarray
    ok: bool
    extra: object = None
    reason: str = ""  # why `ok` is False

    @property
    def violation(self) -> float:
        """The largest constraint violation, max(|h|, max(g, 0)) (0 when there are none)."""
        parts = [np.abs(self.h), np.maximum(self.g, 0.0), [0.0]]
        return float(max(np.max(p) for p in parts if len(p)))


@dataclasses.dataclass
class Outcome:
    y: np.ndarray
    evaluation: Evaluation
    converged: bool
    history: list[dict]
    num_evaluations: int
    message: str


def _merit(ev: Evaluation, lam, nu, mu):
    shifted = np.maximum(0.0, ev.g + nu / mu)
    residual = np.concatenate([ev.r, np.sqrt(mu) * (ev.h + lam / mu), np.sqrt(mu) * shifted])
    active = (ev.g + nu / mu > 0).astype(float)[:, None]
    jacobian = np.concatenate([ev.dr, np.sqrt(mu) * ev.dh, np.sqrt(mu) * active * ev.dg], axis=0)
    return residual, jacobian


def solve_augmented_lagrangian(evaluate: Callable[[np.ndarray], Evaluation], y0: np.ndarray,
                               project: Callable[[np.ndarray], np.ndarray], *, tolerance: float = 1e-3,
                               step_tolerance: float = 1e-9, mu: float = 10.0, max_outer: int = 40,
                               max_inner: int = 15, max_evaluations: int = 400,
                               callback: Callable[[dict], None] | None = None,
                               on_accept: Callable[[Evaluation], None] | None = None,
                               reseed: Callable[[np.ndarray, Evaluation], np.ndarray | None] | None = None) -> Outcome:
    """Minimise as in the module docstring from `y0`; `tolerance`: the largest constraint violation
    accepted (in the constraints' own scaled units); `step_tolerance`: an inner minimisation ends when
    the step's max norm falls below it; `callback(entry)` after every outer iteration (its history
    entry), `on_accept(evaluation)` at every accepted point (e.g. to warm-start the next); `reseed(y,
    evaluation)` after an outer iteration that did not end the solve: another point to go on from (None:
    none), taken where its augmented Lagrangian is lower (a global move the local steps cannot make).
    **Returns:** `Outcome` (`converged`: feasible to `tolerance`
    and stationary)."""
    y = project(np.asarray(y0, float))
    ev = evaluate(y)
    evaluations = 1
    if not ev.ok:
        return Outcome(y, ev, False, [], evaluations, f"the model could not be evaluated at the start: {ev.reason}")
    lam, nu = np.zeros(ev.h.shape), np.zeros(ev.g.shape)
    damping = 1e-3
    history = []
    message = "reached the iteration limit"
    converged = False
    previous_violation = ev.violation
    for outer in range(max_outer):
        stationary = False
        for _ in range(max_inner):
            residual, jacobian = _merit(ev, lam, nu, mu)
            merit = 0.5 * residual @ residual
            normal = jacobian.T @ jacobian
            gradient = jacobian.T @ residual
            scale = np.diag(normal) + 1e-12 * (1.0 + np.max(np.diag(normal), initial=0.0))
            accepted = False
            while damping < 1e12 and evaluations < max_evaluations:
                step = np.linalg.solve(normal + damping * np.diag(scale), -gradient)
                trial_y = project(y + step)
                trial = evaluate(trial_y)
                evaluations += 1
                if trial.ok:
                    trial_residual, _ = _merit(trial, lam, nu, mu)
                    trial_merit = 0.5 * trial_residual @ trial_residual
                    if trial_merit < merit:
                        taken = trial_y - y
                        y, ev = trial_y, trial
                        if on_accept is not None:
                            on_accept(ev)
                        damping = max(damping / 3.0, 1e-9)
                        accepted = True
                        break
                damping *= 4.0
            if not accepted or np.max(np.abs(taken), initial=0.0) < step_tolerance or \
                    merit - trial_merit < 1e-12 * (1.0 + merit):
                stationary = True
                break
        violation = ev.violation
        entry = {"iteration": outer, "objective": float(0.5 * ev.r @ ev.r), "violation": violation, "penalty": mu,
                 "evaluations": evaluations, "damping": damping}
        history.append(entry)
        if callback is not None:
            callback(entry)
        done = violation <= tolerance and stationary
        if evaluations >= max_evaluations and not done:
            message = "reached the evaluation limit"
            break
        if not done:
            lam = lam + mu * ev.h
            nu = np.maximum(0.0, nu + mu * ev.g)
            if violation > tolerance and violation > 0.25 * previous_violation:
                mu *= 10.0
            previous_violation = violation
        proposal = None if reseed is None or evaluations >= max_evaluations else reseed(y, ev)
        moved = False
        if proposal is not None:
            trial = evaluate(project(proposal))
            evaluations += 1
            if trial.ok:
                now, _ = _merit(ev, lam, nu, mu)
                then, _ = _merit(trial, lam, nu, mu)
                if then @ then < now @ now:
                    y, ev, moved = project(proposal), trial, True
                    if on_accept is not None:
                        on_accept(ev)
                    entry["reseeded"] = True
        if done and not moved:
            converged, message = True, "stationary with the constraints met"
            break
        damping = 1e-3  # a new merit function: start the trust region afresh
    return Outcome(y, ev, converged, history, evaluations, message)
