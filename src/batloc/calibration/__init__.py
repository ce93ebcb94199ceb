"""Calibrations: turntable axis (``object_to_camera``) and eye-to-hand (``camera_to_robot``).

Both work on a calibration captures folder (``../shared/SPEC.md``): organized xyz + rgb
captures of a checkerboard, with table angles or robot flange poses.
"""
from __future__ import annotations

from ._board import BoardDetection, detect_board
from ._config import BoardConfig, HandEyeConfig, TurntableConfig
from .handeye import HAND_EYE_METHODS, HandEyeCalibration, calibrate_hand_eye, fit_hand_eye
from .turntable import TurntableCalibration, calibrate_turntable, fit_turntable

__all__ = [
    "HAND_EYE_METHODS",
    "HandEyeCalibration",
    "calibrate_hand_eye",
    "fit_hand_eye",
    "BoardConfig",
    "BoardDetection",
    "HandEyeConfig",
    "TurntableConfig",
    "TurntableCalibration",
    "calibrate_turntable",
    "detect_board",
    "fit_turntable",
]
