"""Pipeline configuration and the presets A/B/C.

Each stage owns its own pydantic config (defaults in one place, in the stage's module);
:class:`PipelineConfig` only composes them. Presets are named :class:`PipelineConfig`
instances in :data:`PRESETS` (the paper's A = short runtime, B = compromise, C = high
accuracy). A TOML file overrides any field: top-level ``preset = "A"`` picks the base, and
tables named like the fields (``[fine]``, ``[fine.bcpd]``, ``[gates]``...) override values.
"""
from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from .acquisition import PreprocessConfig
from .contact import ContactConfig
from .errors import InputError
from .focus import FocusConfig
from .gates import GateConfig
from .reference import ReferenceConfig
from .registration.coarse import CoarseConfig
from .registration.fine import FineConfig
from .registration.lateral import LateralConfig
from .registration.stack import StackConfig
from .uncertainty import UncertaintyConfig

__all__ = ["PipelineConfig", "WarmStartConfig", "PRESETS", "get_preset", "resolve_config", "load_config",
           "with_reference_up"]


class WarmStartConfig(BaseModel):
    """How :func:`batloc.localize` refines a fit from fewer views (``warm_start=``; the cell
    service's streaming mode, docs/service.md). Lengths in mm."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    max_fitness_drop: float = Field(0.01, ge=0.0, le=1.0, description="the earlier rigid pose is kept when its "
                                    "fitness on the full scan is at most this much below its fitness on the "
                                    "earlier scan; else the whole pipeline runs (fraction)")
    sigma_factor: float = Field(16.0, gt=0.0, description="BCPD starts from the earlier fit's final sigma^2 "
                                "times this (factor)")
    min_iter: int = Field(3, ge=1, description="BCPD loops at least, from the warm start (count)")
    max_iter: int = Field(30, ge=1, description="BCPD loops at most, from the warm start (count)")
    stack_iterations: int = Field(2, ge=1, description="along-stack rounds at most, from the earlier shift "
                                  "(count; 2 rounds from the 7-view shift are as accurate as 3-8: "
                                  "docs/service.md)")


class PipelineConfig(BaseModel):
    """Everything :func:`batloc.localize` can be told, by stage.

    Each field's meaning and unit is its ``Field(description=...)``, recursively
    (``tests/test_config_docs.py`` checks that every field has one).
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    name: str | None = Field(None, description="preset name this configuration started from")
    stages: Literal["rigid", "full"] = Field("full", description="rigid: stop after the coarse pose (support "
                                             "points moved rigidly); full: add the non-rigid fit and its "
                                             "corrections")
    reference: ReferenceConfig = Field(ReferenceConfig(), description="step 1: reference cloud from the CAD mesh "
                                       "or a good scan, and the module's placement")
    preprocess: PreprocessConfig = Field(PreprocessConfig(), description="step 2: per-view filters and the merge "
                                         "of the turntable views")
    coarse: CoarseConfig = Field(CoarseConfig(), description="step 3a: rigid pose (FPFH, TEASER++, ICP, "
                                 "symmetry checks)")
    fine: FineConfig = Field(FineConfig(), description="step 3b: non-rigid fit (BCPD++)")
    stack: StackConfig = Field(StackConfig(), description="step 3c: along-stack refinement")
    lateral: LateralConfig = Field(LateralConfig(), description="step 3c: sideways-sliding correction")
    contact: ContactConfig = Field(ContactConfig(), description="a given fixture and undeclared contact regions")
    uncertainty: UncertaintyConfig = Field(UncertaintyConfig(), description="per-point sigma calibrated on the "
                                           "twin")
    gates: GateConfig = Field(GateConfig(), description="thresholds of the module gates and per-point checks")
    focus: FocusConfig = Field(FocusConfig(), description="--only: the selected support points, and the region "
                               "around them that the fine stage registers")
    warm_start: WarmStartConfig = Field(WarmStartConfig(), description="refining a fit from fewer views when the "
                                        "last one lands (the service's streaming mode)")


def _presets() -> dict[str, PipelineConfig]:
    """A: short runtime, B: compromise, C: high accuracy (the paper's three presets).

    They differ where the time goes: the number of points BCPD++ registers (the paper's Fig. 6
    axis; bench/results/bcpd_fine.md shows the error falling until ~10k points and flattening
    after). Every other default is shared. Totals on this 2-core machine stay well inside the
    issue's budgets (A <= 2 s, B <= 3 s, C <= 6 s; bench/results/table2.md).
    """
    fine = FineConfig()
    return {
        "A": PipelineConfig(name="A", fine=fine.model_copy(update={"n_points": 5000})),
        "B": PipelineConfig(name="B", fine=fine.model_copy(update={"n_points": 10000})),
        "C": PipelineConfig(name="C", fine=fine.model_copy(update={"n_points": 14000})),
    }


#: The named presets. Values are tuned on the digital twin (bench/results/table2.md).
PRESETS: dict[str, PipelineConfig] = _presets()


def get_preset(name: str) -> PipelineConfig:
    """The preset ``name`` (``A``, ``B`` or ``C``, any case); :class:`InputError` for another name.

    Examples
    --------
    >>> get_preset("b").fine.n_points, get_preset("C").fine.n_points
    (10000, 14000)
    >>> get_preset("A").stack == get_preset("C").stack  # only the fine stage's size differs
    True
    """
    try:
        return PRESETS[name.upper()]
    except KeyError:
        raise InputError(None, f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}") from None


def _deep_update(base: dict, over: dict) -> dict:
    out = dict(base)
    for k, v in over.items():
        out[k] = _deep_update(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def load_config(path: str | Path | None = None, preset: str | None = None) -> PipelineConfig:
    """A preset (default ``B``) with the overrides of a TOML file applied.

    Raises
    ------
    InputError
        Naming the file, for unreadable TOML, unknown keys or invalid values.
    """
    over: dict = {}
    if path is not None:
        path = Path(path)
        if not path.is_file():
            raise InputError(path, "config file does not exist")
        try:
            over = tomllib.loads(path.read_text())
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
            raise InputError(path, f"not valid TOML: {e}") from None
        preset = over.pop("preset", preset)
    cfg = get_preset(preset or "B")
    if not over:
        return cfg
    try:
        return PipelineConfig.model_validate(_deep_update(cfg.model_dump(), over))
    except ValidationError as e:
        err = e.errors()[0]
        loc = ".".join(str(x) for x in err["loc"])
        raise InputError(path, f"{loc}: {err['msg']}") from None


def resolve_config(config: PipelineConfig | str | None) -> PipelineConfig:
    """A :class:`PipelineConfig` from a config, a preset name, or None (preset ``B``)."""
    if config is None:
        return get_preset("B")
    if isinstance(config, str):
        return get_preset(config)
    return config


def with_reference_up(config: PipelineConfig, up) -> PipelineConfig:
    """``config`` with the reference direction that points up on the table given (what
    ``batloc localize --reference-up`` sets): the placement is then not searched.

    Examples
    --------
    >>> with_reference_up(get_preset("B"), [0, 0, 1]).reference.placement.reference_up
    (0.0, 0.0, 1.0)
    """
    up = None if up is None else tuple(float(x) for x in up)
    placement = config.reference.placement.model_copy(update={"reference_up": up})
    return config.model_copy(update={"reference": config.reference.model_copy(update={"placement": placement})})
