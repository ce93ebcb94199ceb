"""The acquisition configuration: every default of step 2 lives here."""
from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

__all__ = ["PreprocessConfig"]


class PreprocessConfig(BaseModel):
    """Per-view preprocessing and merging of turntable captures (all lengths in mm).

    The crop volume is a cylinder about the turntable axis in the object frame
    (``crop_radius_mm``, ``crop_z_max_mm``); the table top is the object frame's z = 0 plane,
    refined per view by a robust plane fit to the points near it, and every point closer to it
    than ``table_margin_mm`` (or below it) is removed.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    # coarse segmentation (object frame)
    crop_radius_mm: float = Field(200.0, gt=0, description="crop cylinder radius about the turntable axis "
                                  "(mm; the twin's largest modules reach ~181 mm off the axis)")
    crop_z_max_mm: float = Field(500.0, gt=0, description="crop height above the table top (mm; the twin's "
                                 "tallest modules reach ~390 mm)")
    table_margin_mm: float = Field(1.5, ge=0, description="points this close to the table plane are table (mm)")
    refine_table: bool = Field(True, description="refit the table plane to the points within table_band_mm")
    table_band_mm: float = Field(4.0, gt=0, description="band about z = 0 used to refit the table plane (mm)")
    table_max_spread_mm: float = Field(
        0.75, gt=0, description="the refit keeps z = 0 when the band's points spread more than this (mm) about "
        "their plane (robust sigma): no table there, only the module's lower walls (a segmented scan)")
    # order of the per-view filters
    order: Literal["downsample_first", "filter_first"] = Field(
        "downsample_first",
        description="downsample_first: crop, voxel, outlier removal + normals (fast); filter_first: crop, "
        "outlier removal + normals on the full-resolution points, then voxel (slow, for comparison)")
    voxel_mm: float = Field(1.0, gt=0, description="per-view voxel size (mm; points and normals averaged per voxel)")
    # statistical outlier removal and normals (one neighbour search)
    sor_neighbors: int = Field(10, ge=2, le=64, description="k of the k-NN mean distance (count)")
    sor_std_ratio: float = Field(2.0, gt=0, description="remove points whose k-NN mean distance exceeds "
                                 "mean + sor_std_ratio * std (standard deviations)")
    max_view_angle_deg: float = Field(
        90.0, gt=0, le=90, description="remove points whose normal is more than this from the line of sight "
        "(degrees; flying-pixel veils at depth edges); 90 disables")
    neighbor_cell_factor: float = Field(2.5, gt=0, description="neighbour search cell = factor x the larger of "
                                        "voxel_mm and the view's median point spacing (ratio)")
    # a scan merged elsewhere (`batloc localize --scan`): orienting its normals outward
    scan_view_angles_deg: tuple[float, ...] = Field(
        (0.0, 45.0, 90.0, 135.0, 180.0, 225.0, 270.0, 315.0),
        description="table angles (degrees) the merged scan's views were taken at (their camera centres decide "
        "the normals' sign where one side clearly faces the cameras more)")
    scan_orient_margin: float = Field(
        0.5, ge=0, le=2, description="a normal faces the cameras when its best cosine to a view centre beats "
        "the flipped normal's by this much (cosine); otherwise it points away from the turntable axis")
    scan_orient_vote_k: int = Field(16, ge=2, le=64, description="neighbours in the local vote on the sign (count)")
    scan_orient_vote_rounds: int = Field(3, ge=0, description="rounds of the local vote (count; 0: none)")
    # merging
    merge_voxel_mm: float = Field(1.0, gt=0, description="voxel size that homogenises the merged density (mm)")
    dbscan_voxel_mm: float = Field(3.0, gt=0, description="DBSCAN runs on voxel centroids of this size (mm); "
                                   "labels are carried back to every point")
    dbscan_eps_mm: float = Field(6.0, gt=0, description="DBSCAN neighbourhood radius (mm)")
    dbscan_min_points: int = Field(4, ge=1, description="DBSCAN core point threshold (count of neighbours within eps)")
    keep_min_fraction: float = Field(
        1.0, gt=0, le=1.0,
        description="keep the largest cluster and every cluster at least this fraction of its size "
        "(fraction; 1.0: the largest only)")

    @model_validator(mode="after")
    def _check(self):
        if self.dbscan_eps_mm < self.dbscan_voxel_mm:
            raise ValueError("dbscan_eps_mm must be at least dbscan_voxel_mm")
        return self
