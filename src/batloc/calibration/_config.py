"""Configuration of the calibrations (pydantic v2, frozen; all defaults live here).

Lengths in mm, angles in degrees, image distances in pixels.
"""
from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

__all__ = ["BoardConfig", "TurntableConfig", "HandEyeConfig"]


class BoardConfig(BaseModel):
    """How a checkerboard is found in an organized capture and its pose fitted.

    Attributes
    ----------
    lift : {"plane", "bilinear"}
        How a sub-pixel image corner is lifted to 3D. ``"plane"``: the corner's camera ray
        (from a pinhole model fitted to the organized cloud, or interpolated from the
        neighbours' rays where no pinhole fits) is cut with a plane fitted to the valid
        points in a window around the corner; ``"bilinear"``: bilinear interpolation of the
        valid neighbouring xyz (noisier: no averaging of the depth noise).
    plane_window_px : int
        Half-size of the window for the local plane (pixels of the capture).
    pinhole_max_rms_px : float
        The pinhole model is used for the rays only where it reprojects the capture's points
        with at most this RMS; otherwise rays are interpolated.
    outlier_floor_mm : float
        A lifted corner is rejected when its distance to the fitted board exceeds
        ``max(outlier_floor_mm, outlier_sigmas * robust sigma)``.
    outlier_sigmas : float
    min_inlier_fraction : float
        A capture whose corners are fewer than this fraction inliers is refused.
    subpix_max_win_px : int
        Upper bound of the ``cornerSubPix`` half window (it is also limited to 40 % of the
        corner spacing).
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    lift: Literal["plane", "bilinear"] = "plane"
    plane_window_px: int = Field(4, ge=1, le=50)
    pinhole_max_rms_px: float = Field(0.5, gt=0)
    outlier_floor_mm: float = Field(1.0, gt=0)
    outlier_sigmas: float = Field(5.0, gt=0)
    min_inlier_fraction: float = Field(0.6, gt=0, le=1)
    subpix_max_win_px: int = Field(11, ge=2)


class TurntableConfig(BaseModel):
    """Turntable (axis) calibration.

    Attributes
    ----------
    min_captures : int
        At least this many distinct table angles.
    min_span_deg : float
        The angles must span at least this much (a short arc gives a poorly defined axis).
    max_angle_mismatch_deg : float
        A capture whose board rotated by more than this away from what ``angles_deg`` says is
        refused (naming the file).
    max_rms_mm : float
        Reject the calibration when the joint fit's RMS corner residual exceeds this.
    max_capture_rms_mm : float
        Reject when one capture's RMS residual exceeds this (names the file).
    max_tilt_deg : float
        Reject when the board plane is tilted from the axis' normal plane by more than this
        (the board must lie flat on the table).
    skip_undetected : bool
        Drop captures where the board is not found (listed in the result's ``skipped``)
        instead of refusing the folder; at least ``min_captures`` must remain.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    board: BoardConfig = BoardConfig()
    min_captures: int = Field(3, ge=3)
    min_span_deg: float = Field(20.0, gt=0)
    max_angle_mismatch_deg: float = Field(3.0, gt=0)
    max_rms_mm: float = Field(1.0, gt=0)
    max_capture_rms_mm: float = Field(2.0, gt=0)
    max_tilt_deg: float = Field(5.0, gt=0)
    skip_undetected: bool = False


class HandEyeConfig(BaseModel):
    """Eye-to-hand calibration (camera fixed, board on the robot flange).

    Attributes
    ----------
    min_poses : int
    min_rotation_deg : float
        Relative robot motions must rotate by at least this much to count for the spread.
    min_axis_spread_deg : float
        At least two relative motions whose rotation axes differ by this much are needed
        (AX = XB is degenerate for rotations about one axis).
    max_rms_mm : float
        Reject when the RMS 3D corner residual over all poses exceeds this.
    max_rot_residual_deg : float
        Reject when one pose's rotation residual exceeds this.
    max_pose_rms_mm : float
        Reject when one pose's RMS corner residual exceeds this (names the file).
    skip_undetected : bool
        Drop captures where the board is not found (listed in the result's ``skipped``)
        instead of refusing the folder; the remaining poses must still spread.
    refine_on : {"poses", "corners"}
        What the non-linear refinement minimises: ``"poses"`` (default) the per-pose rotation
        and board-centre translation discrepancies of ``X B_k = F_k Y``, each weighted by its
        own RMS (robust to robot pose errors); ``"corners"`` the 3D corner residuals in the
        camera frame (optimal only when the robot poses are exact).
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    board: BoardConfig = BoardConfig()
    min_poses: int = Field(3, ge=3)
    min_rotation_deg: float = Field(5.0, gt=0)
    min_axis_spread_deg: float = Field(10.0, gt=0)
    max_rms_mm: float = Field(2.0, gt=0)
    max_rot_residual_deg: float = Field(1.0, gt=0)
    max_pose_rms_mm: float = Field(3.0, gt=0)
    skip_undetected: bool = False
    refine_on: Literal["poses", "corners"] = "poses"
