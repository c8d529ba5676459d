"""Write the synthetic recordings in the COMET lab's NDI CSV format used by tests/test_calibration.py.

Generated from the ctr_jax model (not copied from any recording): a nylon three-tube robot with known
precurvatures (truth.json), under gravity, registered to the home-tool frame by a known rigid transform,
tip positions with 0.1 mm Gaussian noise per configuration plus 0.02 mm per frame, 20 frames per
configuration, rotations within +/-45 deg (equilibria solved from the zero guess, 96 RK4 steps).
Configurations listed as out of volume have the tip tool's status `PartiallyOutOfVolume` in every
frame. Re-run from the repository root to regenerate:

    .venv/bin/python tests/data/comet_synthetic/make_synthetic.py
"""

import json
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import ctr_jax as ctr  # noqa: E402
from ctr_jax.datasets import comet_joints  # noqa: E402

HERE = Path(__file__).parent
CURVATURES = (13.6, 12.7, 16.7)  # 1/m, the truth
EXPOSED_LENGTH = 0.05  # m, flush tube ends at q = 0
GRAVITY = (0.0, -9.80665, 0.0)  # m/s^2, robot frame
NOISE = 1e-4  # m per coordinate and configuration
FRAME_NOISE = 2e-5  # m per coordinate and frame


def robot(curvatures=CURVATURES) -> ctr.Robot:
    """Nylon tubes of the COMET geometry (E = 1935 MPa, G = E/4, 1010 kg/m^3), curved over 50 mm."""
    geometry = ((0.140, 3.30e-3, 2.792e-3), (0.220, 2.64e-3, 2.132e-3), (0.300, 1.98e-3, 1.472e-3))
    return ctr.Robot([ctr.Tube.from_geometry(length, 0.05, kappa, od, id_, 1935e6, shear_modulus=1935e6 / 4,
                                             density=1010.0)
                      for (length, od, id_), kappa in zip(geometry, curvatures)])


def quaternion(matrix):
    """(w, x, y, z) of a rotation matrix (w >= 0)."""
    w = np.sqrt(max(1e-12, 1 + np.trace(matrix))) / 2
    x = (matrix[2, 1] - matrix[1, 2]) / (4 * w)
    y = (matrix[0, 2] - matrix[2, 0]) / (4 * w)
    z = (matrix[1, 0] - matrix[0, 1]) / (4 * w)
    q = np.array([w, x, y, z])
    return q / np.linalg.norm(q)


