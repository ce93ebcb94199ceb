"""Configuration of the digital twin: the battery module's parametric spec and the simulation
settings (camera, noise, deformation, placement). All lengths in mm, angles in degrees.

Defaults live here and only here.
"""
from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

__all__ = ["ModuleSpec", "SimConfig"]

#: Overrides of :class:`ModuleSpec`'s (pouch) defaults for a prismatic-cell module.
_PRISMATIC = dict(
    kind="prismatic", n_cells=8, cell_thickness_mm=26.0, cell_width_mm=148.0, cell_height_mm=91.0,
    cell_gap_mm=1.5, cell_chamfer_mm=1.5, end_plate_thickness_mm=15.0, end_plate_margin_mm=5.0,
    strap_count=0, housing=True, terminal_offset_mm=48.0, terminal_width_mm=20.0,
    terminal_length_mm=6.0, terminal_thickness_mm=16.0, busbar_width_mm=28.0,
)

#: Overrides for a cylindrical-cell module: 8 rows ("cells" of the stack) of 8 21700 cells
#: (21 mm x 70 mm, axes along y) in a plastic holder, 23 mm row and column pitch, nickel strips.
_CYLINDRICAL = dict(
    kind="cylindrical", n_cells=8, cell_thickness_mm=23.0, cell_width_mm=8 * 23.0, cell_height_mm=70.0,
    cell_gap_mm=0.0, cell_chamfer_mm=0.0, end_plate_thickness_mm=10.0, end_plate_margin_mm=4.0,
    strap_count=0, housing=False, busbar_width_mm=8.0, busbar_thickness_mm=0.5,
    cells_per_row=8, cell_diameter_mm=21.0, tolerance_scale=0.2,
)


