"""Step 2: 3D acquisition on the turntable — per-view preprocessing and merging.

Per view (:func:`preprocess_view`): crop cylinder about the turntable axis and table plane
removal (object frame), voxel downsampling, statistical outlier removal, normals toward the
camera. Merging (:class:`Merger`, streaming; :func:`merge_views`, batch): every view into the
camera frame at table angle 0 (``p_cam0 = object_to_camera @ Rz(-angle) @ inv(object_to_camera)
@ p_cam``), density homogenised by a voxel grid, DBSCAN keeps the module.
"""
from ._config import PreprocessConfig
from ._merge import Merger, MergeResult, looks_merged, merge_views, orient_merged_normals, preprocess_scan, view_gap
from ._preprocess import ViewResult, crop_mask, preprocess_view
from ._voxel import voxel_downsample

__all__ = ["PreprocessConfig", "preprocess_view", "crop_mask", "ViewResult", "Merger", "MergeResult",
           "merge_views", "preprocess_scan", "looks_merged", "orient_merged_normals", "voxel_downsample", "view_gap"]
