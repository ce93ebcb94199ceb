"""batloc: find planned support points on a deformed Li-ion battery module.

The public API is listed in ``__all__``; heavy modules (Open3D, registration)
are imported lazily so that ``import batloc`` stays fast.
"""
from __future__ import annotations

__version__ = "0.1.0"

from .errors import BatlocError, InputError, RejectedError
from .transforms import Transform, rot_z, rotation_error_deg, translation_error

__all__ = [
    "__version__",
    "BatlocError",
    "InputError",
    "RejectedError",
    "Transform",
    "rot_z",
    "rotation_error_deg",
    "translation_error",
]
