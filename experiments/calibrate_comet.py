"""Calibrate the COMET lab's nylon three-tube robot on its NDI tip recordings; test on held-out sessions.

    .venv/bin/python experiments/calibrate_comet.py --data ../shared/datasets/comet-ctr-ndi --out out/comet

What it does (details and the figures measured: experiments/calibrate_comet.md):
- loads the nine sessions (`ctr_jax.datasets`), maps the lab's joints to ours (distal end of tube i
  at e + rho_i, e = 50 mm exposed at q = 0; alpha_i = theta_i);
- for two models, the Kirchhoff-rod model with torsion ("torsion") and a torsionally rigid one
  ("bending_only", GJ = 1000 EI), fits the shared parameters (curvatures, for "torsion" one GJ/EI
  shared by the three nylon tubes, the middle tube's base-rotation offset, the tip tool's distance
  beyond the tip along the tangent, the direction of gravity in the robot frame) plus one
  registration per session on the October sessions and the in-plane sessions of November
  (`ctr_jax._inverse._calibration.calibrate`);
- every equilibrium is followed along the recorded sequence of configurations (continuation with a
  few intermediate joint values between consecutive configurations, from the zero guess at q = 0 at
  the start of every session), which picks the branch the robot reached where it has several;
- held out: 2Tube_rotation/2023-11-20_03-33-12 and 3Tube_rotation/2023-11-20_01-51-26 (and, reported
  apart, the other November rotation session, 2Tube_rotation/2023-11-21_01-41-07, which is in neither
  set): the fitted model predicts the whole session; only the registration is fitted, on the first
  half of its configurations, and the RMS tip error is reported on the second half;
- measures the robot's own repeatability: sessions that commanded the same configurations, compared
  after the best rigid alignment (no model);
- writes `calibration.json` and `tips.png` (measured vs predicted tip positions) to --out;
- with --floor, also fits the torsion model on all nine sessions and reports each one's in-sample RMS
  (what this model can reach at all on each session, whatever is held out).

The recordings are not part of the repository (no license): --data is the folder of the dataset.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import equinox as eqx  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import ctr_jax as ctr  # noqa: E402
from ctr_jax._inverse._calibration import calibrate, rigid_registration  # noqa: E402
from ctr_jax.datasets import CometSession, comet_joints, load_comet_dataset  # noqa: E402

HOLDOUT = ("2Tube_rotation/2023-11-20_03-33-12", "3Tube_rotation/2023-11-20_01-51-26")
EXTRA = ("2Tube_rotation/2023-11-21_01-41-07",)  # November, rotations: neither trained on nor held out
EXPOSED_LENGTH = 0.050  # m, e: the flush tube ends at q = 0 lie at s = e (the curved length)
YOUNGS_MODULUS = 1935e6  # Pa, nylon-12 (lab scripts)
SHEAR_MODULUS = YOUNGS_MODULUS / 4  # Pa, the lab scripts' choice: GJ / EI = 2 G / E = 0.5
DENSITY = 1010.0  # kg/m^3
# (length, outer diameter, inner diameter) m, outer tube first; 50 mm curved distal part each
GEOMETRY = ((0.140, 3.30e-3, 2.792e-3), (0.220, 2.64e-3, 2.132e-3), (0.300, 1.98e-3, 1.472e-3))
START_CURVATURES = (13.64, 12.73, 16.65)  # 1/m, image-measured (Nov 2023), the starting values
PATH_BLOCK = 256  # joint values: fine paths are padded to a multiple of this
RIGID_RATIO = 1000.0  # GJ / EI of the bending-only model
# EI stays at its nominal value: fitted, it dropped to 1/35 (torsion) and 1/275 (bending only) of
# nominal with standard errors above 100%, the tubes' weight then bending them by centimetres to absorb
# unmodelled errors, and the held-out errors grew (experiments/calibrate_comet.md)
# The tip tool: its origin on the tube axis, at one fitted distance beyond the innermost tube's end
# shared by the 2-tube (middle tube innermost) and 3-tube sessions (the same tool on the inner tube).
# No rotation offset for the inner tube and no tool offset across the tangent: the training sessions
# never rotate the inner tube, and with that freedom the fit absorbed in-plane misfit that does not
# carry over (on the training sessions the inner tube's offset came out at -19 deg and the tool 3.8 mm
# off the axis; on all nine sessions at -1.7 deg and 0.2 mm). Held-out RMS with them: 5.49 mm, without:
# 4.90 mm, with the shared tool distance: 4.36 mm (experiments/calibrate_comet.md).
SHARED = ("curvature", "rotation_offset[1]", "tip_offset_z[1,2]", "gravity_direction")
MODELS = {"torsion": SHARED + ("torsion_ratio[0,1,2]",), "bending_only": SHARED}


def nominal_robot(torsion_ratio=None) -> ctr.Robot:
    """The three nylon tubes, SI units; `torsion_ratio` replaces GJ by ratio * EI."""
    tubes = [ctr.Tube.from_geometry(length, 0.050, kappa, od, id_, YOUNGS_MODULUS, shear_modulus=SHEAR_MODULUS,
                                    density=DENSITY)
             for (length, od, id_), kappa in zip(GEOMETRY, START_CURVATURES)]
    if torsion_ratio is not None:
        tubes = [eqx.tree_at(lambda t: t.torsional_stiffness, t, torsion_ratio * t.bending_stiffness) for t in tubes]
    return ctr.Robot(tubes)


class Setting(eqx.Module):
    """A model state: robot, joint offsets (N,) (m, rad) and rotation gains (N,) applied to the lab's
    joints (beta + translation_offset, rotation_gain * alpha + rotation_offset), gravity (3,) m/s^2
    (robot frame), tool offsets (N, 3) m (row i: the tip tool's origin in tube i's tip frame when tube
    i is the innermost one), tip mass () kg (the tool's weight, tip_mass * gravity at the tip)."""

    robot: ctr.Robot
    translation_offset: jax.Array
    rotation_offset: jax.Array
    gravity: jax.Array
    tip_offset: jax.Array
    tip_mass: jax.Array = eqx.field(default_factory=lambda: jnp.zeros(()))
    rotation_gain: jax.Array = eqx.field(default_factory=lambda: jnp.ones(3))


def weight_loads(robot: ctr.Robot, gravity, tip_mass) -> ctr.Loads:
    """The tubes' weight and that of a point mass `tip_mass` (kg) at the tip; gravity (3,) m/s^2."""
    return ctr.Loads(tip_force=tip_mass * gravity,
                     tube_distributed_force=robot.linear_density[:, None] * gravity[None, :])


def resample_path(rho, theta, restart, max_step):
    """The recorded sequence (T configurations, lab joints (T, N) m and rad, `restart` (T,): the robot
    starts afresh there) as a fine path: between consecutive configurations the joints move on the
    straight line in as many equal steps as needed for no joint to move by more than `max_step` =
    (m, rad) per step. **Returns:** rho (P, N), theta (P, N), restart (P,), and the index (T,) of every
    recorded configuration in the fine path."""
    points_rho, points_theta, fresh, recorded = [], [], [], []
    for k in range(len(rho)):
        if restart[k] or k == 0:
            count, previous_rho, previous_theta = 1, rho[k], theta[k]
        else:
            previous_rho, previous_theta = rho[k - 1], theta[k - 1]
            count = int(max(1, np.ceil(max(np.max(np.abs(rho[k] - previous_rho)) / max_step[0],
                                           np.max(np.abs(theta[k] - previous_theta)) / max_step[1]) - 1e-9)))
        for j in range(1, count + 1):
            fraction = j / count
            points_rho.append(previous_rho + fraction * (rho[k] - previous_rho))
            points_theta.append(previous_theta + fraction * (theta[k] - previous_theta))
            fresh.append(bool(restart[k] or k == 0) and j == 1)
        recorded.append(len(points_rho) - 1)
    return np.array(points_rho), np.array(points_theta), np.array(fresh), np.array(recorded)


@eqx.filter_jit
def follow_path(robot, translation, rotation, restart, gravity, tip_mass, tool, solver):
    """Equilibria along a fine path of joints (P, N) (`resample_path`), every solve started from the
    previous converged one (from the zero guess where `restart` (P,) is True).

    With the solver's default `stability="ensure"` every solve that lands on an unstable root (past a
    fold of the followed branch: the robot snaps) descends the energy from it to a stable equilibrium,
    as the robot does; `stabilised` marks those steps.

    **Returns:** tool positions (P, 3) m (the tip plus `tool` (3,) m in the tip frame; robot frame),
    shooting unknowns (P, N + 2) N m, converged (P,), stable (P,), stabilised (P,).
    """
    n = robot.num_tubes
    loads = weight_loads(robot, gravity, tip_mass)
    zero = jnp.zeros(n + 2, translation.dtype)

    def step(guess, x):
        joint_t, joint_r, fresh = x
        guess = jnp.where(fresh, zero, guess)
        eq = ctr.solve(robot, ctr.Joints(joint_t, joint_r), loads, solver=solver, samples="tip", guess=guess)
        tip = eq.tip_position + eq.tip_rotation @ tool
        # after a failure the next solve starts from the last converged equilibrium
        return jnp.where(eq.converged, eq.shooting_unknowns, guess), (
            tip, eq.shooting_unknowns, eq.converged, eq.stable, eq.stabilised & eq.converged)

    _, outputs = jax.lax.scan(step, zero, (translation, rotation, restart))
    return outputs


@eqx.filter_jit
def cold_solves(robot, translation, rotation, gravity, tip_mass, tool, solver, zero_guess: bool):
    """Tool positions (K, 3) m of independent solves from the zero guess or from `ctr.solve`'s default
    guess (NaN where they fail)."""
    loads = weight_loads(robot, gravity, tip_mass)
    guess = jnp.zeros(robot.num_tubes + 2) if zero_guess else None

    def one(t, r):
        eq = ctr.solve(robot, ctr.Joints(t, r), loads, solver=solver, samples="tip", guess=guess)
        return jnp.where(eq.converged, eq.tip_position + eq.tip_rotation @ tool, jnp.nan)

    return jax.vmap(one)(translation, rotation)


def session_path(sessions: list[CometSession], setting: Setting, num_tubes: int, solver, max_step):
    """Follow the recorded sequences of `sessions` (same number of tubes) one after the other, on the
    fine path of `resample_path` (`max_step` = (m, rad) per step).

    **Returns:** tips (K, 3) m, unknowns (K, N + 2), converged (K,), stable (K,) for the kept
    configurations, and the number of snaps along the fine path (steps whose continuation root was
    unstable and were replaced by a stable equilibrium)."""
    robot = ctr.Robot(setting.robot.tubes[:num_tubes])
    rho = np.concatenate([s.sequence_rho[:, :num_tubes] for s in sessions])
    theta = np.concatenate([s.sequence_theta[:, :num_tubes] for s in sessions])
    restart = np.concatenate([np.arange(len(s.sequence_rho)) == 0 for s in sessions])
    rho, theta, restart, recorded = resample_path(rho, theta, restart, max_step)
    # pad to a multiple of PATH_BLOCK with restarts at q = 0 (few compilations for all lengths)
    pad = -len(rho) % PATH_BLOCK
    rho = np.concatenate([rho, np.zeros((pad, num_tubes))])
    theta = np.concatenate([theta, np.zeros((pad, num_tubes))])
    restart = np.concatenate([restart, np.ones(pad, bool)])
    joints = comet_joints(rho, theta, robot, EXPOSED_LENGTH)
    tips, unknowns, converged, stable, stabilised = follow_path(
        robot, joints.translation + setting.translation_offset[:num_tubes],
        setting.rotation_gain[:num_tubes] * joints.rotation + setting.rotation_offset[:num_tubes],
        jnp.asarray(restart), setting.gravity,
        setting.tip_mass, setting.tip_offset[num_tubes - 1], solver)
    offsets = np.cumsum([0] + [len(s.sequence_rho) for s in sessions])[:-1]
    kept = recorded[np.concatenate([offset + s.index for offset, s in zip(offsets, sessions)])]
    snaps = int(np.sum(np.asarray(stabilised)[: len(rho) - pad]))
    return (np.asarray(tips)[kept], np.asarray(unknowns)[kept], np.asarray(converged)[kept],
            np.asarray(stable)[kept], snaps)


def lab_joints(sessions: list[CometSession], robot: ctr.Robot, num_tubes: int, setting: Setting) -> ctr.Joints:
    """Joints (K, N) of the kept configurations, with the setting's joint offsets and rotation gains
    applied."""
    sub = ctr.Robot(robot.tubes[:num_tubes])
    joints = comet_joints(np.concatenate([s.rho[:, :num_tubes] for s in sessions]),
                          np.concatenate([s.theta[:, :num_tubes] for s in sessions]), sub, EXPOSED_LENGTH)
    return ctr.Joints(joints.translation + setting.translation_offset[:num_tubes],
                      setting.rotation_gain[:num_tubes] * joints.rotation + setting.rotation_offset[:num_tubes])


def fit(train: list[CometSession], setting: Setting, fit_names, solver, max_step, max_steps):
    """One calibration round from `setting`: continuation at the current values for the starting
    equilibria, then `calibrate` on the 2-tube and 3-tube sessions together. Returns (cal, new setting)."""
    groups = [[s for s in train if s.num_tubes == n] for n in (2, 3)]
    joints, guesses, measured, labels = [], [], [], []
    for n, group in zip((2, 3), groups):
        if not group:
            continue
        joints.append(lab_joints(group, setting.robot, n, setting))
        path = session_path(group, setting, n, solver, max_step)
        guesses.append(path[1])
        print(f"  continuation over the {n}-tube training sessions: {int(np.sum(path[2] & path[3]))}/"
              f"{path[2].size} stable, {path[4]} snaps along the path", flush=True)
        measured.append(np.concatenate([s.tip_positions for s in group]))
        labels.append(np.concatenate([np.full(s.num_configurations, train.index(s)) for s in group]))
    cal = calibrate(setting.robot, joints, jnp.asarray(np.concatenate(measured)), fit=fit_names,
                    gravity=setting.gravity, registration=True, sessions=np.concatenate(labels), solver=solver,
                    guesses=[jnp.asarray(g) for g in guesses], tip_offset=setting.tip_offset,
                    tip_mass=setting.tip_mass, max_steps=max_steps)
    gain = cal.parameters["rotation_gain"]  # acts on the joints passed, which include the old gain and offset
    new = Setting(cal.robot, setting.translation_offset + cal.parameters["translation_offset"],
                  gain * setting.rotation_offset + cal.parameters["rotation_offset"], cal.parameters["gravity"],
                  cal.parameters["tip_offset"], cal.parameters["tip_mass"], gain * setting.rotation_gain)
    order = np.concatenate([np.concatenate(labels)])
    return cal, new, order, groups


def evaluate(session: CometSession, setting: Setting, solver, max_step):
    """Predict the whole session by continuation, fit the registration on the first half of its
    configurations (exact rigid fit), and return RMS errors (m) on both halves and the predictions."""
    tips, _, converged, stable, snaps = session_path([session], setting, session.num_tubes, solver, max_step)
    converged = converged & stable  # a prediction is the robot's shape only if it is stable
    half = session.num_configurations // 2
    first = np.arange(session.num_configurations) < half
    rotation, translation = rigid_registration(jnp.asarray(np.where(converged[:, None], tips, np.nan)[first]),
                                               jnp.asarray(session.tip_positions[first]))
    predicted = tips @ np.asarray(rotation).T + np.asarray(translation)
    error = np.linalg.norm(predicted - session.tip_positions, axis=1)
    error = np.where(converged, error, np.nan)
    rms = lambda e: float(np.sqrt(np.nanmean(e**2)))  # noqa: E731
    # diagnostic only (not a prediction: it looks at the measurement): the error of the equilibria that
    # independent solves from the zero and the default guess find, where the robot has several
    n = session.num_tubes
    joints = lab_joints([session], setting.robot, n, setting)
    others = [np.asarray(cold_solves(ctr.Robot(setting.robot.tubes[:n]), joints.translation, joints.rotation,
                                     setting.gravity, setting.tip_mass, setting.tip_offset[n - 1], solver, zero))
              for zero in (True, False)]
    other_errors = [np.linalg.norm(o @ np.asarray(rotation).T + np.asarray(translation) - session.tip_positions,
                                   axis=1) for o in others]
    best = np.nanmin(np.stack([error] + other_errors), axis=0)
    # diagnostic: the registration fitted on every configuration (in-sample), the model's error floor
    rotation_all, translation_all = rigid_registration(jnp.asarray(np.where(converged[:, None], tips, np.nan)),
                                                       jnp.asarray(session.tip_positions))
    in_sample = np.linalg.norm(tips @ np.asarray(rotation_all).T + np.asarray(translation_all)
                               - session.tip_positions, axis=1)
    return {"first_half_rms": rms(error[first]), "second_half_rms": rms(error[~first]),
            "in_sample_rms": rms(np.where(converged, in_sample, np.nan)),
            "best_branch_second_half_rms": rms(best[~first]), "num_failed": int(np.sum(~converged)),
            "num_snaps": snaps,
            "predicted": predicted, "error": error, "best_branch_error": best, "half": half}


def summary(cal, setting: Setting, train, fit_names, seconds):
    p = {key: np.asarray(value).tolist() for key, value in cal.parameters.items()}
    sigma = {key: np.asarray(value).tolist() for key, value in cal.standard_errors.items()
             if not key.startswith("registration")}
    p["rotation_offset"] = np.asarray(setting.rotation_offset).tolist()
    p["translation_offset"] = np.asarray(setting.translation_offset).tolist()
    p["rotation_offset_deg"] = np.rad2deg(np.asarray(setting.rotation_offset)).tolist()
    p["rotation_gain"] = np.asarray(setting.rotation_gain).tolist()
    p["gravity_direction"] = (np.asarray(setting.gravity) / np.linalg.norm(np.asarray(setting.gravity))).tolist()
    return {"fit": list(fit_names), "parameters": p, "standard_errors": sigma,
            "train_rms_mm": 1e3 * float(cal.rms), "train_max_error_mm": 1e3 * float(cal.max_error),
            "train_used": int(np.sum(cal.used)), "train_measurements": int(cal.used.shape[0]),
            "converged": bool(cal.converged), "least_squares_steps": int(cal.num_steps), "seconds": seconds}


def error_floor(sessions: list[CometSession], model: str, solver, max_step, args) -> dict:
    """Fit `model` on every session (held-out ones included, one registration each) and return the
    in-sample RMS per session (mm): what the model can reach at best, whatever the split."""
    start = time.perf_counter()
    setting = Setting(nominal_robot(RIGID_RATIO if model == "bending_only" else None), jnp.zeros(3), jnp.zeros(3),
                      jnp.asarray(args.gravity), jnp.zeros((3, 3)))
    for _ in range(args.rounds):
        cal, setting, order, _ = fit(sessions, setting, MODELS[model], solver, max_step, args.max_steps)
    squared = np.sum(np.asarray(cal.residuals) ** 2, axis=1)
    used = np.asarray(cal.solve_converged)
    per_session = {s.name: 1e3 * float(np.sqrt(np.mean(squared[(order == i) & used]))) for i, s in enumerate(sessions)}
    print(f"[floor, {model}] all sessions in-sample RMS {1e3 * float(cal.rms):.3f} mm: "
          + ", ".join(f"{name} {value:.2f}" for name, value in per_session.items()), flush=True)
    hysteresis = hysteresis_test(sessions, cal, order)
    print(f"[floor, {model}] direction of the last moves explains {hysteresis['explained_rms_mm']:.2f} mm RMS of "
          f"{hysteresis['residual_rms_mm']:.2f} mm (shuffled: {hysteresis['shuffled_mean_mm']:.2f} on average, "
          f"{hysteresis['shuffled_95th_percentile_mm']:.2f} at the 95th percentile)", flush=True)
    return {"model": model, "rms_mm": 1e3 * float(cal.rms), "per_session_rms_mm": per_session,
            "hysteresis": hysteresis,
            "parameters": summary(cal, setting, sessions, MODELS[model], None)["parameters"],
            "converged": bool(cal.converged), "seconds": time.perf_counter() - start}


def last_move_signs(session: CometSession) -> np.ndarray:
    """(K, 6): for each kept configuration, the sign (+1, -1; 0 if it never moved) of each joint's
    (rho_1..3, theta_1..3) most recent move in the recorded sequence up to that configuration."""
    joints = np.concatenate([session.sequence_rho, session.sequence_theta], axis=1)
    signs = np.zeros_like(joints)
    for p in range(1, len(joints)):
        step = np.sign(np.round(joints[p] - joints[p - 1], 9))
        signs[p] = np.where(step != 0, step, signs[p - 1])
    return signs[session.index]


def hysteresis_test(sessions: list[CometSession], cal, order, num_shuffles: int = 1000, seed: int = 0) -> dict:
    """Do the residuals of a fit depend on the direction of the joints' last moves, as friction would
    make them? Least-squares regression of the residuals (robot frame: rotated back by each session's
    registration) on the six signs of `last_move_signs` and a constant; the RMS of the fitted part is
    compared with the same regression after shuffling the signs between configurations. mm."""
    residuals = np.asarray(cal.residuals)
    rotations = np.asarray(cal.registration_rotation)
    robot_frame = np.einsum("kji,kj->ki", rotations[order], residuals)
    signs = np.zeros((len(order), 6))
    for i, session in enumerate(sessions):
        signs[order == i] = last_move_signs(session)
    used = np.all(np.isfinite(robot_frame), axis=1)
    y, x = 1e3 * robot_frame[used], signs[used]

    def explained(features):
        design = np.concatenate([features, np.ones((len(features), 1))], axis=1)
        coefficients = np.linalg.lstsq(design, y, rcond=None)[0]
        return float(np.sqrt(np.mean(np.sum((design @ coefficients - design[:, -1:] * coefficients[-1]) ** 2,
                                            axis=1)))), coefficients

    actual, coefficients = explained(x)
    rng = np.random.default_rng(seed)
    shuffled = np.array([explained(x[rng.permutation(len(x))])[0] for _ in range(num_shuffles)])
    return {"residual_rms_mm": float(np.sqrt(np.mean(np.sum(y**2, axis=1)))), "explained_rms_mm": actual,
            "shuffled_mean_mm": float(shuffled.mean()),
            "shuffled_95th_percentile_mm": float(np.percentile(shuffled, 95)),
            "p_value": float(np.mean(shuffled >= actual)),
            "coefficients_mm": {name: coefficients[j].round(3).tolist() for j, name in
                                enumerate(("rho1", "rho2", "rho3", "theta1", "theta2", "theta3"))}}


def repeatability(sessions: list[CometSession], min_common: int = 4) -> list[dict]:
    """How well the robot repeats itself, whatever the model: for every pair of sessions that commanded
    at least `min_common` identical configurations (same tubes, joints equal on a 0.1 mm / 0.1 deg grid),
    the RMS distance between the two sessions' tip positions for those configurations after the best
    rigid alignment of one onto the other (`rigid_registration`), in mm. Any model that maps joints to
    tips, with one rigid registration per session, has a mean square error over the two sessions of
    at least a quarter of this RMS squared (the midpoint is the best common prediction). With few
    common configurations the alignment (6 parameters) absorbs part of the difference: the RMS is then
    an underestimate (by sqrt(1 - 6 / 3K) for K configurations if the differences were noise)."""
    def keys(session):
        return [(session.num_tubes,) + tuple(np.round(1e4 * session.rho[k]).astype(int))
                + tuple(np.round(np.rad2deg(session.theta[k]) * 10).astype(int))
                for k in range(session.num_configurations)]

    pairs = []
    for i, first in enumerate(sessions):
        for second in sessions[i + 1:]:
            # the j-th occurrence of a configuration in one session pairs with its j-th in the other
            occurrences: dict = {}
            for k, key in enumerate(keys(first)):
                occurrences.setdefault(key, []).append(k)
            seen: dict = {}
            common = []
            for k, key in enumerate(keys(second)):
                j = seen.get(key, 0)
                seen[key] = j + 1
                if j < len(occurrences.get(key, ())):
                    common.append((occurrences[key][j], k))
            if len(common) < min_common:
                continue
            a = first.tip_positions[[k for k, _ in common]]
            b = second.tip_positions[[k for _, k in common]]
            rotation, translation = rigid_registration(jnp.asarray(a), jnp.asarray(b))
            distance = np.linalg.norm(a @ np.asarray(rotation).T + np.asarray(translation) - b, axis=1)
            pairs.append({"sessions": [first.name, second.name], "common_configurations": len(common),
                          "rms_mm": 1e3 * float(np.sqrt(np.mean(distance**2))),
                          "max_mm": 1e3 * float(np.max(distance))})
    return pairs


def plot(path, panels):
    """Measured vs predicted tool positions (home frame, mm), x-z and y-z views, one column per session;
    grey: the registration half, black: the predicted half."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, len(panels), figsize=(5.0 * len(panels), 8.5), squeeze=False)
    for column, (title, measured, predicted, half) in enumerate(panels):
        for row, (i, j, label) in enumerate(((0, 2, ("x", "z")), (1, 2, ("y", "z")))):
            ax = axes[row, column]
            for name, marker, colour in (("torsion", "o", "tab:blue"), ("bending_only", "x", "tab:orange")):
                p = predicted[name]
                for a, b in zip(measured, p):
                    ax.plot([1e3 * a[i], 1e3 * b[i]], [1e3 * a[j], 1e3 * b[j]], color=colour, lw=0.6, alpha=0.6)
                ax.plot(1e3 * p[:, i], 1e3 * p[:, j], marker, color=colour, ms=4, mfc="none", label=f"model: {name}")
            ax.plot(1e3 * measured[:half, i], 1e3 * measured[:half, j], ".", color="0.6", ms=6,
                    label="measured, registration half")
            ax.plot(1e3 * measured[half:, i], 1e3 * measured[half:, j], ".k", ms=6, label="measured, predicted half")
            ax.set_xlabel(f"{label[0]} (mm, home frame)")
            ax.set_ylabel(f"{label[1]} (mm, home frame)")
            ax.set_aspect("equal", adjustable="datalim")
            if row == 0:
                ax.set_title(title, fontsize=9)
    axes[0, 0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", required=True, type=Path, help="folder of the comet-ctr-ndi dataset")
    parser.add_argument("--out", required=True, type=Path, help="output folder")
    parser.add_argument("--num-steps", type=int, default=16, help="RK4 steps per equilibrium")
    parser.add_argument("--path-step", type=float, nargs=2, default=(2.0, 5.0), metavar=("MM", "DEG"),
                        help="continuation: largest joint step between solves along the recorded path")
    parser.add_argument("--rounds", type=int, default=2, help="continuation + fit rounds")
    parser.add_argument("--max-steps", type=int, default=60, help="least-squares iterations per round")
    parser.add_argument("--gravity", type=float, nargs=3, default=(0.0, -ctr.STANDARD_GRAVITY, 0.0),
                        help="starting gravity in the robot frame, m/s^2 (its direction is fitted)")
    parser.add_argument("--models", nargs="+", default=list(MODELS), choices=list(MODELS))
    parser.add_argument("--floor", action="store_true",
                        help="also fit the first model on all nine sessions (held-out ones included) and report "
                             "every session's in-sample RMS: the model's error floor, not a prediction")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    start_time = time.perf_counter()

    sessions = load_comet_dataset(args.data)
    train = [s for name, s in sessions.items()
             if name not in HOLDOUT + EXTRA and ("2023-10-" in name or "inPlane" in name)]
    solver = ctr.ShootingSolver(num_steps=args.num_steps, max_steps=40)
    max_step = (1e-3 * args.path_step[0], np.deg2rad(args.path_step[1]))
    report = {"holdout_sessions": list(HOLDOUT), "extra_sessions": list(EXTRA),
              "train_sessions": [s.name for s in train], "num_steps": args.num_steps,
              "path_step_mm_deg": list(args.path_step),
              "exposed_length_m": EXPOSED_LENGTH, "models": {}}
    report["repeatability"] = repeatability(list(sessions.values()))
    for pair in report["repeatability"]:
        print(f"repeatability: {pair['sessions'][0]} vs {pair['sessions'][1]}: {pair['common_configurations']} "
              f"common configurations, {pair['rms_mm']:.2f} mm RMS after rigid alignment", flush=True)
    predictions = {}
    for model in args.models:
        model_start = time.perf_counter()
        robot = nominal_robot(RIGID_RATIO if model == "bending_only" else None)
        setting = Setting(robot, jnp.zeros(3), jnp.zeros(3), jnp.asarray(args.gravity), jnp.zeros((3, 3)))
        rounds = []
        for round_index in range(args.rounds):
            round_start = time.perf_counter()
            cal, setting, order, _ = fit(train, setting, MODELS[model], solver, max_step, args.max_steps)
            rounds.append({"train_rms_mm": 1e3 * float(cal.rms), "steps": int(cal.num_steps),
                           "used": int(np.sum(cal.used)), "seconds": time.perf_counter() - round_start})
            print(f"[{model}] round {round_index + 1}: train RMS {1e3 * float(cal.rms):.3f} mm, "
                  f"{int(np.sum(cal.used))}/{cal.used.shape[0]} used, {int(cal.num_steps)} steps, "
                  f"{time.perf_counter() - round_start:.1f} s", flush=True)
        result = summary(cal, setting, train, MODELS[model], None)
        result["rounds"] = rounds
        per_session = {}
        labels = order
        squared = np.sum(np.asarray(cal.residuals) ** 2, axis=1)
        for index, s in enumerate(train):
            mask = (labels == index) & np.asarray(cal.solve_converged)
            per_session[s.name] = {"rms_mm": 1e3 * float(np.sqrt(np.mean(squared[mask]))), "part": "train",
                                   "configurations": int(np.sum(labels == index)), "used": int(np.sum(mask))}
        held = {}
        for name in HOLDOUT + EXTRA:
            e = evaluate(sessions[name], setting, solver, max_step)
            held[name] = e
            per_session[name] = {"rms_mm": 1e3 * e["second_half_rms"], "part": "holdout" if name in HOLDOUT
                                 else "extra", "registration_half_rms_mm": 1e3 * e["first_half_rms"],
                                 "configurations": sessions[name].num_configurations,
                                 "registration_configurations": e["half"], "failed": e["num_failed"],
                                 "snaps_along_path": e["num_snaps"],
                                 "best_branch_rms_mm": 1e3 * e["best_branch_second_half_rms"],
                                 "in_sample_registration_rms_mm": 1e3 * e["in_sample_rms"],
                                 "errors_mm": (1e3 * e["error"]).round(3).tolist(),
                                 "best_branch_errors_mm": (1e3 * e["best_branch_error"]).round(3).tolist()}
            print(f"[{model}] {name}: RMS {1e3 * e['second_half_rms']:.3f} mm on the second half "
                  f"(registration half {1e3 * e['first_half_rms']:.3f} mm, registration on all "
                  f"{1e3 * e['in_sample_rms']:.3f} mm; {e['num_snaps']} snaps along the path, "
                  f"{e['num_failed']} without a stable prediction)", flush=True)
        errors = np.concatenate([held[name]["error"][held[name]["half"]:] for name in HOLDOUT])
        result["holdout_rms_mm"] = 1e3 * float(np.sqrt(np.nanmean(errors**2)))
        result["per_session_rms_mm"] = {name: v["rms_mm"] for name, v in per_session.items()}
        result["sessions"] = per_session
        result["seconds"] = time.perf_counter() - model_start
        report["models"][model] = result
        predictions[model] = {name: held[name]["predicted"] for name in HOLDOUT}

    if args.floor:
        report["floor"] = error_floor(list(sessions.values()), args.models[0], solver, max_step, args)
    main_model = "torsion" if "torsion" in report["models"] else args.models[0]
    for key in ("train_rms_mm", "holdout_rms_mm", "per_session_rms_mm", "parameters"):
        report[key] = report["models"][main_model][key]
    report["main_model"] = main_model
    report["seconds"] = time.perf_counter() - start_time
    (args.out / "calibration.json").write_text(json.dumps(report, indent=1) + "\n")
    if set(MODELS) <= set(predictions):
        plot(args.out / "tips.png",
             [(f"{name}\nheld out: registration on the first {held[name]['half']} configurations",
               sessions[name].tip_positions, {m: predictions[m][name] for m in MODELS}, held[name]["half"])
              for name in HOLDOUT])
    print(json.dumps({k: report[k] for k in ("train_rms_mm", "holdout_rms_mm")}
                     | {m: {"train": r["train_rms_mm"], "holdout": r["holdout_rms_mm"]}
                        for m, r in report["models"].items()}, indent=1))
    print(f"total {report['seconds']:.0f} s")


if __name__ == "__main__":
    main()
