"""Shared robots and small utilities for the tests."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import ctr_jax as ctr
from ctr_jax._energy import _minimise

REFERENCE_EI = 0.0202
REFERENCE_GJ = 0.0156
REFERENCE_KAPPA = 1 / 0.060
REFERENCE_LENGTH = 0.084
# two identical fully curved tubes of the reference section lose the straight half-turn shape's
# stability above this length (Rucker et al. 2010: lambda L = pi/2, lambda = kappa sqrt(EI/GJ))
CRITICAL_LENGTH = np.pi / 2 / (REFERENCE_KAPPA * np.sqrt(REFERENCE_EI / REFERENCE_GJ))

# shared/reference/huang2017-table1.md:
# (tip force [N], alpha outer/inner [deg], tip [mm], twist outer/inner [deg])
REFERENCE = [
    ((0, 0, 0), (-30, 30), (0, -47.2835, 61.9023), (17.856, -17.856)),
    ((0, 1, 0), (-30, 30), (0, -45.0012, 64.1778), (17.607, -17.607)),
    ((0, 5, 0), (-30, 30), (0, -31.4903, 74.2967), (16.032, -16.032)),
    ((0, -5, 0), (-30, 30), (0, -54.7977, 52.7715), (18.615, -18.615)),
    ((1, 0, 0), (-30, 30), (4.7566, -47.1497, 61.7974), (20.483, -15.225)),
    ((5, 0, 0), (-30, 30), (21.9861, -44.3630, 59.5975), (30.048, -5.543)),
    ((0, 0, -1), (0, 90), (32.6364, -32.6364, 62.9299), (26.400, -26.400)),
]


def reference_robot() -> ctr.Robot:
    """The robot of Huang et al. (2017), Table 1 (shared/reference/huang2017-table1.md)."""
    tube = ctr.Tube(length=REFERENCE_LENGTH, curved_length=REFERENCE_LENGTH, curvature=REFERENCE_KAPPA,
                    bending_stiffness=REFERENCE_EI, torsional_stiffness=REFERENCE_GJ)
    return ctr.Robot(tubes=(tube, tube))


def three_tube_robot() -> ctr.Robot:
    """A 3-tube robot with straight-then-curved tubes of different stiffness (staggered when translated)."""
    return ctr.Robot(tubes=(
        ctr.Tube(length=0.15, curved_length=0.05, curvature=1 / 0.12, bending_stiffness=0.08,
                 torsional_stiffness=0.06),
        ctr.Tube(length=0.20, curved_length=0.07, curvature=1 / 0.09, bending_stiffness=0.03,
                 torsional_stiffness=0.023),
        ctr.Tube(length=0.25, curved_length=0.09, curvature=1 / 0.07, bending_stiffness=0.012,
                 torsional_stiffness=0.009),
    ))


def tube_specs(robot: ctr.Robot):
    """The robot's tubes as `scipy_reference.TubeSpec`s (the independent SciPy solver's input)."""
    from scipy_reference import TubeSpec

    return [TubeSpec(length=float(t.length), bending_stiffness=float(t.bending_stiffness),
                     torsional_stiffness=float(t.torsional_stiffness),
                     section_starts=tuple(np.asarray(t.section_starts).tolist()),
                     section_curvatures=tuple(map(tuple, np.asarray(t.section_curvatures).tolist())))
            for t in robot.tubes]


def joints_deg(translation, rotation_deg) -> ctr.Joints:
    return ctr.Joints(translation=jnp.asarray(translation, float),
                      rotation=jnp.deg2rad(jnp.asarray(rotation_deg, float)))


def solver(num_steps=64, tol=1e-12, stability="ensure") -> ctr.ShootingSolver:
    return ctr.ShootingSolver(num_steps=num_steps, rtol=tol, atol=tol, stability=stability)


def np_(x):
    return np.asarray(x)


def hessian_min_eigenvalue(robot, joints, loads, eq, num_nodes=33):
    """Smallest eigenvalue (J) of the discrete energy's Hessian at the conformation `eq` projected onto
    the energy grid: a stability test independent of the conjugate-point one (the Ritz discretisation
    of the energy, `ctr.solve_energy`'s)."""
    return float(_hessian_min_eigenvalue(robot, joints, loads, eq, num_nodes))


@eqx.filter_jit
def _hessian_min_eigenvalue(robot, joints, loads, eq, num_nodes):
    problem = _minimise._discretisation(robot, joints, loads, num_nodes)
    y = _minimise._project(eq, problem)
    hessian = jax.hessian(_minimise._scaled_energy)(y, problem)
    return jnp.linalg.eigvalsh(hessian)[0] * problem.energy_scale


def twin_tube_robot(ratio: float) -> ctr.Robot:
    """Two identical fully curved tubes of the reference section, `ratio` times CRITICAL_LENGTH long."""
    length = ratio * CRITICAL_LENGTH
    tube = ctr.Tube(length=length, curved_length=length, curvature=REFERENCE_KAPPA,
                    bending_stiffness=REFERENCE_EI, torsional_stiffness=REFERENCE_GJ)
    return ctr.Robot(tubes=(tube, tube))


def fold_angle_deg(ratio: float) -> float:
    """Independent of ctr_jax: the largest relative base rotation (deg) reached along the branch of the
    twin-tube robot (`twin_tube_robot(ratio)`) that starts straight-aligned at 0 deg, i.e. the fold where
    the robot snaps. The relative twist psi obeys psi'' = lambda^2 sin(psi), psi'(L) = 0 (scipy,
    adaptive, shot from the tip angle)."""
    from scipy.integrate import solve_ivp

    lam = REFERENCE_KAPPA * np.sqrt(REFERENCE_EI / REFERENCE_GJ)
    length = ratio * CRITICAL_LENGTH

    def base_angle(tip_angle):
        sol = solve_ivp(lambda s, y: [y[1], lam**2 * np.sin(y[0])], (length, 0.0), [tip_angle, 0.0],
                        rtol=1e-11, atol=1e-12)
        return sol.y[0, -1]

    tip_angles = np.linspace(0.0, np.pi, 2001)
    return float(np.rad2deg(max(base_angle(p) for p in tip_angles)))


def random_feasible(robot, count, seed, limits=None):
    """The feasible joint set of `robot` under `limits` and `count` random points of it, (count, 2N)."""
    from ctr_jax._inverse._joint_limits import feasible_joints

    feasible = feasible_joints(robot, limits)
    u = np.random.default_rng(seed).uniform(size=(count, 2 * robot.num_tubes))
    return feasible, feasible.from_unit_box(jnp.asarray(u))


def as_joints(q, n) -> ctr.Joints:
    """Joints from (..., 2N) arrays (beta, alpha)."""
    return ctr.Joints(q[..., :n], q[..., n:])
