"""``batloc simulate OUT``: write a simulated case in the contract's layout."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer


def register(app: typer.Typer) -> None:
    @app.command("simulate")
    def simulate(
        out: Path = typer.Argument(..., help="Output folder (created; files in it are replaced)."),
        seed: int = typer.Option(0, "--seed", help="Random seed: the same seed gives the same case."),
        kind: Optional[str] = typer.Option(None, "--kind", help="Module kind: pouch, prismatic or cylindrical "
                                                                "(default: pouch or prismatic, from the seed)."),
        cells: Optional[int] = typer.Option(None, "--cells", min=2, max=40, help="Number of cells (default: from the seed)."),
        stride: int = typer.Option(3, "--stride", min=1, help="Camera pixel stride of the views (1: 1944x1200)."),
        views: int = typer.Option(8, "--views", min=1, help="Number of turntable views, equally spaced."),
        calib_stride: int = typer.Option(3, "--calib-stride", min=1, help="Pixel stride of the calibration captures."),
        calibration_captures: bool = typer.Option(True, "--calibration-captures/--no-calibration-captures",
                                                  help="Also simulate the turntable and hand-eye calibration captures."),
        tolerance: float = typer.Option(0.15, "--tolerance", min=0.0, max=0.5, help="Cell thickness tolerance (0.15 = +-15 %)."),
        flying: float = typer.Option(0.01, "--flying-pixels", min=0.0, max=0.2, help="Fraction of flying pixels per view."),
        noise: float = typer.Option(0.1, "--noise", min=0.0, help="Depth noise sigma along the ray (mm) at normal incidence."),
        frame: str = typer.Option("canonical", "--frame", help="CAD export frame: canonical (origin at the bottom face's "
                                                              "centre, +z the stack) or random (a random rigid frame)."),
        orientation: str = typer.Option("vertical", "--orientation", help="Stack axis: vertical or horizontal "
                                                                         "(the module lies on a long side face)."),
        fixture: str = typer.Option("posts", "--fixture", help="What holds the module: posts (clear), none, base_block, "
                                                              "jaws (in contact with an end plate) or pallet_jaws."),
    ):
        """Simulate a deformed battery module on the turntable and write a full case with ground truth."""
        import time

        from ..errors import InputError
        from ..sim import SimConfig, simulate_case, write_case
        from ..sim._variants import EXPORT_FRAMES, FIXTURES, KINDS, ORIENTATIONS

        for flag, value, allowed in (("--kind", kind, KINDS), ("--frame", frame, EXPORT_FRAMES),
                                     ("--orientation", orientation, ORIENTATIONS), ("--fixture", fixture, FIXTURES)):
            if value is not None and value not in allowed:
                raise InputError(None, f"{flag} must be one of {', '.join(allowed)}, not {value!r}")
        t0 = time.perf_counter()
        cfg = SimConfig(stride=stride, n_views=views, calib_stride=calib_stride,
                        calibration_captures=calibration_captures, thickness_tolerance=tolerance,
                        flying_pixel_fraction=flying, depth_noise_mm=noise, export_frame=frame,
                        orientation=orientation, fixture=fixture)
        case = simulate_case(seed, None, cfg, kind=kind, n_cells=cells)
        write_case(case, out)
        n_vis = int(case.truth.visible.sum())
        variant = "" if (frame, orientation, fixture) == ("canonical", "vertical", "posts") else \
            f" ({orientation}, fixture {fixture}, {frame} CAD frame)"
        typer.echo(f"wrote {out}: seed {seed}, {case.module.kind} module of {case.module.n_cells} cells{variant}, "
                   f"{len(case.views)} views, {len(case.scan):,} scan points, {len(case.points)} support points "
                   f"({n_vis} visible), stack {case.deformation.stack_length_change_mm:+.2f} mm, "
                   f"{time.perf_counter() - t0:.1f} s")
