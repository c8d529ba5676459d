"""Equilibria by minimising the potential energy (`_potential.py`) over a discretised conformation (no
shooting): `ctr.solve_energy`, and the descent that `ShootingSolver(stability="ensure")` falls back to.

The discretisation (`solve_energy`): the step grid of `ctr_jax._segments` (every tube end, curvature
start and point-force position on an element boundary) with element-wise constant backbone
curvature omega_e and element-wise constant torsion (tube angles piecewise linear, continuous).
The frame and position are rebuilt exactly for that curve by the exponential map (Rodrigues'
formula: each element is a circular arc), and every term of J is integrated exactly over it, so the
discrete energy is the true potential energy of an admissible conformation (a Ritz method): it
bounds the minimum from above, and tip positions converge at second order in the element size.
"""
from __future__ import annotations

from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import optimistix as optx
from jaxtyping import Array, Bool, Float

from .._equilibrium import Equilibrium
from .._joints import Joints
from .._loads import Loads
from .._robot import Robot
from .._rotation import rotation_z
from .._segments import (
    StepGrid,
    distal_ends,
    num_breakpoints,
    step_grid,
)
from ._potential import (
    MAX_ELEMENT_ANGLE,
    arc_functions,
    behind_base_bending_energy,
    bishop_moment,
    check_loads,
    curvature_from_moment,
    interpolate,
    interval_data,
    rotate_xy,
)

# -------------------------------------------------------------------------------------------------
# the discretised energy


class _Discretisation(eqx.Module):
    """Everything the discrete energy needs for one configuration (a PyTree of arrays).

    Unknowns (dimensionless, one flat vector): `a` (M, 2), `b` (M, N), `c` (N,) with
    omega_e = a_e / sqrt(h_e L), u_ie = b_ie / sqrt(h_e L), theta_i(0) = alpha_i + c_i sqrt(|beta_i| / L)
    (L: tip arc length). Elastic and transmission energies are then sum EI/(2L) |a|^2 + ...,
    independent of the element sizes, so the Hessian stays well conditioned under refinement. The
    torsion unknowns of elements beyond a tube's end, and c_i of a tube with beta_i = 0, do not
    change the conformation; they carry a decoupled GJ_i/(2L) b^2 (resp. c^2) so that the Hessian
    stays non-singular, and vanish at every stationary point.
    """

    grid: StepGrid
    robot: Robot
    joints: Joints
    loads: Loads
    length: Float[Array, ""]
    energy_scale: Float[Array, ""]
    constant_energy: Float[Array, ""]

    @property
    def num_elements(self) -> int:
        return self.grid.start.shape[0]

    @property
    def num_tubes(self) -> int:
        return self.robot.num_tubes


class _Conformation(eqx.Module):
    """The discrete conformation: element values (M, ...) and node values (M + 1, ...)."""

    curvature: Float[Array, "M 2"]
    torsion: Float[Array, "M N"]
    base_offset: Float[Array, " N"]
    nodes: Float[Array, " M+1"]
    tube_angles: Float[Array, "M+1 N"]
    rotations: Float[Array, "M+1 3 3"]
    positions: Float[Array, "M+1 3"]
    position_integrals: Float[Array, "M 3"]


def _discretisation(robot: Robot, joints: Joints, loads: Loads, num_nodes: int) -> _Discretisation:
    grid = step_grid(robot, joints, loads, num_nodes - 1)
    length = distal_ends(robot, joints)[-1]
    return _Discretisation(grid=grid, robot=robot, joints=joints, loads=loads, length=length,
                           energy_scale=jnp.sum(robot.bending_stiffness) / length,
                           constant_energy=behind_base_bending_energy(robot, joints))


def _split(y, problem: _Discretisation):
    m, n = problem.num_elements, problem.num_tubes
    return y[: 2 * m].reshape(m, 2), y[2 * m: (2 + n) * m].reshape(m, n), y[(2 + n) * m:]


