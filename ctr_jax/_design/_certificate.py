"""The snap-free certificate of a design: a dense count of stable equilibria over its translation range
times the full circle of relative rotations (`ctr.count_stable_equilibria`), independent of the
surrogate the optimisation used."""

from __future__ import annotations

import itertools

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from .._batch._multiplicity import count_stable_equilibria
from .._inverse._joint_limits import JointLimits, feasible_joints
from .._joints import Joints
from .._loads import Loads
from .._robot import Robot


class SnapCertificate(eqx.Module):
    """Result of `snap_free_certificate`.

    - `fraction`: the fraction of the checked configurations with exactly one stable equilibrium
      (1.0: snap-free at this resolution).
    - `snap_free` bool: `fraction == 1`.
    - `translations` (T, N) m, `rotations` (R, N) rad (tube 0 at 0: the relative rotations checked),
      `num_stable` (T, R) int (0: none found; -1: joints not valid, not counted).
    - `num_starts`: starts per configuration.
    """

    fraction: float
    snap_free: bool
    translations: np.ndarray
    rotations: np.ndarray
    num_stable: np.ndarray
    num_starts: int = eqx.field(static=True)

    @property
    def resolution(self) -> str:
        return (f"{self.translations.shape[0]} translations x {self.rotations.shape[0]} relative rotations, "
                f"{self.num_starts} starts each")


def translation_samples(robot: Robot, translation_min, translation_max, per_tube: int) -> np.ndarray:
    """The distinct valid translations (T, N) m of a grid of `per_tube` values per tube over the range,
    each clamped onto the nesting rules."""
    feasible = feasible_joints(robot, JointLimits(translation_min=jnp.asarray(translation_min),
                                                   translation_max=jnp.asarray(translation_max)))
    n = robot.num_tubes
    grid = np.linspace(0.0, 1.0, per_tube) if per_tube > 1 else np.array([0.5])
    samples = []
    for fractions in itertools.product(grid, repeat=n):
        unit = np.concatenate([np.asarray(fractions), np.zeros(n)])
        samples.append(np.asarray(feasible.from_unit_box(jnp.asarray(unit)))[:n])
    return np.unique(np.round(np.array(samples), 12), axis=0)


def rotation_samples(num_tubes: int, per_tube: int) -> np.ndarray:
    """Relative rotations (R, N) rad: tube 0 at 0, the others on `per_tube` angles over the circle
    each (pi among them when `per_tube` is even)."""
    angles = 2 * np.pi * np.arange(per_tube) / per_tube
    return np.array([(0.0, *combo) for combo in itertools.product(angles, repeat=num_tubes - 1)])


def snap_free_certificate(robot: Robot, translation_min, translation_max, loads: Loads | None = None, *,
                          translations_per_tube: int = 3, rotations_per_tube: int = 24, num_starts: int = 16,
                          progress: bool = False) -> SnapCertificate:
    """Count the stable equilibria of `robot` under `loads` at every valid translation of a grid over
    [translation_min, translation_max] (m, one per tube) times every relative rotation of a grid over
    the full circle; snap-free where every configuration has exactly one."""
    translations = translation_samples(robot, translation_min, translation_max, translations_per_tube)
    rotations = rotation_samples(robot.num_tubes, rotations_per_tube)
    beta = np.repeat(translations[:, None], rotations.shape[0], axis=1)
    alpha = np.broadcast_to(rotations[None], beta.shape)
    found = count_stable_equilibria(robot, Joints(jnp.asarray(beta), jnp.asarray(alpha)), loads,
                                    num_starts=num_starts, progress=progress)
    counts = np.where(found.valid, found.num_stable, -1)
    checked = counts >= 0
    fraction = float(np.mean(counts[checked] == 1)) if np.any(checked) else 0.0
    return SnapCertificate(fraction=fraction, snap_free=bool(fraction == 1.0), translations=translations,
                           rotations=rotations, num_stable=counts, num_starts=num_starts)
