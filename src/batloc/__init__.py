"""batloc: find planned support points on a deformed Li-ion battery module.

The public API is listed in ``__all__``. Everything but the errors loads lazily on first use
(NumPy included), so ``import batloc`` and ``batloc --version`` stay fast.

>>> import batloc
>>> res = batloc.localize(reference, points, views=views, calibration=calib, config="B")  # doctest: +SKIP
"""
from __future__ import annotations

import importlib

__version__ = "0.1.0"

from .errors import BatlocError, InputError, RejectedError

_LAZY = {
    "Transform": "batloc.transforms",
    "rot_z": "batloc.transforms",
    "rotation_error_deg": "batloc.transforms",
    "translation_error": "batloc.transforms",
    "localize": "batloc.pipeline",
    "LocalizationResult": "batloc.result",
    "PipelineConfig": "batloc.config",
    "PRESETS": "batloc.config",
    "load_config": "batloc.config",
    "with_reference_up": "batloc.config",
    "build_reference": "batloc.reference",
    "ReferenceConfig": "batloc.reference",
    "ReferenceModel": "batloc.reference",
    "PlacementConfig": "batloc.placement",
    "resting_candidates": "batloc.placement",
    "find_stack_axis": "batloc.placement",
    "fit_deformation": "batloc.registration.deform",
    "tool_quaternions": "batloc.engagement",
    "write_poses_csv": "batloc.engagement",
    "fit_uncertainty": "batloc.uncertainty",
    "read_cad": "batloc.cad",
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
    *_LAZY,
]


def __getattr__(name: str):
    if name == "io":  # the I/O package, loaded on first use like the rest (it imports NumPy)
        return importlib.import_module("batloc.io")
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'batloc' has no attribute {name!r}")


def __dir__():
    return sorted(__all__)
