"""The settings of the shooting solve (`ShootingSolver`): discretisation, integrator, tolerances, root
finders, load ramping and what is done about the stability of a root."""

from __future__ import annotations

import dataclasses
import math
import numbers
from typing import Literal

import diffrax
import equinox as eqx
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from .._rod._integrate import RK4, with_flat_state
from ._root_finders import ROOT_FINDERS, Broyden, Newton

_DEFAULT_TOLERANCE = {jnp.dtype("float64"): 1e-8, jnp.dtype("float32"): 1e-4}
_DEFAULT_DESCENT_NODES = 13


def _plain(value):
    """A NumPy scalar (e.g. an int from a NumPy grid) as the Python number it holds: the static fields
    must be hashable Python values."""
    return value.item() if isinstance(value, np.generic) else value


def _is_int(value) -> bool:
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


def _is_real(value) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


class ShootingSolver(eqx.Module):
    """Settings of the shooting solve.

    - `num_steps`: integration steps over [0, tip], spread over the segments (static).
    - `integrator`: a diffrax explicit Runge-Kutta solver whose tableau is used (default: classic
      RK4, order 4; e.g. `diffrax.Tsit5()` for order 5 with 6 stages).
    - `rtol`, `atol`: Newton stops when its step on the scaled unknowns is below
      `atol + rtol |unknowns|` (dimensionless; the reference moment is sum(EI) / tip arc length).
      Newton converges quadratically, so the answer is then much more accurate than this.
      None: 1e-8 in float64, 1e-4 in float32. `converged` also requires the scaled boundary residual
      below 100 atol.
    - `max_steps`: root-finder iterations (Newton or Broyden) before giving up (then `converged` is False).
    - `max_step`: largest Newton step, relative to 1 + |unknowns| (max norms, scaled unknowns).
    - `root_finder`: the iteration of a search from a given guess (`guess=`, a sweep's continuation
      axis, inverse kinematics, control loops): `ctr.Newton()` (an exact forward-mode Jacobian every
      iteration, quadratic convergence) or `ctr.Broyden()` (the exact Jacobian once, then Broyden's
      rank-one updates: one integration per iteration, several times cheaper per iteration,
      superlinear; along a sweep's continuation axis the neighbour's Jacobian is reused, so no exact
      Jacobian is formed at all).
    - `cold_root_finder`: the iteration of a search from the default guess (`ctr.solve` without
      `guess`, and every element of a `ctr.sweep` that is not continued from its neighbour, retries
      and stabilising polish included), `ctr.Broyden()` by default. One iteration whatever
      `root_finder` is, so that the equilibrium found from the default guess does not depend on it:
      where a configuration has several stable equilibria, the two iterations' paths can end on
      different ones (`experiments/broyden_vs_newton.py` counts them). `ctr.Newton()` here converges
      quadratically but forms N + 2 tangents per iteration: slower in a cold sweep.
    - `load_steps`: K > 1 ramps the loads: solve at 1/K, 2/K, ... of every load, each solve starting
      from the previous one (for large loads that do not converge from the default guess).
    - `stability`: what is done about the elastic stability of the root found.
      "ensure" (default): the conjugate-point test on every root; an unstable root is replaced by
      the stable root of lowest potential energy among those that searches from starts around it
      find (displaced along its unstable mode, both signs; one tube wound by +-90 or +-180 deg);
      where they find none, or the search failed, by the stable equilibrium reached by descending
      the potential energy from it (from the torsionally rigid shape when the search failed),
      polished by shooting; tested again (`Equilibrium.stabilised`). Needs loads with an energy (no tip or distributed
      moment); otherwise the root is only tested. "check": the test only (`Equilibrium.stable`,
      `.margin`). "off": neither (`stable` False, `margin` NaN: stability not established).
    - `descent_nodes`: grid nodes of the energy descent of "ensure" (at least one element per
      segment is added where needed). Its minimum only seeds the shooting polish, so a coarse grid
      does.
    """

    num_steps: int = eqx.field(static=True, default=32, converter=_plain)
    integrator: diffrax.AbstractERK = RK4()
    rtol: float | None = eqx.field(static=True, default=None, converter=_plain)
    atol: float | None = eqx.field(static=True, default=None, converter=_plain)
    max_steps: int = eqx.field(static=True, default=30, converter=_plain)
    max_step: float = eqx.field(static=True, default=1.0, converter=_plain)
    load_steps: int = eqx.field(static=True, default=1, converter=_plain)
    root_finder: Newton | Broyden = eqx.field(static=True, default=Newton())
    cold_root_finder: Newton | Broyden = eqx.field(static=True, default=Broyden())
    stability: Literal["ensure", "check", "off"] = eqx.field(static=True, default="ensure")
    descent_nodes: int = eqx.field(static=True, default=_DEFAULT_DESCENT_NODES, converter=_plain)

    def __check_init__(self):
        for name in ("root_finder", "cold_root_finder"):
            value = getattr(self, name)
            if not isinstance(value, ROOT_FINDERS):
                raise TypeError(f"ShootingSolver.{name}: expected ctr.Newton() or ctr.Broyden(), got {value!r}")
        if self.stability not in ("ensure", "check", "off"):
            raise ValueError("ShootingSolver.stability: expected 'ensure', 'check' or 'off', got "
                             f"{self.stability!r}")
        if not _is_int(self.descent_nodes) or self.descent_nodes < 3:
            raise ValueError(f"ShootingSolver.descent_nodes: expected an int >= 3, got {self.descent_nodes!r}")
        for name in ("num_steps", "max_steps", "load_steps"):
            value = getattr(self, name)
            if not _is_int(value) or value < 1:
                raise ValueError(f"ShootingSolver.{name}: expected an int >= 1, got {value!r}")
        for name in ("rtol", "atol"):
            value = getattr(self, name)
            if value is not None and not (_is_real(value) and math.isfinite(value) and value > 0):
                raise ValueError(f"ShootingSolver.{name}: expected None or a finite number > 0, got {value!r}")
        if not (_is_real(self.max_step) and math.isfinite(self.max_step) and self.max_step > 0):
            raise ValueError(f"ShootingSolver.max_step: expected a finite number > 0, got {self.max_step!r}")
        explicit = getattr(self.integrator, "integrator", self.integrator)  # a FlatState holds one
        if not (isinstance(explicit, diffrax.AbstractERK) and isinstance(explicit.tableau, diffrax.ButcherTableau)):
            raise TypeError("ShootingSolver.integrator: expected an explicit Runge-Kutta diffrax solver with a "
                            f"single Butcher tableau (e.g. ctr.RK4(), diffrax.Tsit5()), got {self.integrator!r}")

    def for_cold_search(self) -> ShootingSolver:
        """These settings for a search from the default guess: `root_finder` becomes `cold_root_finder`
        (settings that differ only in `root_finder` share the compiled cold programs)."""
        if self.root_finder == self.cold_root_finder:
            return self
        return dataclasses.replace(self, root_finder=self.cold_root_finder)

    def for_search(self) -> ShootingSolver:
        """These settings for a program that searches and tests but does not stabilise: "ensure"
        becomes "check" and `descent_nodes` its default (settings that differ only in what is done
        about an unstable root share the compiled search and test)."""
        if self.stability != "ensure" and self.descent_nodes == _DEFAULT_DESCENT_NODES:
            return self
        stability = "check" if self.stability == "ensure" else self.stability
        return dataclasses.replace(self, stability=stability, descent_nodes=_DEFAULT_DESCENT_NODES)

    def for_batches(self) -> ShootingSolver:
        """These settings for vmapped batches: the integrations carry the rod state as one vector
        (`_rod._integrate.FlatState`; the same results, faster there, slower in a single solve)."""
        return dataclasses.replace(self, integrator=with_flat_state(self.integrator))

    @property
    def broyden(self) -> bool:
        """Searches from a given guess iterate with Broyden's method (and hand on its Jacobian)."""
        return isinstance(self.root_finder, Broyden)

    def optimistix_root_finder(self, dtype) -> optx.AbstractRootFinder:
        """`root_finder` as an optimistix root finder with these tolerances (for `dtype`) and step limit."""
        rtol, atol = self.tolerances(dtype)
        return self.root_finder.optimistix_root_finder(rtol, atol, self.max_step)

    def tolerances(self, dtype) -> tuple[float, float]:
        default = _DEFAULT_TOLERANCE.get(jnp.dtype(dtype), 1e-10)
        return (default if self.rtol is None else self.rtol,
                default if self.atol is None else self.atol)
