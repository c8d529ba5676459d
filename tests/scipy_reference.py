"""Plain NumPy/SciPy reference solver for loaded concentric-tube-robot equilibria.

This module is deliberately independent of the JAX implementation in ``ctr_jax``: it imports
only NumPy and SciPy and uses a different formulation (Rucker's, with the innermost tube's
material frame as the reference frame, integrated with ``scipy.integrate.solve_ivp`` and
shot with ``scipy.optimize.root``). It serves as a high-accuracy cross-check in the tests
and as the baseline "a Python user would otherwise write" in the benchmarks.

Model
-----
Geometrically exact Kirchhoff-rod model of frictionless concentric tubes (Rucker, Jones &
Webster, IEEE T-RO 2010). All quantities are SI: metres, radians, newtons, N m, N m^2.

Tubes and joints
    ``N >= 1`` tubes, index 0 = outermost, ``N - 1`` = innermost. Tube ``i`` has length
    ``L_i``, bending stiffness ``EI_i``, torsional stiffness ``GJ_i`` and a piecewise-constant
    precurvature ``u*_i = (kx, ky, 0)`` (1/m) in its own material frame. The translation
    joint value ``beta_i <= 0`` is the arc length of tube ``i``'s proximal end, so the tube
    occupies ``s in [beta_i, d_i]`` with distal end ``d_i = beta_i + L_i > 0``. Nesting
    requires ``beta_0 >= beta_1 >= ...`` and ``d_0 <= d_1 <= ... <= d_{N-1} = s_tip``. Only
    ``s in [0, s_tip]`` is simulated; behind ``s = 0`` the tubes are held straight inside the
    actuation unit. Precurvature section ``j`` of tube ``i`` applies on
    ``beta_i + start_ij <= s < beta_i + start_i(j+1)``.

Frames
    The world frame has its origin at ``s = 0`` and ``z`` along the base tangent. ``R_i(s)``
    is the material frame of tube ``i`` (columns in world coordinates), ``p' = R_i e3`` and
    ``R_i' = R_i hat(u_i)``. At the proximal end ``R_i(beta_i) = Rz(alpha_i)``; the straight
    transmission part ``[beta_i, 0]`` twists at the constant rate ``u_iz(0)``, so the
    material angle at ``s = 0`` is ``phi_i(0) = alpha_i - beta_i u_iz(0)``.

Bending and torsion
    All tubes share the centerline, so ``R_i = R Rz(theta_i)`` with ``R`` the frame of the
    innermost tube (the reference, present on all of ``[0, s_tip]``) and ``theta_i`` the
    relative material angle. With ``M = R^T m`` the total internal moment in the reference
    frame, the shared x-y curvature of the reference frame follows from
    ``sum_i EI_i (u_xy - Rz(theta_i) u*_i,xy) = M_xy`` over the tubes present at ``s``.
    Each tube's torsional moment ``m_iz = GJ_i u_iz`` obeys (frictionless, no torque
    transfer)::

        m_iz' = EI_i (u_ix u*_iy - u_iy u*_ix) - [i is the outermost tube present] (l . t)

    i.e. the axial part of the distributed moment is carried by the outermost tube.

Equilibrium of the cross-section
    ``m' = -p' x n - l`` and ``n' = -f(s)``, with
    ``f(s) = distributed_force + sum_{tubes present at s} tube_distributed_force[i]`` (N/m)
    and ``l = distributed_moment`` (N m / m), both uniform in the world frame on
    ``[0, s_tip]``. A point force ``F_k`` at ``s_k`` makes ``n`` jump:
    ``n(s_k-) = n(s_k+) + F_k`` (a force at exactly ``s_k = 0`` goes straight into the base
    and does not deform the robot). At the tip ``n = tip_force`` and ``m = tip_moment``,
    so ``n(0)`` is known in closed form.

Boundary conditions and shooting
    Unknowns at ``s = 0`` (``SolveResult.base_unknowns``, all in N m): the world x and y
    components of ``m(0)`` and the torsional moments ``m_iz(0) = GJ_i u_iz(0)``. Since the
    base tangent is ``z``, ``m_z(0) = sum_i m_iz(0)``. Residuals (all in N m): the two
    components of ``R^T (m - tip_moment)`` normal to the tangent at the tip, ``m_iz(d_i)``
    for ``i < N - 1`` and ``m_{N-1,z}(s_tip) - tip_moment . t(s_tip)``.

Numerics
    State ``y = [p (3), R (9, row-major), m (3), n (3), phi (N), u_z (N)]`` where
    ``phi_i`` is the absolute material angle of tube ``i`` (so ``theta_i = phi_i - phi_{N-1}``
    and ``phi_i' = u_iz``). ``[0, s_tip]`` is split at every tube end, precurvature section
    start and point-force position so that the right-hand side is smooth on every segment;
    each segment is integrated with ``solve_ivp(method="DOP853")``. Tubes that have ended are
    frozen. ``R`` is not re-orthonormalised; ``SolveResult.orthonormality_error`` reports the
    drift ``max |R^T R - I|`` at the tip. The twist reported for tube ``i`` is
    ``phi_i(d_i) - alpha_i``, i.e. the integral of ``u_iz`` over the whole tube including
    the transmission part (positive = the material frame turns counter-clockwise about the
    tangent going from base to tip).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.integrate import solve_ivp
from scipy.optimize import root

__all__ = ["TubeSpec", "SolveResult", "JacobiFields", "solve_equilibrium"]


@dataclass(frozen=True)
class TubeSpec:
    """One tube.

    Attributes:
        length: tube length ``L`` in m.
        bending_stiffness: ``EI`` in N m^2.
        torsional_stiffness: ``GJ`` in N m^2.
        section_starts: local arc length (m, from the proximal end) where each
            piecewise-constant precurvature section begins; ascending, first is 0.
        section_curvatures: ``(kx, ky)`` in 1/m, material frame, one per section.
    """

    length: float
    bending_stiffness: float
    torsional_stiffness: float
    section_starts: tuple[float, ...] = (0.0,)
    section_curvatures: tuple[tuple[float, float], ...] = ((0.0, 0.0),)


@dataclass
class SolveResult:
    """Converged equilibrium (SI units).

    Attributes:
        tip_position: (3,) tip position in m, world frame.
        tip_rotation: (3, 3) material frame of the innermost tube at the tip, columns in world.
        twist: (N,) rad, material angle of tube i at its distal end minus alpha_i.
        base_unknowns: (N + 2,) N m, ``[m_x(0), m_y(0), m_0z(0), ..., m_{N-1,z}(0)]``;
            can be passed back as ``guess``.
        residual: (N + 2,) N m, boundary residuals at the solution (bending x, y at the tip
            in the tip material frame, then the N torsional boundary conditions).
        success: True if the boundary-value problem converged.
        message: message of ``scipy.optimize.root``.
        nfev: number of shooting evaluations (each one a full integration).
        orthonormality_error: max |R^T R - I| of the integrated tip frame.
        arc_length: (M,) m, dense samples of s on [0, s_tip].
        positions: (M, 3) m, backbone positions at ``arc_length``.
        jacobi: the Jacobi fields at the requested samples (``jacobi_samples``), or None.
    """

    tip_position: np.ndarray
    tip_rotation: np.ndarray
    twist: np.ndarray
    base_unknowns: np.ndarray
    residual: np.ndarray
    success: bool
    message: str
    nfev: int
    orthonormality_error: float
    arc_length: np.ndarray
    positions: np.ndarray
    jacobi: JacobiFields | None = None


@dataclass
class JacobiFields:
    """Central finite differences of the shooting map with respect to the scaled base unknowns
    ``x / moment_scale`` (``moment_scale = sum(EI) / s_tip``) at the solution, sampled along the robot.

    The Bishop (twist-free) frame is ``B = R Rz(-phi_{N-1})`` (it starts as the world frame), so the
    absolute material angles ``phi_i`` of the state are the tubes' angles relative to it.

    Attributes:
        arc_length: (P,) m, the samples.
        moments: (P, N + 2, N + 2), d/dx of ``[(B^T m)_x, (B^T m)_y, m_0z, ..., m_{N-1,z}] / moment_scale``
            (tubes that have ended keep their last torsional moment).
        angles: (P, N + 2, N + 2), d/dx of ``[w_x, w_y, phi_0 + w_z, ..., phi_{N-1} + w_z]`` with ``w``
            the rotation perturbation of ``B`` in ``B``'s own axes.
        determinant: (P,) ``det moments``.
        crossing_positive: (P,) whether ``sym(angles^T moments)`` is positive definite.
    """

    arc_length: np.ndarray
    moments: np.ndarray
    angles: np.ndarray
    determinant: np.ndarray
    crossing_positive: np.ndarray


def _rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class _Segment:
    """An interval of [0, s_tip] on which tube presence and precurvature are constant."""

    start: float
    end: float
    present: np.ndarray  # indices of the tubes present, ascending (outermost first)
    ustar: np.ndarray  # (len(present), 2) precurvature (kx, ky), 1/m, tube frames
    forces_at_end: np.ndarray  # (3,) N, sum of point forces applied at s = end


def _segments(
    tubes: Sequence[TubeSpec],
    beta: np.ndarray,
    point_s: np.ndarray,
    point_f: np.ndarray,
) -> list[_Segment]:
    """Split [0, s_tip] at tube ends, section starts and point-force positions."""
    ends = beta + np.array([t.length for t in tubes])
    s_tip = ends[-1]
    merge_tol = 1e-12 * s_tip
    cuts = [0.0, s_tip, *ends]
    for tube, b in zip(tubes, beta):
        cuts += [b + st for st in tube.section_starts]
    cuts += list(point_s)
    cuts = np.sort(np.array([c for c in cuts if 0.0 <= c <= s_tip]))
    knots = [cuts[0]]
    for c in cuts[1:]:
        if c - knots[-1] > merge_tol:
            knots.append(c)
    knots[-1] = s_tip

    segments = []
    for a, b in zip(knots[:-1], knots[1:]):
        mid = 0.5 * (a + b)
        present = np.array([i for i, d in enumerate(ends) if d > mid], dtype=int)
        ustar = np.empty((len(present), 2))
        for row, i in enumerate(present):
            starts = np.asarray(tubes[i].section_starts, dtype=float)
            j = int(np.searchsorted(starts, mid - beta[i], side="right")) - 1
            ustar[row] = tubes[i].section_curvatures[max(j, 0)]
        at_end = np.abs(point_s - b) <= merge_tol
        segments.append(_Segment(a, b, present, ustar, point_f[at_end].sum(axis=0)))
    return segments


def _make_rhs(seg: _Segment, ei: np.ndarray, gj: np.ndarray, f: np.ndarray, l_dist: np.ndarray):
    """Right-hand side y'(s) on one segment (see the module docstring for the state)."""
    n_tubes = len(ei)
    ref = n_tubes - 1
    idx = seg.present
    ei_p, gj_p = ei[idx], gj[idx]
    ei_sum = ei_p.sum()
    kx, ky = seg.ustar[:, 0], seg.ustar[:, 1]
    outer = idx[0]
    o_phi, o_uz = 18, 18 + n_tubes

    def rhs(_s, y):
        rot = y[3:12].reshape(3, 3)
        m, n = y[12:15], y[15:18]
        phi, uz = y[o_phi:o_uz], y[o_uz:]
        theta = phi[idx] - phi[ref]
        c, sn = np.cos(theta), np.sin(theta)
        vx, vy = c * kx - sn * ky, sn * kx + c * ky  # u*_i expressed in the reference frame
        mm = rot.T @ m
        ux = (mm[0] + ei_p @ vx) / ei_sum
        uy = (mm[1] + ei_p @ vy) / ei_sum
        uzr = uz[ref]
        tangent = rot[:, 2]
        # R' = R hat(u) with u = (ux, uy, uzr)
        d_rot = np.column_stack(
            (
                uzr * rot[:, 1] - uy * rot[:, 2],
                ux * rot[:, 2] - uzr * rot[:, 0],
                uy * rot[:, 0] - ux * rot[:, 1],
            )
        )
        d_uz = np.zeros(n_tubes)
        d_uz[idx] = ei_p / gj_p * (ux * vy - uy * vx)
        d_uz[outer] -= (l_dist @ tangent) / gj[outer]
        d_phi = np.zeros(n_tubes)
        d_phi[idx] = uz[idx]
        return np.concatenate(
            (tangent, d_rot.ravel(), -np.cross(tangent, n) - l_dist, -f, d_phi, d_uz)
        )

    return rhs


