"""Configuration of the digital twin: the battery module's parametric spec and the simulation
settings (camera, noise, deformation, placement). All lengths in mm, angles in degrees.

Defaults live here and only here.
"""
from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

__all__ = ["ModuleSpec", "SimConfig"]

#: Overrides of :class:`ModuleSpec`'s (pouch) defaults for a prismatic-cell module.
_PRISMATIC = dict(
    kind="prismatic", n_cells=8, cell_thickness_mm=26.0, cell_width_mm=148.0, cell_height_mm=91.0,
    cell_gap_mm=1.5, cell_chamfer_mm=1.5, end_plate_thickness_mm=15.0, end_plate_margin_mm=5.0,
    strap_count=0, housing=True, terminal_offset_mm=48.0, terminal_width_mm=20.0,
    terminal_length_mm=6.0, terminal_thickness_mm=16.0, busbar_width_mm=28.0,
)


class ModuleSpec(BaseModel):
    """A parametric battery module (stack of cells standing vertical on the turntable).

    Reference frame (docs/conventions.md): origin at the centre of the module's bottom face, +z
    along the cell stack, +x along the cell width, terminals/busbars on the +y side.
    Defaults are a 12-cell pouch module (300 x 100 mm footprint, 10 mm cells).
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    kind: Literal["pouch", "prismatic"] = "pouch"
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

    @classmethod
    def pouch(cls, n_cells: int = 12, **kw) -> "ModuleSpec":
        """A pouch-cell module (defaults: 12 cells, 300 x 100 x 10 mm)."""
        return cls(kind="pouch", n_cells=n_cells, **kw)

    @classmethod
    def prismatic(cls, n_cells: int = 8, **kw) -> "ModuleSpec":
        """A prismatic-cell module (defaults: 8 cells of 148 x 91 x 26 mm, side housing plates)."""
        return cls(**{**_PRISMATIC, "n_cells": n_cells, **kw})

    @classmethod
    def draw(cls, rng: np.random.Generator, kind: str | None = None,
             n_cells: int | None = None) -> "ModuleSpec":
        """A module drawn from ``rng``: kind (if not given), cell count and small size variations."""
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
        raise ValueError(f"unknown module kind {kind!r}; use 'pouch' or 'prismatic'")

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
    clamp: bool = True
    clamp_post_radius_mm: float = 10.0
    clamp_clearance_mm: float = 15.0
    clamp_post_y_fraction: float = 0.3               # posts at y = +-fraction * cell height (in front of the straps)
    # calibration scenes
    calibration_captures: bool = True
    calib_stride: int = Field(3, ge=1)
    n_turntable_captures: int = Field(8, ge=3)
    n_handeye_captures: int = Field(14, ge=3)
    turntable_board_corners: tuple[int, int] = (7, 4)  # inner corners (cols, rows) on the table; odd x even: no 180° symmetry
    turntable_board_square_mm: float = 32.0
    handeye_board_corners: tuple[int, int] = (9, 6)    # the board on the robot flange
    handeye_board_square_mm: float = 20.0
    board_thickness_mm: float = 3.0
    board_border_mm: float = 15.0                      # white margin around the squares
    handeye_distance_mm: tuple[float, float] = (380.0, 650.0)
    handeye_clearance_mm: float = 30.0               # board kept this far above the table top
    handeye_tilt_deg: tuple[float, float] = (10.0, 35.0)
