"""Huang, He, Yang, Guang (2017): Table 1 and Figs. 5-7 with both solvers (shooting and minimum energy).

    python experiments/huang2017.py --out experiments/out/huang2017 [--smoke]

Writes, under --out:
- `table1.csv`: the cases of shared/reference/huang2017-table1.md, both methods against the reference.
- `conformations_y.png` (Fig. 5): backbones under tip forces along +-y, y-z plane.
- `conformations_x.png` (Fig. 6): backbones under tip forces along +x, x-z and y-z planes.
- `angles.png` (Fig. 7): the tubes' material angles theta_1(s), theta_2(s) for y and x forces.
- `convergence.png`: tip error of the energy method against the number of elements.
- `bifurcation.png`: the three equilibria at outer 0 / inner 180 deg and their energies.
- `huang2017.json`: every number above (lengths in mm, angles in deg, energies in J).

Shooting: `ctr.solve` with 128 RK4 steps and tolerances 1e-12 (converged to ~1e-7 mm). Energy:
`solve_energy` with 128 elements (second order: ~1e-4 mm here) and, for the table, the Richardson
extrapolation with 64 elements. `--smoke` uses fewer loads and coarser grids for a quick check.
"""

from __future__ import annotations

import argparse
import csv
import json
import pathlib
import time

import jax

jax.config.update("jax_enable_x64", True)

import equinox as eqx  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import ctr_jax as ctr  # noqa: E402
from ctr_jax._energy._minimise import solve_energy  # noqa: E402
from ctr_jax._energy._potential import potential_energy  # noqa: E402

EI, GJ, KAPPA, LENGTH = 0.0202, 0.0156, 1 / 0.060, 0.084
ALPHA = (-30.0, 30.0)  # deg, outer / inner
# shared/reference/huang2017-table1.md: tip force (N), alpha (deg), tip (mm), twist outer / inner (deg)
REFERENCE = [
    ((0, 0, 0), ALPHA, (0, -47.2835, 61.9023), (17.856, -17.856)),
    ((0, 1, 0), ALPHA, (0, -45.0012, 64.1778), (17.607, -17.607)),
    ((0, 5, 0), ALPHA, (0, -31.4903, 74.2967), (16.032, -16.032)),
    ((0, -5, 0), ALPHA, (0, -54.7977, 52.7715), (18.615, -18.615)),
    ((1, 0, 0), ALPHA, (4.7566, -47.1497, 61.7974), (20.483, -15.225)),
    ((5, 0, 0), ALPHA, (21.9861, -44.3630, 59.5975), (30.048, -5.543)),
    ((0, 0, -1), (0.0, 90.0), (32.6364, -32.6364, 62.9299), (26.400, -26.400)),
]
SHOOTING = ctr.ShootingSolver(num_steps=128, rtol=1e-12, atol=1e-12)
ZERO_GUESS = jnp.zeros(4)  # base moments: the "zero guess" of a shooting solver


def robot_of_table1() -> ctr.Robot:
    tube = ctr.Tube(length=LENGTH, curved_length=LENGTH, curvature=KAPPA, bending_stiffness=EI,
                    torsional_stiffness=GJ)
    return ctr.Robot(tubes=(tube, tube))


def joints(alpha_deg) -> ctr.Joints:
    return ctr.Joints(jnp.zeros(2), jnp.deg2rad(jnp.asarray(alpha_deg, float)))


def mm(x):
    return np.asarray(x) * 1e3


class Pair(eqx.Module):
    """One load case solved by both methods (the energy method on a fine and a coarse grid)."""

    shooting: ctr.Equilibrium
    energy: eqx.Module
    coarse: eqx.Module


def solve_both(robot, alpha_deg, force, fine, coarse) -> Pair:
    loads = ctr.Loads(tip_force=jnp.asarray(force, float))
    shooting = ctr.solve(robot, joints(alpha_deg), loads, solver=SHOOTING)
    energy = solve_energy(robot, joints(alpha_deg), loads, num_nodes=fine + 1)
    energy_coarse = solve_energy(robot, joints(alpha_deg), loads, num_nodes=coarse + 1)
    for name, ok in (("shooting", shooting.converged), ("energy", energy.converged),
                     ("energy (coarse)", energy_coarse.converged)):
        if not bool(ok):
            raise RuntimeError(f"{name} did not converge for alpha={alpha_deg} deg, F={force} N")
    return Pair(shooting, energy, energy_coarse)