def solve_equilibrium(
    tubes: Sequence[TubeSpec],
    translation: Sequence[float],
    rotation: Sequence[float],
    tip_force=(0.0, 0.0, 0.0),
    tip_moment=(0.0, 0.0, 0.0),
    point_force_positions=(),
    point_forces=(),
    distributed_force=(0.0, 0.0, 0.0),
    distributed_moment=(0.0, 0.0, 0.0),
    tube_distributed_force=None,
    rtol: float = 1e-12,
    atol: float = 1e-12,
    guess=None,
    root_method: str = "hybr",
    root_tol: float = 1e-12,
    n_samples: int = 200,
    jacobi_samples=None,
    jacobi_step: float = 1e-4,
) -> SolveResult:
    """Solve the loaded equilibrium of a concentric-tube robot by shooting.

    Args:
        tubes: N tubes, outermost first.
        translation: (N,) m, ``beta_i <= 0``, arc length of each tube's proximal end.
        rotation: (N,) rad, ``alpha_i``, base rotation of each tube about z.
        tip_force: (3,) N, world frame, applied at the tip.
        tip_moment: (3,) N m, world frame, applied at the tip.
        point_force_positions: (K,) m, arc lengths ``s_k in [0, s_tip]``.
        point_forces: (K, 3) N, world frame.
        distributed_force: (3,) N/m, world frame, uniform on [0, s_tip].
        distributed_moment: (3,) N m/m, world frame, uniform on [0, s_tip].
        tube_distributed_force: (N, 3) N/m per tube on the part ``[0, d_i]`` of tube i
            outside the actuation unit, or None.
        rtol, atol: tolerances of ``solve_ivp`` (DOP853).
        guess: (N + 2,) N m, initial base unknowns (e.g. a previous ``base_unknowns``);
            zeros by default.
        root_method: ``scipy.optimize.root`` method, "hybr" or "lm".
        root_tol: ``xtol`` of the root finder (relative, on the scaled unknowns).
        n_samples: number of dense backbone samples in the result.
        jacobi_samples: arc lengths (m) in ``[0, s_tip]`` at which to sample the Jacobi fields of the
            solution (``SolveResult.jacobi``), or None (none are computed).
        jacobi_step: the central-difference step on the scaled base unknowns.

    Returns:
        SolveResult.
    """
    n_tubes = len(tubes)
    if n_tubes < 1:
        raise ValueError("need at least one tube")
    beta = np.asarray(translation, dtype=float).reshape(n_tubes)
    alpha = np.asarray(rotation, dtype=float).reshape(n_tubes)
    ei = np.array([t.bending_stiffness for t in tubes], dtype=float)
    gj = np.array([t.torsional_stiffness for t in tubes], dtype=float)
    lengths = np.array([t.length for t in tubes], dtype=float)
    ends = beta + lengths
    for t in tubes:
        st = np.asarray(t.section_starts, dtype=float)
        if st.ndim != 1 or st.size == 0 or st[0] != 0.0 or np.any(np.diff(st) < 0):
            raise ValueError("section_starts must be ascending and start at 0")
        if np.shape(t.section_curvatures) != (st.size, 2):
            raise ValueError("section_curvatures must have shape (len(section_starts), 2)")
    if np.any(beta > 0) or np.any(ends <= 0):
        raise ValueError("need beta_i <= 0 and beta_i + L_i > 0")
    if np.any(np.diff(beta) > 1e-9) or np.any(np.diff(ends) < -1e-9):  # 1 nm rounding allowed
        raise ValueError("tubes must be nested: beta non-increasing, distal ends non-decreasing")
    s_tip = ends[-1]

    f_tip = np.asarray(tip_force, dtype=float).reshape(3)
    l_tip = np.asarray(tip_moment, dtype=float).reshape(3)
    point_s = np.asarray(point_force_positions, dtype=float).reshape(-1)
    point_f = np.asarray(point_forces, dtype=float).reshape(-1, 3)
    if point_s.size != point_f.shape[0]:
        raise ValueError("point_force_positions and point_forces differ in length")
    if np.any(point_s < 0) or np.any(point_s > s_tip * (1 + 1e-12)):
        raise ValueError("point forces must lie in [0, s_tip]")
    point_s = np.minimum(point_s, s_tip)
    f_dist = np.asarray(distributed_force, dtype=float).reshape(3)
    l_dist = np.asarray(distributed_moment, dtype=float).reshape(3)
    f_tube = (
        np.zeros((n_tubes, 3))
        if tube_distributed_force is None
        else np.asarray(tube_distributed_force, dtype=float).reshape(n_tubes, 3)
    )

    segments = _segments(tubes, beta, point_s, point_f)
    rhss = [
        _make_rhs(seg, ei, gj, f_dist + f_tube[seg.present].sum(axis=0), l_dist) for seg in segments
    ]
    # n(0+) from global force balance; forces at exactly s = 0 act on the base only.
    merge_tol = 1e-12 * s_tip
    n0 = f_tip + f_dist * s_tip + (f_tube * ends[:, None]).sum(axis=0)
    n0 = n0 + point_f[point_s > merge_tol].sum(axis=0)

    moment_scale = ei.sum() / s_tip  # N m, makes the shooting problem O(1)
    ref = n_tubes - 1

    def initial_state(x):
        uz0 = x[2:] / gj
        phi0 = alpha - beta * uz0
        m0 = np.array([x[0], x[1], x[2:].sum()])
        return np.concatenate((np.zeros(3), _rot_z(phi0[ref]).ravel(), m0, n0, phi0, uz0))

    def integrate(x, dense=False):
        y = initial_state(x)
        sols = []
        for seg, rhs in zip(segments, rhss):
            sol = solve_ivp(
                rhs,
                (seg.start, seg.end),
                y,
                method="DOP853",
                rtol=rtol,
                atol=atol,
                dense_output=dense,
            )
            if not sol.success:
                raise RuntimeError(f"solve_ivp failed: {sol.message}")
            y = sol.y[:, -1].copy()
            y[15:18] -= seg.forces_at_end
            sols.append(sol)
        return y, sols

    def tip_residual(y):
        rot = y[3:12].reshape(3, 3)
        bend = (rot.T @ (y[12:15] - l_tip))[:2]
        tors = gj * y[18 + n_tubes :]
        tors[ref] -= l_tip @ rot[:, 2]
        return np.concatenate((bend, tors))

    def residual(x):
        return tip_residual(integrate(x)[0])

    x0 = np.zeros(n_tubes + 2) if guess is None else np.asarray(guess, dtype=float)
    x0 = x0.reshape(n_tubes + 2)
    opts = {"xtol": root_tol} if root_method == "hybr" else {"xtol": root_tol, "ftol": root_tol}
    sol = root(
        lambda z: residual(z * moment_scale) / moment_scale,
        x0 / moment_scale,
        method=root_method,
        options=opts,
    )
    x = sol.x * moment_scale
    y_tip, sols = integrate(x, dense=True)
    res = tip_residual(y_tip)
    rot_tip = y_tip[3:12].reshape(3, 3)
    # hybr/lm may stop with "not making progress" once the residual is at integration noise.
    success = bool(sol.success) or bool(np.max(np.abs(res)) < 1e-9 * moment_scale)

    s_dense = np.linspace(0.0, s_tip, n_samples)
    seg_ends = np.array([seg.end for seg in segments])
    seg_of = np.minimum(np.searchsorted(seg_ends, s_dense), len(segments) - 1)
    pos = np.array([sols[j].sol(s)[:3] for j, s in zip(seg_of, s_dense)])

    jacobi = None
    if jacobi_samples is not None:
        samples = np.asarray(jacobi_samples, dtype=float).reshape(-1)
        seg_of_sample = np.minimum(np.searchsorted(seg_ends, samples), len(segments) - 1)

        def sampled_states(x_base):
            sols_x = integrate(x_base, dense=True)[1]
            return np.array([sols_x[j].sol(s) for j, s in zip(seg_of_sample, samples)])

        def bishop(y):
            return y[:, 3:12].reshape(-1, 3, 3) @ np.array([_rot_z(-a) for a in y[:, 18 + ref]])

        def observed(y, frames0):
            frames = bishop(y)
            bending = np.einsum("pji,pj->pi", frames, y[:, 12:15])[:, :2]
            moments = np.concatenate([bending, gj * y[:, 18 + n_tubes:]], axis=1) / moment_scale
            relative = np.einsum("pji,pjk->pik", frames0, frames)
            w = 0.5 * np.stack([relative[:, 2, 1] - relative[:, 1, 2], relative[:, 0, 2] - relative[:, 2, 0],
                                relative[:, 1, 0] - relative[:, 0, 1]], axis=1)
            angles = np.concatenate([w[:, :2], y[:, 18:18 + n_tubes] + w[:, 2:]], axis=1)
            return moments, angles

        frames0 = bishop(sampled_states(x))
        d_moments = np.empty((samples.size, n_tubes + 2, n_tubes + 2))
        d_angles = np.empty_like(d_moments)
        for k in range(n_tubes + 2):
            dx = np.zeros(n_tubes + 2)
            dx[k] = jacobi_step * moment_scale
            plus = observed(sampled_states(x + dx), frames0)
            minus = observed(sampled_states(x - dx), frames0)
            d_moments[:, :, k] = (plus[0] - minus[0]) / (2 * jacobi_step)
            d_angles[:, :, k] = (plus[1] - minus[1]) / (2 * jacobi_step)
        crossing = np.einsum("pki,pkj->pij", d_angles, d_moments)
        crossing = 0.5 * (crossing + np.swapaxes(crossing, 1, 2))
        jacobi = JacobiFields(arc_length=samples, moments=d_moments, angles=d_angles,
                              determinant=np.linalg.det(d_moments),
                              crossing_positive=np.array([np.all(np.linalg.eigvalsh(c) > 0) for c in crossing]))

    return SolveResult(
        tip_position=y_tip[:3].copy(),
        tip_rotation=rot_tip.copy(),
        twist=y_tip[18 : 18 + n_tubes] - alpha,
        base_unknowns=x,
        residual=res,
        success=success,
        message=str(sol.message),
        nfev=int(sol.nfev),
        orthonormality_error=float(np.max(np.abs(rot_tip.T @ rot_tip - np.eye(3)))),
        arc_length=s_dense,
        positions=pos,
        jacobi=jacobi,
    )
