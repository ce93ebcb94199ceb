"""``batloc localize``: the whole pipeline, per ../shared/SPEC.md."""
from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import Optional

import typer


class Stages(str, Enum):
    rigid = "rigid"
    full = "full"


def register(app: typer.Typer) -> None:
    @app.command("localize")
    def localize_cmd(
        reference: Path = typer.Option(..., "--reference", help="CAD mesh (.stl/.obj/.ply) or reference scan cloud."),
        points: Path = typer.Option(..., "--points", help="Support points CSV (id,x,y,z[,nx,ny,nz][,path]), reference frame."),
        scan: Optional[Path] = typer.Option(None, "--scan", help="One camera-frame cloud at table angle 0."),
        views: Optional[Path] = typer.Option(None, "--views", help="Views folder with views.json."),
        calibration: Optional[Path] = typer.Option(None, "--calibration", help="Calibration JSON."),
        fixture: Optional[Path] = typer.Option(None, "--fixture", help="Fixture mesh (base block, clamp jaws, posts), "
                                               "object frame, as it is during the captures."),
        reference_up: Optional[str] = typer.Option(None, "--reference-up", help="X,Y,Z: the reference direction "
                                                   "that points up on the table (default: found)."),
        preset: Optional[str] = typer.Option(None, "--preset", help="A (fast), B (compromise, default), C (accurate)."),
        config: Optional[Path] = typer.Option(None, "--config", help="TOML file overriding any parameter."),
        stages: Optional[Stages] = typer.Option(None, "--stages", help="rigid: coarse only; full: coarse + non-rigid."),
        table_angle: float = typer.Option(0.0, "--table-angle", help="Table angle (deg) for the robot frame."),
        only: Optional[str] = typer.Option(None, "--only", help="IDS_OR_PATHS: register finely only around these "
                                           "support points (comma-separated ids; path:NAME for a milling path; "
                                           "id:NAME for an id that starts with 'path:'); only they are in the result."),
        out: Path = typer.Option(..., "--out", help="Result JSON."),
        csv: Optional[Path] = typer.Option(None, "--csv", help="Also write the points as CSV."),
        poses: Optional[Path] = typer.Option(None, "--poses", help="Also write one tool pose per ok point, robot "
                                             "frame (id,x,y,z,qw,qx,qy,qz,sigma_mm,status; docs/engagement.md)."),
        report: Optional[Path] = typer.Option(None, "--report", help="Write an HTML + PNG report into this folder."),
        deformed_mesh: Optional[Path] = typer.Option(None, "--deformed-mesh", help="Also write the reference mesh "
                                                     "carried by the fitted deformation (.ply/.stl/.obj), robot frame "
                                                     "(camera frame without camera_to_robot); a mesh reference only."),
        cache: Optional[Path] = typer.Option(None, "--cache", help="Reference cache folder (default ~/.cache/batloc)."),
        quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress or tables."),
    ):
        """Locate the support points on a scanned module and give them in the robot frame.

        Exit codes: 0 every point ok, 4 partial (some points uncertain or unseen), 3 rejected, 2 bad input."""
        from ._runner import run_localize

        code = run_localize(reference=reference, points=points, scan=scan, views=views, calibration=calibration,
                            preset=preset, config=config, stages=None if stages is None else stages.value,
                            table_angle=table_angle, out=out, csv=csv, poses=poses, report=report, cache=cache, quiet=quiet,
                            fixture=fixture, reference_up=reference_up, deformed_mesh=deformed_mesh, only=only)
        raise typer.Exit(code)