def richardson(fine, coarse):
    """Second-order Richardson extrapolation from grids of M and M/2 elements."""
    return (4 * np.asarray(fine) - np.asarray(coarse)) / 3


def table1(robot, fine, coarse, out):
    rows = []
    for force, alpha, tip_ref, twist_ref in REFERENCE:
        pair = solve_both(robot, alpha, force, fine, coarse)
        loads = ctr.Loads(tip_force=jnp.asarray(force, float))
        tip_s = mm(pair.shooting.tip_position)
        tip_e = mm(pair.energy.equilibrium.tip_position)
        tip_r = richardson(tip_e, mm(pair.coarse.equilibrium.tip_position))
        rows.append({
            "force_N": list(force), "alpha_deg": list(alpha), "reference_tip_mm": list(tip_ref),
            "reference_twist_deg": list(twist_ref),
            "shooting_tip_mm": tip_s.tolist(),
            "shooting_twist_deg": np.rad2deg(np.asarray(pair.shooting.tube_twist)).tolist(),
            "energy_tip_mm": tip_e.tolist(),
            "energy_twist_deg": np.rad2deg(np.asarray(pair.energy.equilibrium.tube_twist)).tolist(),
            "energy_richardson_tip_mm": tip_r.tolist(),
            "shooting_tip_error_mm": float(np.linalg.norm(tip_s - tip_ref)),
            "energy_tip_error_mm": float(np.linalg.norm(tip_e - tip_ref)),
            "energy_richardson_tip_error_mm": float(np.linalg.norm(tip_r - tip_ref)),
            "shooting_potential_energy_J": float(potential_energy(robot, joints(alpha), loads,
                                                                    equilibrium=pair.shooting)),
            "energy_discrete_energy_J": float(pair.energy.energy),
            "energy_min_hessian_eigenvalue_J": float(pair.energy.min_hessian_eigenvalue),
            "energy_stable": bool(pair.energy.stable),
        })
    header = ["Fx_N", "Fy_N", "Fz_N", "alpha_outer_deg", "alpha_inner_deg", "ref_x_mm", "ref_y_mm", "ref_z_mm",
              "shoot_x_mm", "shoot_y_mm", "shoot_z_mm", "energy_x_mm", "energy_y_mm", "energy_z_mm",
              "shoot_err_mm", "energy_err_mm", "energy_richardson_err_mm", "ref_twist_outer_deg",
              "ref_twist_inner_deg", "shoot_twist_outer_deg", "shoot_twist_inner_deg", "energy_twist_outer_deg",
              "energy_twist_inner_deg", "shooting_potential_energy_J", "discrete_energy_J",
              "min_hessian_eigenvalue_J"]
    with open(out / "table1.csv", "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(header)
        for r in rows:
            writer.writerow([*r["force_N"], *r["alpha_deg"], *r["reference_tip_mm"],
                             *np.round(r["shooting_tip_mm"], 5), *np.round(r["energy_tip_mm"], 5),
                             f"{r['shooting_tip_error_mm']:.2e}", f"{r['energy_tip_error_mm']:.2e}",
                             f"{r['energy_richardson_tip_error_mm']:.2e}", *r["reference_twist_deg"],
                             *np.round(r["shooting_twist_deg"], 4), *np.round(r["energy_twist_deg"], 4),
                             f"{r['shooting_potential_energy_J']:.7f}", f"{r['energy_discrete_energy_J']:.7f}",
                             f"{r['energy_min_hessian_eigenvalue_J']:.5f}"])
    return rows


def style_axes(ax, xlabel, ylabel, title):
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=10)
    ax.grid(True, alpha=0.3)


def backbone(ax, pair, i, j, colour, label, every):
    s, e = mm(pair.shooting.positions), mm(pair.energy.equilibrium.positions)
    ax.plot(s[:, i], s[:, j], "-", color=colour, lw=1.6, label=label)
    ax.plot(e[::every, i], e[::every, j], "o", color=colour, ms=3.5, mfc="none", mew=0.9)


