"""The twin's modules stand on their bottom face, reference +z up: what a cell that knows how it
loads its modules gives as ``--reference-up 0,0,1``. Tests that are not about finding the placement
give it, so that they test one thing (finding it: tests/test_placement.py)."""
from __future__ import annotations

from batloc.config import PipelineConfig, get_preset, with_reference_up
from batloc.reference import ReferenceConfig


def upright(preset: str = "B", spacing_mm: float | None = None, up=(0.0, 0.0, 1.0)) -> PipelineConfig:
    cfg = with_reference_up(get_preset(preset), up)
    if spacing_mm is not None:
        cfg = cfg.model_copy(update={"reference": cfg.reference.model_copy(update={"spacing_mm": spacing_mm})})
    return cfg


def upright_reference(spacing_mm: float = 3.0) -> ReferenceConfig:
    return upright(spacing_mm=spacing_mm).reference
