"""Both calibrations on the digital twin's calibration captures (batloc.sim), against its truth.

Issue 3's targets with the twin's noise: turntable axis direction error < 0.05°; eye-to-hand
rotation error < 0.1° and translation error < 0.5 mm. A reduced case (fewer captures, coarser
calibration stride than the default) keeps the test fast; the bench runs default cases.
"""
from __future__ import annotations

import numpy as np
import pytest

from batloc.calibration import calibrate_hand_eye, calibrate_turntable
from batloc.cli import main
from batloc.io import read_calibration, read_captures, write_captures
from batloc.transforms import apply, rotation_error_deg, translation_error

from _calib_synth import write_folder


@pytest.fixture(scope="module")
def twin(tmp_path_factory):
    from batloc.sim import SimConfig, simulate_case

    case = simulate_case(seed=5, config=SimConfig(stride=16, n_views=1, n_turntable_captures=4,
                                                  n_handeye_captures=6, calib_stride=4))
    root = tmp_path_factory.mktemp("twin")
    tt, he = case.turntable_captures, case.handeye_captures
    write_captures(root / "turntable", tt.board, tt.captures, angles_deg=tt.angles_deg)  # the library's writer
    write_folder(root / "handeye", he.board, he.captures, flange_to_robot=he.flange_to_robot)  # fast
    return case, root


def _corner_gap_mm(T_ours, T_twin, board) -> float:
    """Largest distance from a board corner placed by our pose to the nearest corner placed by
    the twin's: the two board frames differ by a symmetry of the grid (the twin's z leaves the
    printed face; ours enters it, and a board with cols + rows even has no colour-defined
    origin), so the corners are compared as sets."""
    from scipy.spatial import cKDTree

    Q = board.object_points()
    d, _ = cKDTree(apply(T_twin, Q)).query(apply(T_ours, Q))
    return float(d.max())


def test_turntable_on_the_twin(twin):
    case, root = twin
    sc = case.turntable_captures
    tt = calibrate_turntable(read_captures(root / "turntable"))
    O2C = sc.object_to_camera
    axis_err = np.degrees(np.arccos(np.clip(tt.axis_camera @ O2C[:3, 2], -1, 1)))
    assert axis_err < 0.05
    assert rotation_error_deg(tt.object_to_camera, O2C) < 0.05
    assert translation_error(tt.object_to_camera, O2C) < 0.3
    assert _corner_gap_mm(tt.board_to_object, sc.board_to_object, sc.board) < 0.3
    assert tt.residual_mm < 0.5


def test_hand_eye_on_the_twin_and_cli(twin, tmp_path):
    case, root = twin
    sc = case.handeye_captures
    he = calibrate_hand_eye(read_captures(root / "handeye"))
    C2R = sc.camera_to_robot
    assert rotation_error_deg(he.camera_to_robot, C2R) < 0.1
    assert translation_error(he.camera_to_robot, C2R) < 0.5
    assert _corner_gap_mm(he.board_to_flange, sc.board_to_flange, sc.board) < 0.5
    # both calibrations through the CLI into one file, compared with the twin's calibration
    out = tmp_path / "calibration.json"
    assert main(["calibrate", "turntable", str(root / "turntable"), "--out", str(out)]) == 0
    assert main(["calibrate", "hand-eye", str(root / "handeye"), "--calibration", str(out),
                 "--out", str(out)]) == 0
    cal = read_calibration(out)
    assert rotation_error_deg(cal.camera_to_robot, case.calibration.camera_to_robot) < 0.1
    assert translation_error(cal.object_to_camera, case.calibration.object_to_camera) < 0.3
