"""Snapping, stability map and compliance ellipsoids (figures of the derivatives issue).

    python experiments/stability_and_compliance.py --out experiments/out/stability [--smoke]

Writes `snapping.png` (tip position and stability margin against the inner tube's rotation, for two
identical tubes below and above the threshold L kappa sqrt(EI/GJ) = pi/2), `stability_map.png` (the
margin of the branch followed from 0 deg, over relative rotation and length), `snap_risk.png` (the
number of stable equilibria of the same pair over relative rotation and length, with the fold band of
the independent scalar problem drawn over it), `snap_risk_comet.png` (the snap-risk map of the
`comet_nylon` preset over the inner tube's rotation and translation), `compliance.png`
(translational compliance ellipsoids along the workspace of a 3-tube robot) and `figures.json`.
"""

from __future__ import annotations

import argparse
import json
import pathlib

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import ctr_jax as ctr  # noqa: E402

EI, GJ, KAPPA = 0.0202, 0.0156, 1 / 0.060
CRITICAL = np.pi / 2 / (KAPPA * np.sqrt(EI / GJ))


def pair(length):
    tube = ctr.Tube(length=length, curved_length=length, curvature=KAPPA, bending_stiffness=EI,
                    torsional_stiffness=GJ)
    return ctr.Robot(tubes=(tube, tube))


def fold_angle_deg(ratio):
    """Independent of ctr_jax: the fold of the pair's branch from 0 deg (largest base rotation reached,
    deg) from the scalar problem psi'' = lambda^2 sin(psi), psi'(L) = 0 (scipy, adaptive)."""
    from scipy.integrate import solve_ivp

    lam = KAPPA * np.sqrt(EI / GJ)
    length = ratio * CRITICAL

    def base_angle(tip_angle):
        sol = solve_ivp(lambda s, y: [y[1], lam**2 * np.sin(y[0])], (length, 0.0), [tip_angle, 0.0],
                        rtol=1e-10, atol=1e-12)
        return sol.y[0, -1]

    return float(np.rad2deg(max(base_angle(p) for p in np.linspace(0.0, np.pi, 1001))))


