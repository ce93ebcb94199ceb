"""``batloc calibrate turntable|hand-eye``: the two calibrations from captures folders."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

HELP = "Calibrate the turntable axis or the eye-to-hand camera pose from checkerboard captures."


def register(app: typer.Typer) -> None:
    calib = typer.Typer(name="calibrate", help=HELP, no_args_is_help=True)

    @calib.command("turntable")
    def turntable(
        captures_dir: Path = typer.Argument(..., help="Captures folder with captures.json "
                                            "(board lying on the table, angles_deg)."),
        out: Path = typer.Option(..., "--out", help="Calibration JSON to write (object_to_camera)."),
        calibration: Optional[Path] = typer.Option(
            None, "--calibration", help="Existing calibration JSON whose other keys are kept."),
        skip_undetected: bool = typer.Option(
            False, "--skip-undetected", help="Drop captures where the board is not found "
            "(instead of refusing the folder)."),
    ):
        """Turntable axis -> object_to_camera (the contract's object frame)."""
        from ..calibration import TurntableConfig, calibrate_turntable
        from ..io import Calibration, read_captures, write_calibration

        caps = read_captures(captures_dir)
        tt = calibrate_turntable(caps, config=TurntableConfig(skip_undetected=skip_undetected))
        write_calibration(out, Calibration(object_to_camera=tt.object_to_camera,
                                           extra={"turntable_calibration": tt.summary()}),
                          merge_into=calibration)
        skipped = f" ({len(tt.skipped)} skipped: no board)" if tt.skipped else ""
        typer.echo(f"turntable: {tt.n_used} captures{skipped}, RMS residual {tt.residual_mm:.3f} mm, "
                   f"axis ±{tt.axis_std_deg:.4f}°; wrote {out}")

    @calib.command("hand-eye")
    def hand_eye(
        captures_dir: Path = typer.Argument(..., help="Captures folder with captures.json "
                                            "(board on the robot flange, flange_to_robot)."),
        out: Path = typer.Option(..., "--out", help="Calibration JSON to write (camera_to_robot)."),
        calibration: Optional[Path] = typer.Option(
            None, "--calibration", help="Existing calibration JSON (e.g. the turntable's) to merge "
            "into: its other keys are kept."),
        method: str = typer.Option("all", "--method", help="all, tsai, park, horaud, andreff or "
                                   "daniilidis (the closed-form seed of the refinement)."),
        no_refine: bool = typer.Option(False, "--no-refine", help="Skip the non-linear refinement."),
        skip_undetected: bool = typer.Option(
            False, "--skip-undetected", help="Drop captures where the board is not found "
            "(instead of refusing the folder)."),
    ):
        """Eye-to-hand (camera fixed, board on the flange) -> camera_to_robot."""
        from ..calibration import HandEyeConfig, calibrate_hand_eye
        from ..io import Calibration, read_captures, write_calibration

        caps = read_captures(captures_dir)
        he = calibrate_hand_eye(caps, method=method, refine=not no_refine,
                                config=HandEyeConfig(skip_undetected=skip_undetected))
        write_calibration(out, Calibration(camera_to_robot=he.camera_to_robot,
                                           extra={"hand_eye_calibration": he.summary()}),
                          merge_into=calibration)
        skipped = f" ({len(he.skipped)} skipped: no board)" if he.skipped else ""
        typer.echo(f"hand-eye: {he.n_used} poses{skipped}, seed {he.method}, RMS residual {he.rms_mm:.3f} mm, "
                   f"max rotation residual {float(he.residual_rot_deg.max()):.3f}°; wrote {out}")

    app.add_typer(calib, name="calibrate")
