"""Joint limits: the nesting rules of `ctr.solve` plus a user's actuator limits, as a feasible set.

For translations beta (m, outermost first) the feasible set is the polytope
    lower_i <= beta_i <= upper_i              (user limits, beta_i <= 0, distal end beta_i + L_i > 0)
    beta_i <= beta_{i-1}                       (base order: an inner base cannot pass its outer one's)
    beta_i >= beta_{i-1} + L_{i-1} - L_i       (tip order: an inner tube ends at or beyond its outer one)
and rotations alpha (rad) lie in optional boxes. The chain structure makes the set easy to work with:
the values of beta_i that some feasible beta_{i+1..N} completes form an interval (`chain_lower`,
`chain_upper`, computed backwards), so clamping tube by tube, outermost first, lands exactly in the set
(`clamp`, a retraction: feasible points are left unchanged). `ctr.inverse_kinematics` and `ctr.ik_step`
step with the active constraints held (`constraint_rows`) and clamp what remains.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from .._configuration import NESTING_TOLERANCE
from .._robot import Robot
from .._validation import is_concrete

# a tube's distal end stays at least this fraction of its length beyond s = 0 (ctr.solve needs > 0)
_END_FRACTION = 1e-3


class JointLimits(eqx.Module):
    """A user's joint limits, one entry per tube (outermost first), SI units; None: no limit.

    - `translation_min`, `translation_max` (N,) m: bounds on beta_i (beta_i <= 0 and the nesting
      rules of `ctr.solve` always apply in addition).
    - `rotation_min`, `rotation_max` (N,) rad: bounds on alpha_i (default: none, rotations free).

    Scalars broadcast to every tube; an infinite entry means no bound for that tube.
    """

    translation_min: Float[Array, " N"] | None = None
    translation_max: Float[Array, " N"] | None = None
    rotation_min: Float[Array, " N"] | None = None
    rotation_max: Float[Array, " N"] | None = None


class FeasibleJoints(eqx.Module):
    """The feasible joint set of a robot under `JointLimits` (see the module docstring). Joint vectors
    here are q = (beta_1..N, alpha_1..N)."""

    chain_lower: Float[Array, " N"]  # m: beta_i values that a feasible inner completion exists for
    chain_upper: Float[Array, " N"]
    lengths: Float[Array, " N"]
    rotation_lower: Float[Array, " N"]  # rad (-inf: none)
    rotation_upper: Float[Array, " N"]
    rows: Float[Array, "K 2N"]  # the constraints rows @ q <= bounds, every one of them
    bounds: Float[Array, " K"]

    @property
    def num_tubes(self) -> int:
        return self.lengths.shape[0]

    def _interval(self, i: int, outer_beta):
        """Feasible beta_i given the outer tube's beta (None for the outermost): never empty."""
        lower, upper = self.chain_lower[i], self.chain_upper[i]
        if outer_beta is not None:
            lower = jnp.maximum(lower, outer_beta + self.lengths[i - 1] - self.lengths[i])
            upper = jnp.minimum(upper, outer_beta)
        return lower, jnp.maximum(lower, upper)

    def clamp(self, q: Float[Array, " 2N"]) -> Float[Array, " 2N"]:
        """The nearest feasible point tube by tube (outermost first); feasible q is returned as is."""
        n = self.num_tubes
        beta = []
        for i in range(n):
            lower, upper = self._interval(i, beta[-1] if beta else None)
            beta.append(jnp.clip(q[i], lower, upper))
        alpha = jnp.clip(q[n:], self.rotation_lower, self.rotation_upper)
        return jnp.concatenate([jnp.stack(beta), alpha])

    def from_unit_box(self, u: Float[Array, "*B 2N"]) -> Float[Array, "*B 2N"]:
        """Map u in [0, 1]^2N onto the feasible set (translations tube by tube within their
        intervals; rotations within their bounds, or [-pi, pi] where unbounded): seeds of a table."""
        n = self.num_tubes
        beta = []
        for i in range(n):
            lower, upper = self._interval(i, beta[-1] if beta else None)
            beta.append(lower + u[..., i] * (upper - lower))
        low = jnp.where(jnp.isfinite(self.rotation_lower), self.rotation_lower, -jnp.pi)
        high = jnp.where(jnp.isfinite(self.rotation_upper), self.rotation_upper, jnp.pi)
        alpha = low + u[..., n:] * (high - low)
        return jnp.concatenate([jnp.stack(beta, axis=-1), alpha], axis=-1)

    def contains(self, q, tolerance: float = NESTING_TOLERANCE) -> Array:
        """Whether q (..., 2N) satisfies every constraint (to `tolerance`, m or rad)."""
        return jnp.all(q @ self.rows.T <= self.bounds + tolerance, axis=-1)