def _conformation(y, problem: _Discretisation) -> _Conformation:
    """Rebuild the tube angles, the Bishop frame and the backbone from the unknowns `y`."""
    grid = problem.grid
    a, b, c = _split(y, problem)
    root = jnp.sqrt(grid.size * problem.length)
    curvature = a / root[:, None]
    torsion = b / root[:, None]
    base_angles = problem.joints.rotation + c * jnp.sqrt(-problem.joints.translation / problem.length)
    increments = grid.present * grid.size[:, None] * torsion
    tube_angles = jnp.concatenate([base_angles[None], base_angles + jnp.cumsum(increments, axis=0)])

    phi = grid.size[:, None] * curvature  # rotation vector of each element, (phi_x, phi_y, 0)
    px, py = phi[:, 0], phi[:, 1]
    a2 = px**2 + py**2
    sinc, f1, f2 = arc_functions(a2)
    zero = jnp.zeros_like(px)
    hat = jnp.stack([jnp.stack([zero, zero, py], -1), jnp.stack([zero, zero, -px], -1),
                     jnp.stack([-py, px, zero], -1)], -2)
    exp = jnp.eye(3, dtype=phi.dtype) + sinc[:, None, None] * hat + f1[:, None, None] * (hat @ hat)
    # int_0^h exp(t omega^) e3 dt and int_0^h int_0^t exp(tau omega^) e3 dtau dt for a circular arc
    chord = grid.size[:, None] * jnp.stack([f1 * py, -f1 * px, sinc], -1)
    moment_arm = grid.size[:, None] ** 2 * jnp.stack([f2 * py, -f2 * px, f1], -1)

    def advance(rotation, step):
        return rotation @ step, rotation

    last, rotations = jax.lax.scan(advance, jnp.eye(3, dtype=phi.dtype), exp)
    rotations = jnp.concatenate([rotations, last[None]])
    steps = jnp.einsum("mij,mj->mi", rotations[:-1], chord)
    positions = jnp.concatenate([jnp.zeros((1, 3), phi.dtype), jnp.cumsum(steps, axis=0)])
    integrals = (grid.size[:, None] * positions[:-1]
                 + jnp.einsum("mij,mj->mi", rotations[:-1], moment_arm))
    nodes = jnp.concatenate([grid.start, (grid.start[-1] + grid.size[-1])[None]])
    return _Conformation(curvature=curvature, torsion=torsion, base_offset=c, nodes=nodes,
                         tube_angles=tube_angles, rotations=rotations, positions=positions,
                         position_integrals=integrals)


def _discrete_energy(y, problem: _Discretisation) -> Float[Array, ""]:
    """The exact potential energy (J) of the conformation `_conformation(y)`, plus the decoupled
    terms of the inert unknowns (zero at stationary points)."""
    grid, robot, loads = problem.grid, problem.robot, problem.loads
    shape = _conformation(y, problem)
    theta = shape.tube_angles
    middle = 0.5 * (theta[1:] + theta[:-1])
    change = theta[1:] - theta[:-1]
    # average of Rz(theta) over an element where theta is linear: Rz(middle) sin(d/2)/(d/2)
    average, _, _ = arc_functions(0.25 * change**2)
    bishop = rotate_xy(middle, grid.precurvature) * average[..., None]  # (M, N, 2)
    omega = shape.curvature[:, None, :]
    bending = (jnp.sum(omega**2, axis=-1) + jnp.sum(grid.precurvature**2, axis=-1)
               - 2.0 * jnp.sum(omega * bishop, axis=-1))
    elastic = jnp.sum(grid.size[:, None] * grid.present * 0.5 * robot.bending_stiffness * bending)
    # torsion of every tube element (present or not; absent ones are the inert terms)
    elastic = elastic + jnp.sum(grid.size[:, None] * 0.5 * robot.torsional_stiffness * shape.torsion**2)
    transmission = jnp.sum(0.5 * robot.torsional_stiffness * shape.base_offset**2) / problem.length
    point_positions = interpolate(loads.point_force_positions, shape.nodes, shape.positions)
    work = (jnp.dot(loads.tip_force, shape.positions[-1]) + jnp.sum(loads.point_forces * point_positions)
            + jnp.sum(grid.force_rate * shape.position_integrals))
    return elastic + transmission + problem.constant_energy - work