def method_legend(ax, loc):
    handles = [plt.Line2D([], [], color="k", lw=1.6, label="shooting (RK4, 128 steps)"),
               plt.Line2D([], [], color="k", marker="o", mfc="none", ls="none", label="minimum energy (nodes)")]
    ax.add_artist(ax.legend(handles=handles, loc=loc, fontsize=8))


def force_colour(value, largest):
    """Blue for negative, black for zero, red for positive forces, darker as they grow."""
    if value == 0:
        return "k"
    return plt.get_cmap("Reds" if value > 0 else "Blues")(0.35 + 0.6 * abs(value) / largest)


def figure_y(pairs, forces, every, path):
    fig, ax = plt.subplots(figsize=(6.4, 6.0))
    largest = max(abs(f[1]) for f in forces)
    for pair, force in zip(pairs, forces):
        backbone(ax, pair, 1, 2, force_colour(force[1], largest), f"F_y = {force[1]:+g} N", every)
    ax.plot([0], [0], "ks", ms=6)
    ax.set_aspect("equal")
    style_axes(ax, "y (mm)", "z (mm)", "Fig. 5: tip force along y; outer -30 deg, inner +30 deg\n"
               "(the backbone stays in the y-z plane)")
    method_legend(ax, "lower right")
    ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=150)
    plt.close(fig)


def figure_x(pairs, forces, every, path):
    fig, axes = plt.subplots(1, 2, figsize=(10.5, 5.6))
    largest = max(abs(f[0]) for f in forces)
    for pair, force in zip(pairs, forces):
        c = force_colour(force[0], largest)
        backbone(axes[0], pair, 0, 2, c, f"F_x = {force[0]:+g} N", every)
        backbone(axes[1], pair, 1, 2, c, f"F_x = {force[0]:+g} N", every)
    for ax, (xlabel, plane) in zip(axes, [("x (mm)", "x-z plane"), ("y (mm)", "y-z plane")]):
        ax.plot([0], [0], "ks", ms=6)
        ax.set_aspect("equal")
        style_axes(ax, xlabel, "z (mm)", f"Fig. 6: tip force along +x; {plane}")
    method_legend(axes[1], "lower left")
    axes[0].legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=150)
    plt.close(fig)


def figure_angles(pairs_y, forces_y, pairs_x, forces_x, every, path):
    fig, axes = plt.subplots(1, 2, figsize=(11, 5.0), sharey=True)
    for ax, pairs, forces, axis in ((axes[0], pairs_y, forces_y, 1), (axes[1], pairs_x, forces_x, 0)):
        largest = max(abs(f[axis]) for f in forces)
        for pair, force in zip(pairs, forces):
            c = force_colour(force[axis], largest)
            s_s, s_e = mm(pair.shooting.arc_length), mm(pair.energy.equilibrium.arc_length)
            for tube, style in ((0, "-"), (1, "--")):
                ax.plot(s_s, np.rad2deg(np.asarray(pair.shooting.tube_angles[:, tube])), style, color=c, lw=1.4,
                        label=f"F_{'xy'[axis]} = {force[axis]:+g} N" if tube == 0 else None)
                ax.plot(s_e[::every], np.rad2deg(np.asarray(pair.energy.equilibrium.tube_angles[::every, tube])),
                        "o", color=c, ms=3, mfc="none", mew=0.8)
        style_axes(ax, "arc length s (mm)", "material angle theta_i about the tangent (deg)",
                   f"Fig. 7: tube rotation angles, tip force along {'xy'[axis]}\n"
                   "solid: outer theta_1, dashed: inner theta_2, o: energy method")
        ax.legend(fontsize=8, ncol=2, loc="center left")
    fig.text(0.5, 0.005, "theta_i is measured from the backbone's rotation-minimising (Bishop) frame; "
             "for the planar y-load shapes that frame does not turn about the tangent", ha="center", fontsize=8)
    fig.tight_layout(rect=(0, 0.03, 1, 1))
    fig.savefig(path, dpi=150)
    plt.close(fig)


