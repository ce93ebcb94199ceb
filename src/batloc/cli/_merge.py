"""``batloc merge --views DIR --calibration C.json --out MERGED.ply``: step 2."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer


def register(app: typer.Typer) -> None:
    @app.command("merge")
    def merge_cmd(
        views: Optional[Path] = typer.Option(None, "--views", help="Views folder with views.json (camera frame)."),
        scan: Optional[Path] = typer.Option(None, "--scan", help="Instead of --views: one cloud at table angle 0 "
                                            "(a capture, or views merged elsewhere) to filter."),
        calibration: Optional[Path] = typer.Option(None, "--calibration", help="Calibration JSON with "
                                                   "object_to_camera (needed for --views)."),
        out: Path = typer.Option(..., "--out", help="Merged cloud to write (.ply, .pcd or .xyz), camera frame "
                                 "at table angle 0, with normals."),
        voxel: Optional[float] = typer.Option(None, "--voxel", min=0.05, help="Voxel size in mm of the per-view "
                                              "downsampling and of the merge (default 1.0)."),
        quiet: bool = typer.Option(False, "--quiet", "-q", help="No summary."),
    ):
        """Preprocess the turntable views (crop, table, outliers, normals, voxel), merge them into the camera
        frame at table angle 0 and keep the module (DBSCAN)."""
        from ..acquisition import PreprocessConfig, merge_views, preprocess_scan
        from ..errors import InputError
        from ..io import CLOUD_EXTS, read_calibration, read_cloud, read_views, write_cloud

        if (views is None) == (scan is None):
            raise InputError(None, "give exactly one of --views DIR or --scan FILE")
        if out.suffix.lower() not in CLOUD_EXTS:
            raise InputError(out, f"unsupported output format {out.suffix!r}; use .ply, .pcd or .xyz")
        o2c = None
        if calibration is not None:
            o2c = read_calibration(calibration).object_to_camera
        if views is not None:
            if calibration is None:
                raise InputError(None, "--views needs --calibration C.json with object_to_camera")
            if o2c is None:
                raise InputError(calibration, "has no object_to_camera, which merging views needs "
                                 "(run `batloc calibrate turntable`)")
        cfg = PreprocessConfig() if voxel is None else PreprocessConfig(voxel_mm=voxel, merge_voxel_mm=voxel)
        if views is not None:
            res = merge_views(read_views(views), o2c, cfg)
        else:
            res = preprocess_scan(read_cloud(scan), o2c, cfg)
        write_cloud(out, res.cloud)
        if not quiet:
            t = res.timings_s
            typer.echo(f"wrote {out}: {res.n_points['module']:,} module points from {res.n_views} view(s), "
                       f"{res.n_points['raw']:,} raw; preprocessing {t['preprocessing']:.2f} s, merging "
                       f"{t['merging']:.2f} s", err=True)