def _resolved(y, problem: _Discretisation) -> Bool[Array, ""]:
    """Every element bends by at most 1.5 rad and turns each tube by at most 3 rad (the range of
    `arc_functions`; any grid that resolves the solution is far inside it)."""
    a, b, _ = _split(y, problem)
    ratio = jnp.sqrt(problem.grid.size / problem.length)
    return ((jnp.max(ratio * jnp.linalg.norm(a, axis=1)) <= MAX_ELEMENT_ANGLE)
            & (jnp.max(ratio[:, None] * jnp.abs(b)) <= 2 * MAX_ELEMENT_ANGLE))


def _scaled_energy(y, problem: _Discretisation):
    return _discrete_energy(y, problem) / problem.energy_scale


# -------------------------------------------------------------------------------------------------
# initial guesses and projections of sampled conformations onto the grid


def _rigid_guess(problem: _Discretisation):
    """Torsionally rigid, unloaded estimate: theta_i = alpha_i, omega = EI-weighted precurvature."""
    grid, robot = problem.grid, problem.robot
    stiffness = robot.bending_stiffness * grid.present  # (M, N)
    preferred = jnp.sum(stiffness[..., None] * rotate_xy(problem.joints.rotation, grid.precurvature), axis=1)
    curvature = preferred / jnp.sum(stiffness, axis=1)[:, None]
    root = jnp.sqrt(grid.size * problem.length)
    dtype = curvature.dtype
    return jnp.concatenate([(curvature * root[:, None]).ravel(),
                            jnp.zeros(problem.num_elements * problem.num_tubes, dtype),
                            jnp.zeros(problem.num_tubes, dtype)])


def _project(eq: Equilibrium, problem: _Discretisation):
    """Unknowns of the discrete conformation closest to the sampled conformation `eq`.

    omega_e: `eq`'s curvature at the element's midpoint (linear interpolation inside the sample
    interval, with the distal-side curvature at breakpoints); theta_i at the nodes: cubic Hermite
    interpolation of the samples (theta_i' = u_iz), so u_ie is the mean torsion over the element.
    """
    grid, robot = problem.grid, problem.robot
    s = eq.arc_length
    data = interval_data(robot, problem.joints, problem.loads, s)
    closes = jnp.concatenate([jnp.zeros(1, jnp.int32), jnp.arange(s.shape[0] - 1, dtype=jnp.int32)])
    moment = jax.vmap(lambda w, t, p, k: bishop_moment(robot, w, t, p, k))(
        eq.bending_curvature, eq.tube_angles, data.present[closes], data.precurvature[closes])
    omega_left = jax.vmap(lambda m, t, p, k: curvature_from_moment(robot, m, t, p, k))(
        moment[:-1], eq.tube_angles[:-1], data.present, data.precurvature)

    def locate(points):
        index = jnp.clip(jnp.searchsorted(s, points, side="right", method="compare_all") - 1, 0, s.shape[0] - 2)
        return index, (points - s[index]) / data.size[index]

    middle = grid.start + 0.5 * grid.size
    index, t = locate(middle)
    omega = (1 - t)[:, None] * omega_left[index] + t[:, None] * eq.bending_curvature[index + 1]

    nodes = jnp.concatenate([grid.start, (grid.start[-1] + grid.size[-1])[None]])
    index, t = locate(nodes)
    h = data.size[index][:, None]
    t = t[:, None]
    theta0, theta1 = eq.tube_angles[index], eq.tube_angles[index + 1]
    # the torsion at a sample closing an interval is the interval's own (zero past a tube's end)
    slope0 = jnp.where(data.present[index] > 0, eq.tube_torsion[index], 0.0)
    slope1 = eq.tube_torsion[index + 1] * data.present[index]
    theta = ((2 * t**3 - 3 * t**2 + 1) * theta0 + (t**3 - 2 * t**2 + t) * h * slope0
             + (-2 * t**3 + 3 * t**2) * theta1 + (t**3 - t**2) * h * slope1)
    torsion = grid.present * (theta[1:] - theta[:-1]) / grid.size[:, None]

    beta = problem.joints.translation
    offset = jnp.where(beta < 0, (theta[0] - problem.joints.rotation)
                       / jnp.sqrt(jnp.where(beta < 0, -beta, 1.0) / problem.length), 0.0)
    root = jnp.sqrt(grid.size * problem.length)[:, None]
    return jnp.concatenate([(omega * root).ravel(), (torsion * root).ravel(), offset])


