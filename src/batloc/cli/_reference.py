"""``batloc reference MESH --out REF.ply``: step 1, the reference cloud of a module type."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer


def register(app: typer.Typer) -> None:
    @app.command("reference")
    def reference_cmd(
        source: Path = typer.Argument(..., help="CAD mesh (.stl/.obj/.ply with faces) or a scan of a good module "
                                      "(.ply/.pcd/.xyz, camera frame)."),
        out: Path = typer.Option(..., "--out", help="Reference cloud to write (.ply, .pcd or .xyz)."),
        spacing: Optional[float] = typer.Option(None, "--spacing", min=0.05,
                                                help="Point spacing in mm (default: ReferenceConfig's, 1.0)."),
        cache: Optional[Path] = typer.Option(None, "--cache", help="Cache folder: a second call with the same mesh "
                                             "and settings reads the cached cloud."),
        calibration: Optional[Path] = typer.Option(None, "--calibration", help="For a scan: calibration JSON whose "
                                                   "object_to_camera sets the crop volume and the table plane."),
        quiet: bool = typer.Option(False, "--quiet", "-q", help="No summary line."),
    ):
        """Sample a CAD mesh into the reference cloud a camera would see (outward normals), or filter a
        scan of a good module with the acquisition's preprocessing."""
        import time

        from ..errors import InputError
        from ..io import CLOUD_EXTS, read_calibration, write_cloud
        from ..reference import ReferenceConfig, build_reference

        if out.suffix.lower() not in CLOUD_EXTS:
            raise InputError(out, f"unsupported output format {out.suffix!r}; use .ply, .pcd or .xyz")
        cfg = ReferenceConfig() if spacing is None else ReferenceConfig(spacing_mm=spacing)
        o2c = None
        if calibration is not None:
            o2c = read_calibration(calibration).object_to_camera
            if o2c is None:
                raise InputError(calibration, "has no object_to_camera (run `batloc calibrate turntable`)")
        t0 = time.perf_counter()
        ref = build_reference(source, cfg, cache_dir=cache, object_to_camera=o2c)
        write_cloud(out, ref)
        if not quiet:
            typer.echo(f"wrote {out}: {len(ref):,} reference points with outward normals "
                       f"({time.perf_counter() - t0:.2f} s)", err=True)
