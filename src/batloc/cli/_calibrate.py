"""``batloc calibrate turntable|hand-eye|uncertainty``: the two calibrations from captures folders,
and the uncertainty's coefficients from the cell's own cases with measured truth."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

HELP = ("Calibrate the turntable axis or the eye-to-hand camera pose from checkerboard captures, "
        "or the uncertainty from cases with measured truth.")


def uncertainty_toml(cfg, report: dict, source: Path) -> str:
    """The ``[uncertainty]`` table of a config TOML (``batloc localize --config``), with a comment
    saying where it comes from."""
    se = {k: ("" if report[f"{k}_se_mm"] is None else f"  # +- {report[f'{k}_se_mm']:.3f} (1 sigma)")
          for k in ("floor", "visibility")}
    return (f"# batloc calibrate uncertainty: maximum-likelihood fit on {report['n_points']} points "
            f"from {report['n_cases']} cases in {source}\n"
            "[uncertainty]\n"
            f"posterior_scale = {cfg.posterior_scale!r}\n"
            f"floor_mm = {round(cfg.floor_mm, 4)!r}{se['floor']}\n"
            f"visibility_mm = {round(cfg.visibility_mm, 4)!r}{se['visibility']}\n")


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

    @calib.command("uncertainty")
    def uncertainty(
        cases_dir: Path = typer.Argument(..., help="Folder with one subfolder per case: result.json (a "
                                         "localize result) and truth.csv (id,robot_x,robot_y,robot_z, mm)."),
        out: Path = typer.Option(..., "--out", help="Config TOML to write (its uncertainty table; "
                                 "for localize --config)."),
    ):
        """Refit floor_mm and visibility_mm of sigma_mm on the cell's own cases (maximum likelihood)."""
        import numpy as np

        from ..io import write_text_atomic
        from ..uncertainty import COVERAGE_K, calibrated_sigma, coverage, fit_uncertainty, read_truth_cases

        tc = read_truth_cases(cases_dir)
        cfg, rep = fit_uncertainty(tc.errors_mm, tc.sigma_posterior_mm, tc.seen_points, cases=tc.case,
                                   extra_sigma_mm=tc.contact_sigma_mm)
        after = np.hypot(calibrated_sigma(tc.sigma_posterior_mm, tc.seen_points, cfg), tc.contact_sigma_mm)
        write_text_atomic(out, uncertainty_toml(cfg, rep, cases_dir))
        skipped = f" ({len(tc.skipped)} skipped: {'; '.join(f'{c}: {w}' for c, w in tc.skipped)})" \
            if tc.skipped else ""
        typer.echo(f"uncertainty: {rep['n_points']} points from {rep['n_cases']} cases{skipped}; "
                   f"median error {np.median(tc.errors_mm):.2f} mm, max {tc.errors_mm.max():.2f} mm")
        typer.echo(f"fit: floor {cfg.floor_mm:.3f} mm, visibility {cfg.visibility_mm:.3f} mm "
                   f"(posterior scale {cfg.posterior_scale:g})")
        typer.echo(f"within {COVERAGE_K} sigma: before {coverage(tc.errors_mm, tc.sigma_mm):.3f} "
                   f"(the results' sigma_mm), after {coverage(tc.errors_mm, after):.3f} (a Maxwell law: 0.95); "
                   f"wrote {out}")
        if cfg.floor_mm < 1e-3 and cfg.visibility_mm < 1e-3:
            typer.echo("note: the posterior alone already covers these errors; the reported sigma is never "
                       "set below it (posterior_scale 1)")

    app.add_typer(calib, name="calibrate")