# -------------------------------------------------------------------------------------------------
# the solve


class EnergySolution(eqx.Module):
    """The result of `solve_energy`.

    **Fields:**
    - `equilibrium`: an `Equilibrium` sampled at the grid's nodes (see `solve_energy`).
    - `energy`: J (joules), the discrete energy at the solution (the exact potential energy of the
      discrete conformation).
    - `min_hessian_eigenvalue`: smallest eigenvalue (joules) of the Hessian of the discrete energy
      with respect to the dimensionless unknowns (see `solve_energy`); negative: a saddle
      (unstable equilibrium).
    - `stable`: all Hessian eigenvalues positive (a strict local minimum).
    - `gradient_norm`: 2-norm of the energy gradient (joules) at the solution, same unknowns.
    - `converged`: the minimisation reached its tolerance with every element resolved (bending
      angle below 1.5 rad).
    """

    equilibrium: Equilibrium
    energy: Float[Array, ""]
    min_hessian_eigenvalue: Float[Array, ""]
    stable: Bool[Array, ""]
    gradient_norm: Float[Array, ""]
    converged: Bool[Array, ""]


def solve_energy(
    robot: Robot,
    joints: Joints,
    loads: Loads | None = None,
    *,
    num_nodes: int = 65,
    guess: Equilibrium | EnergySolution | None = None,
    rtol: float = 1e-10,
    atol: float = 1e-10,
    max_steps: int = 100,
) -> EnergySolution:
    """Equilibrium of `robot` at `joints` under `loads` by minimising the discretised potential energy.

    **Arguments:**
    - `robot`, `joints`, `loads` as for `ctr.solve`; `loads` must have zero `tip_moment` and
      `distributed_moment` (no work potential; `ValueError` otherwise).
    - `num_nodes`: grid nodes over [0, tip], s = 0 and the tip included (static). The M =
      num_nodes - 1 elements are spread over the segments between breakpoints as the steps of
      `ctr.solve` are (every breakpoint on a node). Tip error falls as M^-2.
    - `guess`: an `Equilibrium` (e.g. from `ctr.solve`, or a perturbed one) or an `EnergySolution`,
      projected onto the grid; None: the torsionally rigid, unloaded conformation (tubes at their
      base angles).
    - `rtol`, `atol`: the solve stops when the Newton step is below `atol + rtol |y|` (max norms of
      the dimensionless unknowns below). `max_steps`: Newton iterations allowed.

    **Method:** `optx.minimise` with `SaddleFreeNewton`, an optimistix minimiser: Newton steps on
    the exact Hessian (forward-over-reverse autodiff) with its negative eigenvalues flipped, and a
    backtracking line search. It descends from the guess to a local minimum, turning away from
    saddles, and converges quadratically. A guess on a saddle's stable manifold (e.g. an exactly
    symmetric one, such as the straight shape of two identical tubes at 180 deg) converges to the
    saddle itself: there, a negative Hessian eigenvalue restarts the descent from the saddle moved
    along its eigenvector, with both signs, and the lower of the two minima is returned. The unknowns are dimensionless:
    omega_e sqrt(h_e L), u_ie sqrt(h_e L) and the base twist (theta_i(0) - alpha_i) sqrt(L / |beta_i|)
    (h_e: element size, L: tip arc length); a perturbation of norm 1 is then a curvature or torsion
    change of RMS 1/L over the robot, and Hessian eigenvalues are in joules and independent of the
    grid as it is refined. Each element must bend by less than 1.5 rad (else `converged` is False).
    Cost: the Hessian has (2 + N) M + N rows, formed and eigen-decomposed every step, so this is a
    reference and analysis tool, not the fast path.

    **Returns:** an `EnergySolution`. Its `equilibrium` has the fields of `ctr.solve`'s, sampled at
    the nodes: `positions`, `rotations` (Bishop frame, exact for the discrete curve), `tube_angles`;
    `bending_curvature` and `tube_torsion` reconstructed at the nodes to second order from the
    element-wise constant values (proximal side at breakpoints); `internal_moment` from the
    constitutive law; `internal_force` from the loads (statically determinate); `shooting_unknowns`
    the base moments (a warm start for `ctr.solve`); `boundary_residual` the tip bending moment and
    the torsional moments at the tube ends (zero in the limit); `num_newton_steps` the Newton
    iterations; `result` the optimistix result code.
    """
    if loads is None:
        loads = Loads()
    if not isinstance(num_nodes, int) or num_nodes < 3:
        raise ValueError(f"solve_energy.num_nodes: expected an int >= 3, got {num_nodes!r}")
    num_segments = num_breakpoints(robot, loads) - 1
    if num_nodes - 1 < num_segments:
        raise ValueError(f"solve_energy.num_nodes: need at least {num_segments + 1} nodes (one element "
                         f"per segment) for this robot and load, got {num_nodes}")
    joints = check_loads(robot, joints, loads, "solve_energy")
    if isinstance(guess, EnergySolution):
        guess = guess.equilibrium
    if guess is not None and not isinstance(guess, Equilibrium):
        raise TypeError(f"guess: expected an Equilibrium or EnergySolution, got {type(guess).__name__}")
    if guess is not None and (guess.arc_length.ndim != 1 or guess.arc_length.shape[0] < 2):
        raise ValueError("guess: expected an Equilibrium with backbone samples (samples='backbone') and no "
                         "batch dimensions")
    if guess is None:  # the rigid guess is built inside the solve (one compilation for both cases)
        num_unknowns = (2 + robot.num_tubes) * (num_nodes - 1) + robot.num_tubes
        y0, rigid = jnp.zeros(num_unknowns, joints.rotation.dtype), jnp.array(True)
    else:
        y0, rigid = _projected_unknowns(robot, joints, loads, num_nodes, guess), jnp.array(False)
    return _solve_energy(robot, joints, loads, num_nodes, y0, rigid, rtol, atol, max_steps)