def three_tube_case():
    """The 3-tube robot with transitions of tests/test_energy.py (stable equilibrium)."""
    tubes = (ctr.Tube(length=0.15, curved_length=0.05, curvature=1 / 0.12, bending_stiffness=0.08,
                      torsional_stiffness=0.06),
             ctr.Tube(length=0.20, curved_length=0.07, curvature=1 / 0.09, bending_stiffness=0.03,
                      torsional_stiffness=0.023),
             ctr.Tube(length=0.25, curved_length=0.09, curvature=1 / 0.07, bending_stiffness=0.012,
                      torsional_stiffness=0.009))
    robot = ctr.Robot(tubes=tubes)
    joint_values = ctr.Joints(jnp.array([0.0, -0.02, -0.045]), jnp.deg2rad(jnp.array([-20.0, 40.0, 150.0])))
    loads = ctr.Loads(
        tip_force=jnp.array([0.2, -0.3, 0.1]), distributed_force=jnp.array([0.0, -0.5, 0.0]),
        point_force_positions=jnp.array([0.09]), point_forces=jnp.array([[0.1, 0.2, -0.1]]),
        tube_distributed_force=jnp.array([[0.0, -1.0, 0.0], [0.0, -0.6, 0.0], [0.0, -0.3, 0.0]]))
    return robot, joint_values, loads


def convergence(robot, grids, three_tube_grids, out):
    """Tip error of the energy method against the number of elements (shooting as reference)."""
    cases = {}
    loads = ctr.Loads(tip_force=jnp.array([2.0, 1.0, 0.0]))
    reference = ctr.solve(robot, joints(ALPHA), loads, solver=SHOOTING)
    errors = [float(np.linalg.norm(mm(solve_energy(robot, joints(ALPHA), loads, num_nodes=m + 1)
                                       .equilibrium.tip_position - reference.tip_position))) for m in grids]
    cases["paper robot, alpha -30/+30 deg, F = (2, 1, 0) N"] = (list(grids), errors)
    three, three_joints, three_loads = three_tube_case()
    reference = ctr.solve(three, three_joints, three_loads, solver=SHOOTING)
    errors = [float(np.linalg.norm(mm(solve_energy(three, three_joints, three_loads, num_nodes=m + 1)
                                       .equilibrium.tip_position - reference.tip_position)))
              for m in three_tube_grids]
    cases["3 tubes with transitions; tip, point, distributed, per-tube forces"] = (list(three_tube_grids), errors)

    fig, ax = plt.subplots(figsize=(6.2, 4.6))
    summary = {}
    for (name, (ms, errs)), marker in zip(cases.items(), ("o", "s")):
        ax.loglog(ms, errs, marker + "-", label=name)
        summary[name] = {"num_elements": ms, "tip_error_mm": errs,
                         "fitted_order": float(-np.polyfit(np.log(ms), np.log(errs), 1)[0]),
                         "pairwise_orders": np.log2(np.array(errs[:-1]) / np.array(errs[1:])).tolist()}
    first_grids, first_errors = next(iter(cases.values()))
    ms = np.array(first_grids, float)
    ax.loglog(ms, 0.5 * first_errors[0] * (ms / ms[0]) ** -2, "k:", lw=1, label="slope -2")
    ticks = sorted({m for ms_, _ in cases.values() for m in ms_})
    ax.set_xticks(ticks, [str(m) for m in ticks])
    ax.minorticks_off()
    style_axes(ax, "elements M = num_nodes - 1", "tip error against shooting (mm)",
               "Minimum-energy method: convergence to the shooting solution")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "convergence.png", dpi=150)
    plt.close(fig)
    return summary