class ModuleSpec(BaseModel):
    """A parametric battery module (a stack of cells between two end plates).

    Canonical frame of the twin's CAD (docs/conventions.md; the exported CAD may be in another,
    see ``SimConfig.export_frame``): origin at the centre of the module's bottom face, +z along
    the cell stack, +x along the cell width, terminals/busbars on the +y side.
    Defaults are a 12-cell pouch module (300 x 100 mm footprint, 10 mm cells).

    ``kind="cylindrical"``: ``n_cells`` rows of ``cells_per_row`` round cells (axis along y,
    positive caps on +y) in a plastic holder; ``cell_thickness_mm`` is the row pitch along the
    stack, ``cell_width_mm / cells_per_row`` the column pitch, ``cell_height_mm`` the cell length,
    ``busbar_width_mm`` / ``busbar_thickness_mm`` the nickel strips' width and thickness.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    kind: Literal["pouch", "prismatic", "cylindrical"] = "pouch"
    n_cells: int = Field(12, ge=2, le=40)
    cell_thickness_mm: float = Field(10.0, gt=0)   # along z (the stack)
    cell_width_mm: float = Field(300.0, gt=0)      # along x
    cell_height_mm: float = Field(100.0, gt=0)     # along y (terminal side is +y)
    cell_gap_mm: float = Field(0.0, ge=0)          # spacer between cells (prismatic)
    cell_chamfer_mm: float = Field(1.2, ge=0)      # rounded/sealed cell edge: groove between cells
    end_plate_thickness_mm: float = Field(12.0, gt=0)
    end_plate_margin_mm: float = Field(4.0, ge=0)  # end plate overhang beyond the cells
    strap_count: int = Field(2, ge=0, le=4)        # steel straps per +-x side (pouch)
    strap_width_mm: float = 20.0
    strap_thickness_mm: float = 1.5
    housing: bool = False                          # side plates on +-x (prismatic)
    housing_thickness_mm: float = 2.0
    terminal_offset_mm: float = 75.0               # |x| of the cell terminals/tabs
    terminal_width_mm: float = 40.0                # along x
    terminal_length_mm: float = 12.0               # protrusion along +y
    terminal_thickness_mm: float = 2.0             # along z
    busbar_width_mm: float = 30.0
    busbar_thickness_mm: float = 2.0
    mesh_step_mm: float = Field(10.0, gt=0)        # tessellation step of the CAD mesh
    # cylindrical cells in a holder (kind="cylindrical" only)
    cells_per_row: int = Field(8, ge=1, le=30)     # cells along x in each row
    cell_diameter_mm: float = Field(21.0, gt=0)    # 21700 cells
    holder_thickness_mm: float = Field(8.0, gt=0)  # the holder's top and bottom plates (along y)
    cell_protrusion_mm: float = Field(1.0, ge=0)   # cell ends stand this far out of the holder
    tolerance_scale: float = Field(1.0, ge=0, le=1)  # stack tolerance = SimConfig's x this (rigid rows: 0.2)
    # a sense-line connector (BMS) on the top end plate, off centre, as real modules have: it tells
    # the two ends apart. Without it (default) a module of an odd number of cells looks the same
    # turned over (refused without --reference-up)
    connector: bool = False
    connector_size_mm: tuple[float, float, float] = (40.0, 22.0, 12.0)  # along x, y, z

    @model_validator(mode="after")
    def _cells_fit(self) -> ModuleSpec:
        if self.kind == "cylindrical":
            pitch_x = self.cell_width_mm / self.cells_per_row
            if min(pitch_x, self.cell_thickness_mm) <= self.cell_diameter_mm:
                raise ValueError(f"cylindrical cells of {self.cell_diameter_mm} mm do not fit a row pitch of "
                                 f"{self.cell_thickness_mm} mm / column pitch of {pitch_x:.2f} mm")
            if self.cell_height_mm <= 2 * (self.holder_thickness_mm + self.cell_protrusion_mm):
                raise ValueError("cylindrical cells shorter than the holder's two plates")
        return self

    @classmethod
    def pouch(cls, n_cells: int = 12, **kw) -> ModuleSpec:
        """A pouch-cell module (defaults: 12 cells, 300 x 100 x 10 mm)."""
        return cls(kind="pouch", n_cells=n_cells, **kw)

    @classmethod
    def prismatic(cls, n_cells: int = 8, **kw) -> ModuleSpec:
        """A prismatic-cell module (defaults: 8 cells of 148 x 91 x 26 mm, side housing plates)."""
        return cls(**{**_PRISMATIC, "n_cells": n_cells, **kw})

    @classmethod
    def cylindrical(cls, n_cells: int = 8, cells_per_row: int = 8, pitch_mm: float = 23.0, **kw) -> ModuleSpec:
        """A cylindrical-cell module: ``n_cells`` rows (the stack) of ``cells_per_row`` 21700 cells
        at ``pitch_mm`` row and column pitch in a plastic holder, nickel strips on the +y caps."""
        return cls(**{**_CYLINDRICAL, "n_cells": n_cells, "cells_per_row": cells_per_row,
                      "cell_thickness_mm": pitch_mm, "cell_width_mm": cells_per_row * pitch_mm, **kw})

    @classmethod
    def draw(cls, rng: np.random.Generator, kind: str | None = None,
             n_cells: int | None = None) -> ModuleSpec:
        """A module drawn from ``rng``: kind (if not given: pouch or prismatic), cell count and small
        size variations (cylindrical: rows, cells per row and pitch)."""
        k = kind or ("pouch" if rng.random() < 0.5 else "prismatic")
        j = lambda: float(rng.uniform(0.95, 1.05))  # noqa: E731 - +-5 % size variation
        if k == "pouch":
            n = int(n_cells or rng.integers(8, 15))
            return cls.pouch(n, cell_thickness_mm=round(10.0 * j(), 2),
                             cell_width_mm=round(300.0 * j(), 1), cell_height_mm=round(100.0 * j(), 1))
        if k == "prismatic":
            n = int(n_cells or rng.integers(6, 13))
            return cls.prismatic(n, cell_thickness_mm=round(26.0 * j(), 2),
                                 cell_width_mm=round(148.0 * j(), 1), cell_height_mm=round(91.0 * j(), 1))
        if k == "cylindrical":
            n = int(n_cells or rng.integers(6, 11))
            return cls.cylindrical(n, int(rng.integers(6, 11)), round(float(rng.uniform(22.5, 24.0)), 2))
        raise ValueError(f"unknown module kind {kind!r}; use 'pouch', 'prismatic' or 'cylindrical'")

    @property
    def stack_bottom_mm(self) -> float:
        return self.end_plate_thickness_mm

    @property
    def stack_length_mm(self) -> float:
        return self.n_cells * self.cell_thickness_mm + (self.n_cells - 1) * self.cell_gap_mm

    @property
    def height_mm(self) -> float:
        """Overall module height (undeformed), bottom face to top face."""
        return self.stack_length_mm + 2 * self.end_plate_thickness_mm


class SimConfig(BaseModel):
    """Settings of the simulated cell: camera, noise, deformation, placement, calibration scenes."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    # views
    n_views: int = Field(8, ge=1)
    stride: int = Field(3, ge=1)                     # camera pixel stride of the views
    # camera (Zivid-Two-like)
    image_width: int = 1944
    image_height: int = 1200
    focal_px: float = 1745.0                         # ~780 x 480 mm field of view at 700 mm
    working_distance_mm: float = 700.0               # camera centre to the module centre
    max_height_fraction: float = 0.47                # taller modules: the camera moves back
    elevation_deg: tuple[float, float] = (25.0, 35.0)  # drawn per seed
    camera_tilt_deg: float = 2.0                     # random mounting tilt of the optical axis
    # noise
    depth_noise_mm: float = Field(0.1, ge=0)         # sigma along the ray at normal incidence
    noise_max_factor: float = 4.0                    # sigma grows as 1/cos(incidence), capped
    dropout_start_deg: float = 70.0                  # incidence where returns start to drop
    dropout_end_deg: float = 85.0                    # incidence beyond which nothing returns
    flying_pixel_fraction: float = Field(0.01, ge=0, le=0.2)
    edge_jump_mm: float = 5.0                        # depth step that makes a depth edge
    # deformation
    thickness_tolerance: float = Field(0.15, ge=0, lt=0.9)
    swelling_bias: float = Field(0.3, ge=-1, le=1)   # mean thickness change, in units of the tolerance
    bulge_mm: tuple[float, float] = (0.8, 2.0)       # side-face bulge amplitude range
    # placement on the turntable
    yaw_deg: float | None = None                     # the module's yaw on the table (None: drawn uniformly)
    offset_mm: tuple[float, float] = (3.0, 20.0)     # module centre distance from the axis
    table_radius_mm: float = 700.0                   # large enough for ~185k returns a view
    table_thickness_mm: float = 20.0
    clamp: bool = True                               # False: no fixture at all, whatever ``fixture`` says
    clamp_post_radius_mm: float = 10.0
    clamp_clearance_mm: float = 15.0
    clamp_post_y_fraction: float = 0.3               # posts at y = +-fraction * cell height (in front of the straps)
    # the cell's variant (issue 12): CAD export frame, how the module lies, what holds it
    export_frame: Literal["canonical", "random"] = "canonical"  # random: CAD in a random rigid frame
    export_offset_mm: float = Field(500.0, ge=0)     # random export frame: origin up to this far away
    orientation: Literal["vertical", "horizontal"] = "vertical"  # horizontal: lies on its -y side face
    fixture: Literal["posts", "none", "base_block", "jaws", "pallet_jaws"] = "posts"
    connector: bool | None = None  # the module's ModuleSpec.connector, where given (None: the module's own)
    block_margin_mm: tuple[float, float] = (10.0, 30.0)   # base block beyond the module, each side
    block_height_mm: tuple[float, float] = (15.0, 40.0)
    jaw_thickness_mm: tuple[float, float] = (15.0, 25.0)  # along the gripping direction
    jaw_width_fraction: tuple[float, float] = (0.4, 0.8)  # of the gripped end plate's width
    jaw_height_fraction: tuple[float, float] = (0.4, 0.9)  # of the gripped end plate's vertical extent
    cell_axial_mm: float = Field(0.3, ge=0)          # cylindrical cells sit +- this deep in the holder
    # calibration scenes
    calibration_captures: bool = True
    calib_stride: int = Field(3, ge=1)
    n_turntable_captures: int = Field(8, ge=3)
    n_handeye_captures: int = Field(14, ge=3)
    # inner corners (cols, rows) of the board on the table; odd x even: no 180° symmetry
    turntable_board_corners: tuple[int, int] = (7, 4)
    turntable_board_square_mm: float = 32.0
    handeye_board_corners: tuple[int, int] = (9, 6)    # the board on the robot flange
    handeye_board_square_mm: float = 20.0
    board_thickness_mm: float = 3.0
    board_border_mm: float = 15.0                      # white margin around the squares
    handeye_distance_mm: tuple[float, float] = (380.0, 650.0)
    handeye_clearance_mm: float = 30.0               # board kept this far above the table top
    handeye_tilt_deg: tuple[float, float] = (10.0, 35.0)