@eqx.filter_jit
def _projected_unknowns(robot, joints, loads, num_nodes, guess):
    return project_onto_grid(robot, joints, loads, num_nodes, guess)


def project_onto_grid(robot, joints, loads, num_nodes, eq: Equilibrium):
    """Dimensionless unknowns of the `num_nodes` grid closest to the backbone-sampled `eq` (traced)."""
    return _project(eq, _discretisation(robot, joints, loads, num_nodes))


@eqx.filter_jit
def _solve_energy(robot, joints, loads, num_nodes, y0, rigid, rtol, atol, max_steps) -> EnergySolution:
    return minimise_energy(robot, joints, loads, num_nodes, y0, rigid, rtol=rtol, atol=atol, max_steps=max_steps)


# perturbation (norm of the dimensionless unknowns) along the negative-curvature direction at a saddle
_SADDLE_ESCAPE_STEP = 0.5


class _Minimum(eqx.Module):
    y: Array
    energy: Array  # scaled
    gradient: Array
    min_eigenvalue: Array  # scaled
    min_eigenvector: Array
    result: optx.RESULTS
    num_steps: Array


def _minimise(problem: _Discretisation, y0, rtol, atol, max_steps) -> _Minimum:
    solution = optx.minimise(_scaled_energy, SaddleFreeNewton(rtol=rtol, atol=atol), y0, args=problem,
                             max_steps=max_steps, throw=False)
    y, state = solution.value, solution.state
    # the solver stops without stepping, so the state's values belong to the returned unknowns
    result = optx.RESULTS.where(_resolved(y, problem), solution.result, optx.RESULTS.nonlinear_divergence)
    return _Minimum(y=y, energy=state.value, gradient=state.gradient, min_eigenvalue=state.min_eigenvalue,
                    min_eigenvector=state.min_eigenvector, result=result, num_steps=solution.stats["num_steps"])