def _per_tube(value, n: int, name: str, default: float, dtype) -> Array:
    if value is None:
        return jnp.full(n, default, dtype)
    array = jnp.asarray(value, dtype)
    if array.ndim == 0:
        array = jnp.full(n, array, dtype)
    if array.shape != (n,):
        raise ValueError(f"JointLimits.{name}: expected a scalar or shape ({n},) (one per tube), got {array.shape}")
    if is_concrete(array) and bool(jnp.any(jnp.isnan(array))):
        raise ValueError(f"JointLimits.{name}: must not be NaN (use +-inf for no bound)")
    return array


def feasible_joints(robot: Robot, limits: JointLimits | None) -> FeasibleJoints:
    """The feasible set of `robot` under `limits`. Works on traced values; with concrete values it
    raises a ValueError naming the field when the limits exclude every valid joint value."""
    limits = JointLimits() if limits is None else limits
    if not isinstance(limits, JointLimits):
        raise TypeError(f"limits: expected a ctr.JointLimits, got {type(limits).__name__}")
    n = robot.num_tubes
    dtype = jnp.result_type(float)
    lengths = jnp.asarray(robot.lengths, dtype)
    t_min = _per_tube(limits.translation_min, n, "translation_min", -jnp.inf, dtype)
    t_max = _per_tube(limits.translation_max, n, "translation_max", 0.0, dtype)
    r_min = _per_tube(limits.rotation_min, n, "rotation_min", -jnp.inf, dtype)
    r_max = _per_tube(limits.rotation_max, n, "rotation_max", jnp.inf, dtype)
    lower = jnp.maximum(t_min, -lengths * (1 - _END_FRACTION))
    upper = jnp.minimum(t_max, 0.0)
    concrete = is_concrete(lower, upper, r_min, r_max)
    if concrete:
        for i in range(n):
            if float(lower[i]) > float(upper[i]):
                raise ValueError(
                    f"JointLimits.translation_min/translation_max: tube {i} has no valid translation: need "
                    f"{float(lower[i]):.6g} <= beta <= {float(upper[i]):.6g} m (beta <= 0, distal end beyond s = 0)")
            if float(r_min[i]) > float(r_max[i]):
                raise ValueError(f"JointLimits.rotation_min: exceeds rotation_max for tube {i}")
    chain_lower, chain_upper = [lower[-1]], [upper[-1]]
    for i in range(n - 2, -1, -1):  # beta_i must leave room for a feasible beta_{i+1}
        chain_lower.insert(0, jnp.maximum(lower[i], chain_lower[0]))
        chain_upper.insert(0, jnp.minimum(upper[i], chain_upper[0] + lengths[i + 1] - lengths[i]))
        if concrete and float(chain_lower[0]) > float(chain_upper[0]) + NESTING_TOLERANCE:
            raise ValueError("JointLimits.translation_min/translation_max: with the nesting rules (base order "
                             "beta_outer >= beta_inner, every inner tube ending at or beyond its outer one) no "
                             f"translation of tubes {i} and {i + 1} is valid")
    eye = jnp.eye(2 * n, dtype=dtype)
    rows, bounds = [], []
    for i in range(n):
        rows += [eye[i], -eye[i]]
        bounds += [upper[i], -lower[i]]
        if i > 0:
            rows += [eye[i] - eye[i - 1], eye[i - 1] - eye[i]]
            bounds += [jnp.zeros((), dtype), lengths[i] - lengths[i - 1]]
    for i in range(n):
        rows += [eye[n + i], -eye[n + i]]
        bounds += [r_max[i], -r_min[i]]
    return FeasibleJoints(chain_lower=jnp.stack(chain_lower), chain_upper=jnp.stack(chain_upper), lengths=lengths,
                          rotation_lower=r_min, rotation_upper=r_max, rows=jnp.stack(rows),
                          bounds=jnp.stack(bounds))
