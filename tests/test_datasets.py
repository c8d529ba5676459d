"""The COMET loader on the real recordings (skipped where ../shared/datasets/comet-ctr-ndi is absent):
counts checked against the files read here independently, row by row."""

import csv
import pathlib

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from ctr_jax.datasets import FRAMES_PER_CONFIGURATION, load_comet_dataset

DATA = pathlib.Path(__file__).resolve().parents[1].parent / "shared" / "datasets" / "comet-ctr-ndi"
pytestmark = pytest.mark.skipif(not DATA.is_dir(), reason="the comet-ctr-ndi dataset is not in ../shared/datasets")


def raw_rows(path):
    with open(path, newline="") as f:
        return [row for row in csv.reader(f) if row]


def test_real_recordings_load_with_every_configuration_accounted_for():
    sessions = load_comet_dataset(DATA)
    files = sorted(DATA.glob("*/*.csv"))
    assert len(sessions) == len(files) == 9
    widths = {f.relative_to(DATA).as_posix(): {len(r) for r in raw_rows(f)} for f in files}
    assert sorted(w for ws in widths.values() for w in ws).count(25) == 1  # one file has no trailing comma
    total = 0
    for path in files:
        rows = raw_rows(path)
        assert len(rows) % FRAMES_PER_CONFIGURATION == 0
        session = sessions[path.relative_to(DATA).with_suffix("").as_posix()]
        configurations = [rows[i:i + FRAMES_PER_CONFIGURATION] for i in range(0, len(rows), FRAMES_PER_CONFIGURATION)]
        total += len(configurations)
        # frames usable where both tools (columns 7 and 16) are Enabled; a configuration with none is skipped
        usable = [sum(r[7] == "Enabled" and r[16] == "Enabled" for r in c) for c in configurations]
        assert session.skipped == tuple(i for i, n in enumerate(usable) if n == 0)
        assert session.index.tolist() == [i for i, n in enumerate(usable) if n > 0]
        assert session.num_frames.tolist() == [n for n in usable if n > 0]
        assert session.sequence_rho.shape == (len(configurations), 3)
        assert session.num_tubes == (2 if path.parent.name.startswith("2Tube") else 3)
        # the commanded joints of the kept configurations, mm / deg in the file, SI here
        first = np.array([[float(x) for x in configurations[i][0][1:7]] for i in session.index.tolist()])
        np.testing.assert_allclose(session.rho, first[:, :3] * 1e-3)
        np.testing.assert_allclose(session.theta, np.deg2rad(first[:, 3:]))
        # tip in the home tool's frame, R_home^T (p_tip - p_home), mean over the usable frames (SciPy's
        # quaternions are scalar-last)
        tips = []
        for i in session.index.tolist():
            frames = [r for r in configurations[i] if r[7] == "Enabled" and r[16] == "Enabled"]
            values = np.array([[float(x) for x in r[8:15] + r[17:24]] for r in frames])
            home = Rotation.from_quat(values[:, [11, 12, 13, 10]])
            tips.append(home.inv().apply((values[:, 0:3] - values[:, 7:10]) * 1e-3).mean(axis=0))
        np.testing.assert_allclose(session.tip_positions, np.array(tips), atol=1e-12)
        np.testing.assert_allclose(np.einsum("kji,kjl->kil", session.tip_rotations, session.tip_rotations),
                                   np.broadcast_to(np.eye(3), session.tip_rotations.shape), atol=1e-12)
    assert total == 151