def _escape_saddle(problem: _Discretisation, first: _Minimum, rtol, atol, max_steps) -> _Minimum:
    """At a stationary point with a negative Hessian eigenvalue, restart the descent from the point
    moved along that eigenvector, both signs, and keep the lower of the minima found (if lower than
    the saddle); elsewhere, `first` unchanged.

    Written as a loop of at most one pass, so that under `jax.vmap` it runs only when some element
    of the batch stopped at a saddle (a `lax.cond` would run both branches for every element)."""
    def at_saddle(minimum):
        return (minimum.result == optx.RESULTS.successful) & (minimum.min_eigenvalue < 0)

    def escape(carry):
        minimum, _ = carry
        starts = minimum.y[None, :] + _SADDLE_ESCAPE_STEP * jnp.stack([1.0, -1.0])[:, None] * minimum.min_eigenvector
        tries = jax.vmap(lambda y0: _minimise(problem, y0, rtol, atol, max_steps))(starts)
        usable = (tries.result == optx.RESULTS.successful) & jnp.isfinite(tries.energy)
        energies = jnp.where(usable, tries.energy, jnp.inf)
        best = jnp.argmin(energies)
        chosen = jax.tree_util.tree_map(lambda x: x[best], tries)
        chosen = eqx.tree_at(lambda m: m.num_steps, chosen, minimum.num_steps + jnp.sum(tries.num_steps))
        better = usable[best] & (energies[best] < minimum.energy)
        kept = jax.tree_util.tree_map(lambda new, old: jnp.where(better, new, old), chosen, minimum)
        return kept, jnp.array(True)

    def keep_going(carry):
        minimum, tried = carry
        return at_saddle(minimum) & jnp.logical_not(tried)

    return jax.lax.while_loop(keep_going, escape, (first, jnp.array(False)))[0]


def minimise_energy(robot, joints, loads, num_nodes, y0, rigid, *, rtol, atol, max_steps,
                    escape_saddles=True) -> EnergySolution:
    """The traced core of `solve_energy` (no input checks): descend from `y0` (dimensionless
    unknowns; `rigid` (traced bool) replaces it by the torsionally rigid guess) to a local minimum.
    `escape_saddles` (static): restart from a saddle along its negative-curvature direction (see
    `solve_energy`); without it (cheaper to compile) the start is moved off any exact symmetry by a
    fixed perturbation of size 1e-3, which the negative curvature of a saddle amplifies."""
    problem = _discretisation(robot, joints, loads, num_nodes)
    y0 = jax.lax.stop_gradient(jnp.where(rigid, _rigid_guess(problem), y0))
    if escape_saddles:
        minimum = _escape_saddle(problem, _minimise(problem, y0, rtol, atol, max_steps), rtol, atol, max_steps)
    else:
        pattern = jnp.sin(1.0 + jnp.arange(y0.shape[0], dtype=y0.dtype) * 2.399963229728653)  # golden angle
        minimum = _minimise(problem, y0 + 1e-3 * pattern, rtol, atol, max_steps)
    scale = problem.energy_scale
    energy = minimum.energy * scale
    gradient_norm = jnp.linalg.norm(minimum.gradient) * scale
    min_eigenvalue = minimum.min_eigenvalue * scale
    converged = (minimum.result == optx.RESULTS.successful) & jnp.isfinite(energy)
    stable = converged & (min_eigenvalue > 0)
    equilibrium = _equilibrium(minimum.y, problem, converged, minimum.result, minimum.num_steps, stable)
    return EnergySolution(equilibrium=equilibrium, energy=energy, min_hessian_eigenvalue=min_eigenvalue,
                          stable=stable, gradient_norm=gradient_norm, converged=converged)


class SaddleFreeNewtonState(eqx.Module):
    value: Float[Array, ""]
    gradient: Float[Array, " n"]
    min_eigenvalue: Float[Array, ""]
    min_eigenvector: Float[Array, " n"]
    terminate: Bool[Array, ""]
    result: optx.RESULTS


