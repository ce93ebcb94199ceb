"""batloc: find planned support points on a deformed Li-ion battery module.

The public API is listed in ``__all__``. Heavy parts (Open3D, registration, the twin) load
lazily on first use, so ``import batloc`` stays fast.

>>> import batloc
>>> res = batloc.localize(reference, points, views=views, calibration=calib, config="B")  # doctest: +SKIP
"""
from __future__ import annotations

import importlib

__version__ = "0.1.0"

from . import io
from .errors import BatlocError, InputError, RejectedError
from .transforms import Transform, rot_z, rotation_error_deg, translation_error

_LAZY = {
    "localize": "batloc.pipeline",
    "LocalizationResult": "batloc.result",
    "PipelineConfig": "batloc.config",
    "PRESETS": "batloc.config",
    "load_config": "batloc.config",
    "build_reference": "batloc.reference",
    "ReferenceConfig": "batloc.reference",
    "Merger": "batloc.acquisition",
    "merge_views": "batloc.acquisition",
    "coarse_register": "batloc.registration.coarse",
    "fine_register": "batloc.registration.fine",
    "refine_along_stack": "batloc.registration.stack",
    "remove_sideways_sliding": "batloc.registration.lateral",
    "bcpd": "batloc.registration.bcpd",
    "teaser_register": "batloc.registration.teaser",
    "calibrate_turntable": "batloc.calibration",
    "calibrate_hand_eye": "batloc.calibration",
    "simulate_case": "batloc.sim",
    "write_case": "batloc.sim",
    "write_report": "batloc.report",
}

__all__ = [
    "__version__",
    "io",
    "BatlocError",
    "InputError",
    "RejectedError",
    "Transform",
    "rot_z",
    "rotation_error_deg",
    "translation_error",
    *_LAZY,
]


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'batloc' has no attribute {name!r}")


def __dir__():
    return sorted(__all__)