def random_rotation(rng):
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def session(rng, num_configurations, num_tubes, registration, out_of_volume):
    """Rows of one session and its truth (tips in the home frame before frame noise, m).

    Configuration 0 is q = 0; the others are random, kept when every tube twists by less than 1 rad
    (away from the torsional instability of these soft tubes, where the equilibrium is not unique).
    """
    candidates = 3 * num_configurations
    rho = np.zeros((candidates, 3))
    theta = np.zeros((candidates, 3))
    rho[1:, 0] = rng.integers(0, 41, candidates - 1)
    rho[1:, 1] = rho[1:, 0] + rng.integers(0, 41, candidates - 1)
    theta[1:, 0] = rng.integers(-45, 46, candidates - 1)
    theta[1:, 1] = rng.integers(-45, 46, candidates - 1)
    if num_tubes == 3:
        rho[1:, 2] = rho[1:, 1] + rng.integers(0, 41, candidates - 1)
        theta[1:, 2] = rng.integers(-45, 46, candidates - 1)
    else:
        rho[:, 2] = rho[:, 1]
    model = ctr.Robot(robot().tubes[:num_tubes])
    joints = comet_joints(rho[:, :num_tubes] * 1e-3, np.deg2rad(theta[:, :num_tubes]), model, EXPOSED_LENGTH)
    loads = ctr.Loads(tube_distributed_force=ctr.gravity_force(model, jnp.asarray(GRAVITY)))
    # from the zero guess: ctr.solve's default (torsionally rigid) guess lands on wound-up, far-off
    # equilibria for these soft tubes with long transmissions
    solver = ctr.ShootingSolver(num_steps=96)
    eqs = jax.jit(jax.vmap(lambda j: ctr.solve(model, j, loads, solver=solver, samples="tip",
                                               guess=jnp.zeros(num_tubes + 2))))(joints)
    good = np.asarray(eqs.converged) & (np.max(np.abs(np.asarray(eqs.tube_twist)), axis=1) < 1.0)
    chosen = np.flatnonzero(good)[:num_configurations]
    assert chosen[0] == 0 and len(chosen) == num_configurations
    rho, theta = rho[chosen], theta[chosen]
    model_tips = np.asarray(eqs.tip_position)[chosen]
    rotation, translation = registration
    tips = model_tips @ rotation.T + translation + rng.normal(0, NOISE, (num_configurations, 3))
    home_rotation, home_position = random_rotation(rng), rng.uniform(-0.2, 0.2, 3) + [0, 0, -1.3]
    rows = []
    for k in range(num_configurations):
        tip_rotation = random_rotation(rng)
        gcode = (f"G0 X{int(rho[k, 0] * 16)} Y{int(rho[k, 1] * 16)} Z{int(rho[k, 2] * 16)} "
                 f"A{int(theta[k, 0])} B{int(theta[k, 1])} C{int(theta[k, 2])}\\n")
        for _ in range(20):
            tip = tips[k] + rng.normal(0, FRAME_NOISE, 3)
            tip_tracker = home_rotation @ tip + home_position
            status = "PartiallyOutOfVolume" if k in out_of_volume else "Enabled"
            row = ([gcode] + [f"{v:g}" for v in rho[k]] + [f"{v:g}" for v in theta[k]]
                   + [status] + [f"{1e3 * v:8.3f}" for v in tip_tracker]
                   + [f"{v:10.7f}" for v in quaternion(tip_rotation)] + [f"{rng.uniform(0.17, 0.35):.6f}"]
                   + ["Enabled"] + [f"{1e3 * v:8.3f}" for v in home_position]
                   + [f"{v:10.7f}" for v in quaternion(home_rotation)] + [f"{rng.uniform(0.17, 0.35):.6f}", ""])
            rows.append(",".join(row))
    keep = [k for k in range(num_configurations) if k not in out_of_volume]
    return rows, {"tip_positions": tips[keep].tolist(), "rho": (rho[keep] * 1e-3).tolist(),
                  "theta": np.deg2rad(theta[keep]).tolist(), "skipped": sorted(out_of_volume)}


def main():
    rng = np.random.default_rng(20231120)
    truth = {"curvatures": CURVATURES, "exposed_length": EXPOSED_LENGTH, "gravity": GRAVITY, "noise": NOISE,
             "frame_noise": FRAME_NOISE, "sessions": {}}
    specs = {"3Tube_rotation/2000-01-01_00-00-00": (82, 3, (7, 30)),
             "2Tube_rotation/2000-01-02_00-00-00": (4, 2, (2,))}
    for name, (count, num_tubes, out_of_volume) in specs.items():
        angle = rng.uniform(-0.5, 0.5, 3)
        registration = (np.asarray(ctr_rotation(angle)), np.array([0.02, 0.003, -0.004]) + rng.normal(0, 0.002, 3))
        rows, info = session(rng, count, num_tubes, registration, out_of_volume)
        path = HERE / f"{name}.csv"
        path.parent.mkdir(exist_ok=True)
        path.write_text("\n".join(rows) + "\n")
        info["registration_rotation"] = registration[0].tolist()
        info["registration_translation"] = registration[1].tolist()
        truth["sessions"][name] = info
    (HERE / "truth.json").write_text(json.dumps(truth, indent=1) + "\n")


def ctr_rotation(w):
    """exp(hat(w))."""
    w = np.asarray(w, float)
    angle = np.linalg.norm(w)
    k = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]]) / angle
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


if __name__ == "__main__":
    main()