class SaddleFreeNewton(optx.AbstractMinimiser):
    """Newton's method for minimisation with the exact Hessian made positive definite.

    Each step eigen-decomposes the Hessian H = V diag(lambda) V^T (forward-over-reverse autodiff)
    and moves along d = -V diag(1 / max(|lambda|, floor)) V^T g with a backtracking (Armijo) line
    search: a descent direction everywhere, which turns away from saddles along their negative
    curvature directions (Dauphin et al. 2014), and exactly Newton's step near a minimum, so
    convergence there is quadratic. It stops, without stepping, once |d| < atol + rtol |y|
    (max norms); the state then holds the value, gradient and smallest Hessian eigenvalue at the
    returned point. One Hessian evaluation per step serves both the step and the stability verdict
    (BFGS followed by a Newton polish compiles longer and needs more steps).
    """

    rtol: float
    atol: float
    norm: Callable = optx.max_norm
    max_halvings: int = eqx.field(static=True, default=40)

    def init(self, fn, y, args, options, f_struct, aux_struct, tags):
        zero = jnp.zeros(f_struct.shape, f_struct.dtype)
        return SaddleFreeNewtonState(value=zero, gradient=jnp.zeros_like(y), min_eigenvalue=zero,
                                     min_eigenvector=jnp.zeros_like(y),
                            terminate=jnp.array(False), result=optx.RESULTS.successful)

    def step(self, fn, y, args, options, state, tags):
        def gradient_with_aux(z):
            (value, aux), gradient = jax.value_and_grad(lambda w: fn(w, args), has_aux=True)(z)
            return gradient, (value, gradient, aux)

        hessian, (value, gradient, aux) = jax.jacfwd(gradient_with_aux, has_aux=True)(y)
        eigenvalues, vectors = jnp.linalg.eigh(hessian)
        size = jnp.abs(eigenvalues)
        curvature = jnp.maximum(size, 1e-10 * jnp.max(size))
        direction = -vectors @ ((vectors.T @ gradient) / curvature)
        done = self.norm(direction) < self.atol + self.rtol * self.norm(y)
        slope = jnp.dot(gradient, direction)
        # below this predicted decrease, energy differences are rounding: take the full step
        negligible = -slope < 1e2 * jnp.finfo(value.dtype).eps * jnp.abs(value)

        def halve(carry):
            step_size, _, count = carry
            return 0.5 * step_size, fn(y + 0.5 * step_size * direction, args)[0], count + 1

        def keep_looking(carry):
            step_size, trial, count = carry
            sufficient = (count > 0) & ((trial <= value + 1e-4 * step_size * slope) | negligible)
            return jnp.logical_not(sufficient) & (count <= self.max_halvings)

        # the first pass tries the full step; one call site of `fn` keeps compilation short
        step_size, _, count = jax.lax.while_loop(keep_looking, halve,
                                                 (jnp.array(2.0, value.dtype), value, jnp.array(0)))
        failed = (count > self.max_halvings) & jnp.logical_not(done)
        new_y = jnp.where(done, y, y + step_size * direction)
        result = optx.RESULTS.where(failed | jnp.logical_not(jnp.all(jnp.isfinite(new_y))),
                                    optx.RESULTS.nonlinear_divergence, optx.RESULTS.successful)
        state = SaddleFreeNewtonState(value=value, gradient=gradient, min_eigenvalue=eigenvalues[0],
                                      min_eigenvector=vectors[:, 0],
                             terminate=done | (result != optx.RESULTS.successful), result=result)
        return new_y, state, aux

    def terminate(self, fn, y, args, options, state, tags):
        return state.terminate, state.result

    def postprocess(self, fn, y, aux, args, options, state, tags, result):
        return y, aux, {}


