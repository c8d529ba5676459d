"""Measured-robot datasets: the COMET lab's tracked-tip recordings (NDI optical tracker, CSV, one file
per session). Public as `ctr_jax.datasets` (`load_comet_dataset`, `load_comet_session`, `CometSession`,
`comet_joints`); the solver core does not depend on it.

The format is that of `shared/datasets/comet-ctr-ndi/README.md` (WPI COMET lab,
CTR_Kinematic_Verification): no header, 20 consecutive rows (tracker frames) per commanded
configuration, each row

    gcode, rho1, rho2, rho3 [mm], theta1, theta2, theta3 [deg],
    tip status, tip x, y, z [mm], tip quaternion w, x, y, z, tip marker RMS [mm],
    home status, home x, y, z [mm], home quaternion w, x, y, z, home marker RMS [mm] [, trailing comma]

Tube 1 is the outer tube. Positions are in the tracker frame; the tip in the robot's home frame
(the frame of the base-mounted "home" tool) is `(T_home^-1 T_tip)[:3, 3]`. The recordings carry no
license: code takes their folder as an argument, and they are never copied into this repository.

**The lab's joint convention and ours.** In the lab's model the tube ends are flush at q = 0 with the
curvature planes aligned, the curved parts are placed by the relative translations rho_i - rho_1 and
the whole stack advances by rho_1. In ctr_jax's convention (beta_i <= 0 is the arc length of tube i's
proximal end, its distal end is at beta_i + L_i) this is: the distal end of tube i lies at arc length
`e + rho_i`, where e is the length of the robot exposed at q = 0, so

    beta_i = rho_i + e - L_i,        alpha_i = theta_i (counter-clockwise about the base z axis).

`comet_joints` applies it. The home tool's origin is not at the base, nor the tip tool's at the tip,
so a rigid registration robot frame -> home frame (per session) is part of any model comparison.
"""

from __future__ import annotations

import csv
import dataclasses
import re
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from ._joints import Joints
from ._robot import Robot
from ._rotation import nearest_rotation, quaternion_matrices_numpy

FRAMES_PER_CONFIGURATION = 20
ENABLED = "Enabled"
_NUM_COLUMNS = 25  # a trailing comma may add an empty 26th


@dataclasses.dataclass(frozen=True)
class CometSession:
    """One recording: the commanded joints (lab convention, SI) and the measured tip positions.

    Configurations with no frame in which both tools are `Enabled` are dropped (`skipped` lists their
    indices in the file, counting configurations from 0).

    **Fields** (K = configurations kept):
    - `name`: `"<folder>/<file stem>"`, e.g. `"3Tube_rotation/<date>_<time>"`.
    - `num_tubes`: 2 or 3 (2 when the inner tube is absent: the folder name starts with `2Tube`, or,
      for other names, rho3 = rho2 and theta3 = 0 in every configuration).
    - `rho` (K, 3) m: lab translations rho_1..3 (tube 1 = outer), as commanded.
    - `theta` (K, 3) rad: lab base rotations theta_1..3.
    - `tip_positions` (K, 3) m: tip tool origin in the home tool's frame, mean over the frames used.
    - `tip_spread` (K,) m: RMS distance of those frames' tip positions from their mean.
    - `tip_rotations` (K, 3, 3): orientation of the tip tool in the home tool's frame,
      R_home^T R_tip, the rotation nearest to the mean over the frames used (columns: the tip tool's
      axes in home-frame coordinates).
    - `num_frames` (K,) int: frames averaged (both tools `Enabled`).
    - `gcode`: (K,) the G-code line sent for each configuration.
    - `index` (K,) int: position of each kept configuration in the recorded sequence.
    - `skipped`: positions of the dropped configurations in that sequence.
    - `sequence_rho`, `sequence_theta` (K_all, 3): every commanded configuration in the recorded order,
      dropped ones included (the path the robot took, e.g. for continuation between equilibria).
    """

    name: str
    num_tubes: int
    rho: np.ndarray
    theta: np.ndarray
    tip_positions: np.ndarray
    tip_spread: np.ndarray
    tip_rotations: np.ndarray
    num_frames: np.ndarray
    gcode: tuple[str, ...]
    index: np.ndarray
    skipped: tuple[int, ...]
    sequence_rho: np.ndarray
    sequence_theta: np.ndarray

    @property
    def num_configurations(self) -> int:
        return int(self.rho.shape[0])

    def joints(self, robot: Robot, exposed_length: float) -> Joints:
        """This session's joints in ctr_jax's convention for `robot` (N = 2 or 3 tubes, outermost
        first); see `comet_joints`."""
        return comet_joints(self.rho[:, : robot.num_tubes], self.theta[:, : robot.num_tubes], robot,
                            exposed_length)


def comet_joints(rho, theta, robot: Robot, exposed_length: float) -> Joints:
    """Map the lab's joints to `ctr.Joints`: beta_i = rho_i + e - L_i, alpha_i = theta_i.

    **Arguments:**
    - `rho` (K, N) m, `theta` (K, N) rad: lab joints, tube 1 (outer) first.
    - `robot`: supplies the tube lengths L_i (m).
    - `exposed_length` e (m): arc length of the flush tube ends at q = 0 (the part of the robot in
      front of the actuation unit at q = 0). With e equal to the curved length every tube's curved part
      starts at s = 0 when q = 0.

    **Returns:** `Joints` with arrays (K, N).
    """
    rho = np.asarray(rho, float)
    theta = np.asarray(theta, float)
    if rho.shape != theta.shape or rho.ndim != 2 or rho.shape[1] != robot.num_tubes:
        raise ValueError(f"comet_joints: expected rho and theta of shape (K, {robot.num_tubes}), got "
                         f"{rho.shape} and {theta.shape}")
    lengths = np.asarray(robot.lengths)
    translation = rho + exposed_length - lengths[None, :]
    if np.any(translation > 0):
        raise ValueError("comet_joints: rho_i + exposed_length exceeds L_i (beta_i would be > 0) for "
                         f"some configuration (max beta {translation.max():.4g} m)")
    return Joints(jnp.asarray(translation), jnp.asarray(theta))