def bifurcation(robot, fine, coarse, out):
    """Outer 0 / inner 180 deg, no load: the straight equilibrium and the two bent ones."""
    alpha = (0.0, 180.0)
    straight = ctr.solve(robot, joints(alpha), None, solver=SHOOTING, guess=ZERO_GUESS)
    at_straight = solve_energy(robot, joints(alpha), None, num_nodes=fine + 1, guess=straight)
    result = {"straight": {
        "tip_mm": mm(straight.tip_position).tolist(),
        "potential_energy_J": float(potential_energy(robot, joints(alpha), None, equilibrium=straight)),
        "discrete_energy_J": float(at_straight.energy),
        "min_hessian_eigenvalue_J": float(at_straight.min_hessian_eigenvalue),
        "stable": bool(at_straight.stable)}}
    fig, ax = plt.subplots(figsize=(5.6, 6.2))
    p = mm(straight.positions)
    ax.plot(p[:, 0], p[:, 2], "k-", lw=1.6,
            label=f"straight (shooting, zero guess)\n{result['straight']['potential_energy_J']:.6f} J, "
                  f"min eigenvalue {result['straight']['min_hessian_eigenvalue_J']:+.4f} J: unstable")
    for sign, c in ((1.0, "tab:red"), (-1.0, "tab:blue")):
        nudged = eqx.tree_at(lambda e: e.bending_curvature, straight,
                             straight.bending_curvature + jnp.array([0.0, 0.5 * sign]))
        bent = solve_energy(robot, joints(alpha), None, num_nodes=fine + 1, guess=nudged)
        bent_coarse = solve_energy(robot, joints(alpha), None, num_nodes=coarse + 1, guess=nudged)
        shooting = ctr.solve(robot, joints(alpha), None, solver=SHOOTING, guess=bent.equilibrium)
        twist = np.rad2deg(np.asarray(shooting.tube_twist))
        key = "bent +x" if sign > 0 else "bent -x"
        result[key] = {
            "energy_tip_mm": mm(bent.equilibrium.tip_position).tolist(),
            "energy_richardson_tip_mm": richardson(mm(bent.equilibrium.tip_position),
                                                   mm(bent_coarse.equilibrium.tip_position)).tolist(),
            "discrete_energy_J": float(bent.energy),
            "energy_richardson_J": float(richardson(bent.energy, bent_coarse.energy)),
            "min_hessian_eigenvalue_J": float(bent.min_hessian_eigenvalue),
            "stable": bool(bent.stable),
            "shooting_from_energy_tip_mm": mm(shooting.tip_position).tolist(),
            "shooting_potential_energy_J": float(potential_energy(robot, joints(alpha), None, equilibrium=shooting)),
            "relative_tip_rotation_deg": float(180.0 + twist[1] - twist[0]),
        }
        s, e = mm(shooting.positions), mm(bent.equilibrium.positions)
        ax.plot(s[:, 0], s[:, 2], "-", color=c, lw=1.6,
                label=f"{key} (energy method, then shooting)\n{result[key]['shooting_potential_energy_J']:.6f} J, "
                      f"min eigenvalue {result[key]['min_hessian_eigenvalue_J']:+.4f} J: stable")
        ax.plot(e[:: max(fine // 16, 1), 0], e[:: max(fine // 16, 1), 2], "o", color=c, ms=3.5, mfc="none")
    ax.plot([0], [0], "ks", ms=6)
    ax.set_aspect("equal")
    ax.set_xlim(-25, 25)
    style_axes(ax, "x (mm)", "z (mm)", "outer 0 deg / inner 180 deg, no load: three equilibria\n"
               "(lines: shooting; o: energy method nodes)")
    ax.legend(fontsize=7, loc="lower center")
    fig.tight_layout()
    fig.savefig(out / "bifurcation.png", dpi=150)
    plt.close(fig)
    return result


def deflections(rows):
    """The paper's "about 30 mm at 5 N": tip displacements from the unloaded tip (mm), both methods."""
    tips = {tuple(r["force_N"]): (np.asarray(r["shooting_tip_mm"]), np.asarray(r["energy_tip_mm"]))
            for r in rows if r["alpha_deg"] == list(ALPHA)}
    unloaded = tips[(0, 0, 0)]
    result = {}
    for force in ((0, 5, 0), (0, -5, 0), (5, 0, 0), (0, 1, 0), (1, 0, 0)):
        result[f"F = {force} N"] = {"shooting_mm": float(np.linalg.norm(tips[force][0] - unloaded[0])),
                                    "energy_mm": float(np.linalg.norm(tips[force][1] - unloaded[1])),
                                    "shooting_components_mm": (tips[force][0] - unloaded[0]).tolist()}
    span = tips[(0, 5, 0)][0] - tips[(0, -5, 0)][0]
    result["tip(+5 N y) - tip(-5 N y)"] = {"shooting_mm": float(np.linalg.norm(span)),
                                           "shooting_components_mm": span.tolist()}
    return result


def angle_difference(pair) -> float:
    """Largest |theta_i| difference (deg) between the methods, at the energy grid's nodes."""
    s_s, s_e = np.asarray(pair.shooting.arc_length), np.asarray(pair.energy.equilibrium.arc_length)
    worst = 0.0
    for tube in range(2):
        shooting = np.interp(s_e, s_s, np.asarray(pair.shooting.tube_angles[:, tube]))
        energy = np.asarray(pair.energy.equilibrium.tube_angles[:, tube])
        worst = max(worst, float(np.max(np.abs(shooting - energy))))
    return float(np.rad2deg(worst))


def angle_summary(named_sweeps):
    result = {}
    for pairs, forces in named_sweeps:
        for pair, force in zip(pairs, forces):
            tip = np.rad2deg(np.asarray(pair.shooting.tube_angles[-1]))
            result[f"F = {force} N"] = {
                "shooting_tip_angles_deg": tip.tolist(),
                "shooting_relative_tip_angle_deg": float(tip[1] - tip[0]),
                "energy_tip_angles_deg": np.rad2deg(np.asarray(pair.energy.equilibrium.tube_angles[-1])).tolist(),
                "max_difference_between_methods_deg": angle_difference(pair),
            }
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("experiments/out/huang2017"))
    parser.add_argument("--smoke", action="store_true", help="fewer loads and coarser grids (quick check)")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    robot = robot_of_table1()
    fine, coarse = (32, 16) if args.smoke else (128, 64)
    every = max(fine // 16, 1)  # energy nodes drawn on the figures

    rows = table1(robot, fine, coarse, args.out)
    forces_y = [(0, f, 0) for f in ((-5, 0, 5) if args.smoke else (-5, -3, -1, 0, 1, 3, 5))]
    forces_x = [(f, 0, 0) for f in ((0, 5) if args.smoke else (0, 1, 2, 3, 4, 5))]
    pairs_y = [solve_both(robot, ALPHA, f, fine, coarse) for f in forces_y]
    pairs_x = [solve_both(robot, ALPHA, f, fine, coarse) for f in forces_x]
    figure_y(pairs_y, forces_y, every, args.out / "conformations_y.png")
    figure_x(pairs_x, forces_x, every, args.out / "conformations_x.png")
    figure_angles(pairs_y, forces_y, pairs_x, forces_x, every, args.out / "angles.png")
    grids = (16, 32) if args.smoke else (16, 32, 64, 128, 256)
    three_tube_grids = (24, 48) if args.smoke else (24, 48, 96, 192)
    orders = convergence(robot, grids, three_tube_grids, args.out)
    split = bifurcation(robot, fine, coarse, args.out)

    summary = {
        "settings": {"shooting_steps": 128, "energy_elements": fine, "richardson_coarse_elements": coarse,
                     "smoke": args.smoke},
        "table1": rows,
        "deflection_from_unloaded_tip": deflections(rows),
        "tube_angles": angle_summary([(pairs_y, forces_y), (pairs_x, forces_x)]),
        "energy_method_convergence": orders,
        "bifurcation_0_180": split,
    }
    summary["wall_time_s"] = time.perf_counter() - start
    with open(args.out / "huang2017.json", "w") as handle:
        json.dump(summary, handle, indent=1)
    print(json.dumps({k: summary[k] for k in ("deflection_from_unloaded_tip", "energy_method_convergence",
                                               "bifurcation_0_180")}, indent=1))
    print(f"table 1: max tip error against the reference: shooting "
          f"{max(r['shooting_tip_error_mm'] for r in rows):.1e} mm, energy ({fine} elements) "
          f"{max(r['energy_tip_error_mm'] for r in rows):.1e} mm, energy Richardson ({coarse}/{fine}) "
          f"{max(r['energy_richardson_tip_error_mm'] for r in rows):.1e} mm; wall time "
          f"{summary['wall_time_s']:.0f} s; figures in {args.out}")


if __name__ == "__main__":
    main()