def _node_values(values, size, joined):
    """Second-order node values of element-wise constant `values` (M, ...) taken at midpoints.

    `joined` (M - 1, ...) says whether elements e and e + 1 belong to one smooth piece: then a node
    between them interpolates linearly between the two midpoints; at the ends of a piece the value
    is extrapolated from its last two elements (or is the element's own with only one).
    Returns (M + 1, ...): node k >= 1 takes the value on its proximal side, node 0 its distal one.
    """
    extra = (1,) * (values.ndim - 1)
    h = size.reshape((-1,) + extra)
    joined = jnp.broadcast_to(joined.reshape(joined.shape + (1,) * (values.ndim - joined.ndim)),
                              (values.shape[0] - 1,) + values.shape[1:])
    pad = jnp.zeros((1,) + values.shape[1:], bool)
    joined_left = jnp.concatenate([pad, joined])  # element e joined to e - 1, (M, ...)
    # proximal-side value at the distal node of element e, extrapolated inside its piece
    previous = jnp.concatenate([values[:1], values[:-1]])
    h_previous = jnp.concatenate([h[:1], h[:-1]])
    slope = (values - previous) / (0.5 * (h + h_previous))
    distal = jnp.where(joined_left, values + 0.5 * h * slope, values)
    following = jnp.concatenate([values[1:], values[-1:]])
    h_following = jnp.concatenate([h[1:], h[-1:]])
    interpolated = (h_following * values + h * following) / (h + h_following)
    joined_right = jnp.concatenate([joined, pad])  # element e joined to e + 1
    at_distal_node = jnp.where(joined_right, interpolated, distal)
    first_slope = (following[0] - values[0]) / (0.5 * (h[0] + h_following[0]))
    first = jnp.where(joined[0], values[0] - 0.5 * h[0] * first_slope, values[0])
    return jnp.concatenate([first[None], at_distal_node])


def _equilibrium(y, problem: _Discretisation, converged, result, num_steps, stable) -> Equilibrium:
    """The `Equilibrium` of the discrete conformation (fields as described in `solve_energy`;
    `stable` from the energy Hessian, `margin` NaN: no conjugate-point test here)."""
    grid, robot, joints = problem.grid, problem.robot, problem.joints
    shape = _conformation(y, problem)
    m = problem.num_elements
    closes = jnp.concatenate([jnp.zeros(1, jnp.int32), jnp.arange(m, dtype=jnp.int32)])
    present = grid.present[closes]  # (M + 1, N)
    same_segment = jnp.logical_not(grid.first_in_segment[1:])
    curvature = _node_values(shape.curvature, grid.size, same_segment)
    both_present = (grid.present[1:] > 0) & (grid.present[:-1] > 0)
    torsion = present * _node_values(shape.torsion, grid.size, both_present)

    gj = robot.torsional_stiffness
    bending = jax.vmap(lambda w, t, p, k: bishop_moment(robot, w, t, p, k))(
        curvature, shape.tube_angles, present, grid.precurvature[closes])
    moment_bishop = jnp.concatenate([bending, jnp.sum(gj * torsion, axis=1)[:, None]], axis=1)
    moment = jnp.einsum("pij,pj->pi", shape.rotations, moment_bishop)
    force = grid.internal_force(shape.nodes, closes)
    # each tube's torsional moment at its distal end (the node closing its last element)
    end_node = jnp.sum(grid.present, axis=0).astype(jnp.int32)
    end_moment = gj * torsion[end_node, jnp.arange(problem.num_tubes)]
    residual = jnp.concatenate([bending[-1], end_moment])
    tip_rotation = shape.rotations[-1] @ rotation_z(shape.tube_angles[-1, -1])
    return Equilibrium(
        arc_length=shape.nodes,
        positions=shape.positions,
        rotations=shape.rotations,
        tube_angles=shape.tube_angles,
        bending_curvature=curvature,
        tube_torsion=torsion,
        tube_present=present > 0,
        internal_moment=moment,
        internal_force=force,
        base_force=force[0],
        base_moment=moment[0],
        tip_position=shape.positions[-1],
        tip_rotation=tip_rotation,
        tube_twist=shape.tube_angles[-1] - joints.rotation,
        shooting_unknowns=jnp.concatenate([bending[0], gj * torsion[0]]),
        boundary_residual=residual,
        converged=converged,
        result=result,
        num_newton_steps=jnp.asarray(num_steps),
        stable=stable,
        margin=jnp.full((), jnp.nan, shape.positions.dtype),
        stabilised=jnp.zeros((), bool),
    )