def _read_rows(path: Path) -> list[list[str]]:
    with open(path, newline="") as file:
        rows = [row for row in csv.reader(file) if row and any(cell.strip() for cell in row)]
    for number, row in enumerate(rows, start=1):
        if row and row[-1].strip() == "":
            row.pop()
        if len(row) != _NUM_COLUMNS:
            raise ValueError(f"{path}: row {number} has {len(row)} columns, expected {_NUM_COLUMNS}")
    if len(rows) % FRAMES_PER_CONFIGURATION:
        raise ValueError(f"{path}: {len(rows)} rows is not a multiple of {FRAMES_PER_CONFIGURATION} "
                         "(frames per configuration)")
    return rows


def load_comet_session(path, *, name: str | None = None) -> CometSession:
    """Read one session file (see the module docstring for the format).

    Every configuration's joints must be the same in its 20 rows. The tip is expressed in the home
    tool's frame frame by frame, p = R_home^T (p_tip - p_home), then averaged over the frames in which
    both tools are `Enabled`. mm -> m, deg -> rad.

    **Arguments:**
    - `path`: the CSV file.
    - `name`: the session's name (default `"<parent folder>/<file stem>"`).

    **Returns:** a `CometSession`.
    """
    path = Path(path)
    rows = _read_rows(path)
    name = f"{path.parent.name}/{path.stem}" if name is None else name
    joints_mm_deg = np.array([[float(v) for v in row[1:7]] for row in rows]).reshape(
        -1, FRAMES_PER_CONFIGURATION, 6)
    if np.any(joints_mm_deg != joints_mm_deg[:, :1]):
        bad = int(np.flatnonzero(np.any(joints_mm_deg != joints_mm_deg[:, :1], axis=(1, 2)))[0])
        raise ValueError(f"{path}: configuration {bad} (rows {20 * bad + 1}-{20 * bad + 20}) has rows "
                         "with different joint values")
    enabled = np.array([row[7].strip() == ENABLED and row[16].strip() == ENABLED for row in rows])
    tip = np.array([[float(v) for v in row[8:12]] + [float(v) for v in row[12:15]] for row in rows])
    home = np.array([[float(v) for v in row[17:20]] + [float(v) for v in row[20:24]] for row in rows])
    home_rotation = quaternion_matrices_numpy(home[:, 3:])
    relative = np.einsum("fji,fj->fi", home_rotation, tip[:, :3] - home[:, :3]) * 1e-3  # m, home frame
    relative = relative.reshape(-1, FRAMES_PER_CONFIGURATION, 3)
    enabled = enabled.reshape(-1, FRAMES_PER_CONFIGURATION)
    counts = enabled.sum(axis=1)
    keep = counts > 0
    safe_counts = np.maximum(counts, 1)[:, None]
    mean = np.where(enabled[..., None], relative, 0.0).sum(axis=1) / safe_counts
    spread = np.sqrt(np.where(enabled, np.sum((relative - mean[:, None]) ** 2, axis=-1), 0.0).sum(axis=1)
                     / safe_counts[:, 0])
    rotations = np.einsum("fji,fjk->fik", home_rotation, quaternion_matrices_numpy(tip[:, 3:]))
    rotations = np.where(enabled.reshape(-1)[:, None, None], rotations, 0.0)
    mean_rotation = nearest_rotation(rotations.reshape(-1, FRAMES_PER_CONFIGURATION, 3, 3).sum(axis=1))
    config = joints_mm_deg[:, 0]
    rho, theta = config[:, :3] * 1e-3, np.deg2rad(config[:, 3:])
    gcode = tuple(rows[FRAMES_PER_CONFIGURATION * k][0] for k in range(config.shape[0]))
    match = re.match(r"(\d)Tube", path.parent.name)
    if match:
        num_tubes = int(match.group(1))
    else:
        num_tubes = 2 if (np.all(config[:, 2] == config[:, 1]) and np.all(config[:, 5] == 0)) else 3
    return CometSession(
        name=name,
        num_tubes=num_tubes,
        rho=rho[keep],
        theta=theta[keep],
        tip_positions=mean[keep],
        tip_spread=spread[keep],
        tip_rotations=mean_rotation[keep],
        num_frames=counts[keep],
        gcode=tuple(g for g, k in zip(gcode, keep) if k),
        index=np.flatnonzero(keep),
        skipped=tuple(int(i) for i in np.flatnonzero(~keep)),
        sequence_rho=rho,
        sequence_theta=theta,
    )


def load_comet_dataset(folder) -> dict[str, CometSession]:
    """Every session under `folder` (`<folder>/<subfolder>/<session>.csv`), keyed by session name
    (`"<subfolder>/<stem>"`), sorted by name."""
    folder = Path(folder)
    paths = sorted(folder.glob("*/*.csv"))
    if not paths:
        raise FileNotFoundError(f"load_comet_dataset: no <subfolder>/<session>.csv files under {folder}")
    sessions = [load_comet_session(p) for p in paths]
    return {s.name: s for s in sessions}