def rotation_path(angles_deg):
    rotation = jnp.deg2rad(jnp.stack([jnp.zeros(angles_deg.size), jnp.asarray(angles_deg)], -1))
    return ctr.Joints(jnp.zeros_like(rotation), rotation)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("experiments/out/stability"))
    parser.add_argument("--smoke", action="store_true", help="small grids, for a quick check")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    solver = ctr.ShootingSolver(num_steps=24)
    angles = np.linspace(0.0, 360.0, 91 if args.smoke else 361)
    figures = {"critical_length_m": CRITICAL}

    fig, axes = plt.subplots(2, 2, figsize=(11, 7), sharex=True)
    for column, ratio in enumerate((0.8, 1.3)):
        trace = ctr.trace_path(pair(ratio * CRITICAL), rotation_path(angles), parameter=angles, solver=solver)
        tip = np.asarray(trace.equilibrium.tip_position) * 1e3
        for k, name in enumerate("xyz"):
            axes[0, column].plot(angles, tip[:, k], label=f"tip {name}")
        axes[1, column].plot(angles, trace.margin, color="k")
        axes[1, column].axhline(0.0, color="grey", lw=0.8)
        for snap in trace.snaps:
            for ax in axes[:, column]:
                ax.axvline(snap.parameter, color="tab:red", ls="--", lw=1)
        axes[0, column].set_title(f"L = {ratio:.1f} L_crit ({ratio * CRITICAL * 1e3:.1f} mm): "
                                  f"{len(trace.snaps)} snap(s)")
        axes[0, column].set_ylabel("tip position [mm]")
        axes[1, column].set_ylabel("stability margin (min det J)")
        axes[1, column].set_xlabel("inner tube rotation [deg] (outer at 0)")
        axes[0, column].legend()
        figures[f"ratio_{ratio}"] = {
            "snaps": [{"fold_deg": s.parameter, "jump_mm": float(np.linalg.norm(s.jump) * 1e3)} for s in trace.snaps],
            "min_margin": float(np.min(trace.margin)),
        }
    fig.suptitle("Two identical tubes (Huang et al. 2017 cross-section), inner tube rotated with continuation")
    fig.tight_layout()
    fig.savefig(args.out / "snapping.png", dpi=120)

    ratios = np.linspace(0.6, 1.6, 11 if args.smoke else 41)
    map_angles = np.linspace(0.0, 360.0, 61 if args.smoke else 181)
    traces = [ctr.trace_path(pair(r * CRITICAL), rotation_path(map_angles), parameter=map_angles, solver=solver)
              for r in ratios]
    margins = np.stack([trace.margin for trace in traces])
    folds = [(snap.parameter, r) for trace, r in zip(traces, ratios) for snap in trace.snaps]
    fig, ax = plt.subplots(figsize=(8, 5))
    limit = np.nanmax(np.abs(margins))
    mesh = ax.pcolormesh(map_angles, ratios, margins, cmap="RdBu", vmin=-limit, vmax=limit, shading="auto")
    if folds:
        ax.plot(*np.array(folds).T, "k.", label="snap (fold of the followed branch)")
        ax.legend(loc="lower left")
    ax.axhline(1.0, color="k", ls=":", lw=1)
    figures["snap_angles_deg_by_ratio"] = [[float(r), float(p)] for p, r in folds]
    ax.set_xlabel("inner tube rotation [deg], continuation from 0")
    ax.set_ylabel("L kappa sqrt(EI/GJ) / (pi/2)")
    ax.set_title("Stability margin along the branch followed from 0 deg (dotted: L = L_crit)")
    fig.colorbar(mesh, label="min det J")
    fig.tight_layout()
    fig.savefig(args.out / "stability_map.png", dpi=120)

    # snap risk: how many stable shapes the pair can hold, over relative rotation and length
    risk_angles = np.linspace(90.0, 270.0, 19 if args.smoke else 61)
    risk_ratios = np.linspace(0.8, 1.6, 5 if args.smoke else 17)
    counts = np.stack([ctr.snap_risk_map(pair(r * CRITICAL), {"rotation_deg[1]": risk_angles}, num_starts=16,
                                         solver=solver)["num_stable"].values for r in risk_ratios])
    band = np.array([fold_angle_deg(r) - 180.0 if r > 1 else 0.0 for r in risk_ratios])
    expected = np.where(np.abs(risk_angles[None, :] - 180.0) < band[:, None], 2, 1)
    fig, ax = plt.subplots(figsize=(8, 5))
    mesh = ax.pcolormesh(risk_angles, risk_ratios, counts, cmap="Oranges", vmin=0, vmax=3, shading="nearest")
    ax.plot(180 - band, risk_ratios, "k--", lw=1, label="fold band, independent scalar problem")
    ax.plot(180 + band, risk_ratios, "k--", lw=1)
    ax.legend(loc="lower left")
    ax.set_xlabel("relative rotation [deg]")
    ax.set_ylabel("L kappa sqrt(EI/GJ) / (pi/2)")
    ax.set_title("Stable equilibria found (16 starts per point): >= 2 where the pair can snap")
    fig.colorbar(mesh, label="stable equilibria found")
    fig.tight_layout()
    fig.savefig(args.out / "snap_risk.png", dpi=120)
    figures["snap_risk_pair"] = {"points": int(counts.size), "bistable": int(np.sum(counts >= 2)),
                                 "agree_with_fold_band": int(np.sum(counts == expected))}

    comet = ctr.load_robot("comet_nylon")
    comet_map = ctr.snap_risk_map(
        comet, {"translation[2]": np.linspace(-0.16, -0.10, 4 if args.smoke else 13),
                "rotation_deg[2]": np.linspace(-180.0, 180.0, 9 if args.smoke else 37)},
        joints=ctr.Joints(jnp.asarray([0.0, -0.07, -0.13]), jnp.zeros(3)), num_starts=16, solver=solver)
    fig = ctr.plot_snap_risk(comet_map, title="comet_nylon: stable equilibria found (middle tube at -70 mm)")
    fig.savefig(args.out / "snap_risk_comet.png", dpi=120)
    comet_counts = comet_map["num_stable"].values
    figures["snap_risk_comet"] = {"points": int(comet_counts.size), "valid": int(np.sum(comet_counts >= 0)),
                                  "bistable": int(np.sum(comet_counts >= 2)),
                                  "none_found": int(np.sum(comet_counts == 0))}

    three = ctr.Robot(tubes=tuple(
        ctr.Tube(length=n, curved_length=c, curvature=1 / r, bending_stiffness=ei, torsional_stiffness=gj)
        for n, c, r, ei, gj in [(0.15, 0.05, 0.12, 0.08, 0.06), (0.20, 0.07, 0.09, 0.03, 0.023),
                                 (0.25, 0.09, 0.07, 0.012, 0.009)]))
    rng = np.random.default_rng(1)
    count = 12 if args.smoke else 40
    beta1 = rng.uniform(-0.03, 0.0, count)
    beta2 = beta1 - rng.uniform(0.0, 0.04, count)
    beta3 = beta2 - rng.uniform(0.0, 0.04, count)
    joints = ctr.Joints(jnp.asarray(np.stack([beta1, beta2, beta3], 1)),
                        jnp.asarray(rng.uniform(-np.pi, np.pi, (count, 3))))
    solve = jax.jit(jax.vmap(lambda j: ctr.solve(three, j, solver=solver, samples="tip")))
    compliance = jax.jit(jax.vmap(lambda j: ctr.compliance(three, j, solver=solver)))
    tips = np.asarray(solve(joints).tip_position)
    translational = np.asarray(compliance(joints))[:, :3, :3]
    fig = plt.figure(figsize=(8, 8))
    ax = fig.add_subplot(projection="3d")
    u, v = np.meshgrid(np.linspace(0, 2 * np.pi, 24), np.linspace(0, np.pi, 12))
    sphere = np.stack([np.cos(u) * np.sin(v), np.sin(u) * np.sin(v), np.cos(v)], -1)
    force = 0.3  # N: ellipsoid = displacements under all tip forces of this size
    for tip, c in zip(tips, translational):
        ellipsoid = (sphere @ (0.5 * (c + c.T)).T) * force + tip
        ax.plot_surface(*(ellipsoid * 1e3).transpose(2, 0, 1), alpha=0.35, color="tab:blue", linewidth=0)
    ax.scatter(*(tips * 1e3).T, color="k", s=4)
    ax.set_xlabel("x [mm]")
    ax.set_ylabel("y [mm]")
    ax.set_zlabel("z [mm]")
    ax.set_box_aspect(np.ptp(tips, axis=0) + 1e-3)
    ax.set_title(f"Tip displacement under any {force} N tip force (translational compliance)")
    fig.tight_layout()
    fig.savefig(args.out / "compliance.png", dpi=120)
    eigen = np.linalg.eigvalsh(0.5 * (translational + np.swapaxes(translational, 1, 2)))
    figures["compliance_mm_per_N"] = {"largest": float(eigen.max() * 1e3), "smallest": float(eigen.min() * 1e3)}
    (args.out / "figures.json").write_text(json.dumps(figures, indent=2))
    print(json.dumps(figures, indent=2))


if __name__ == "__main__":
    main()
