"""The digital twin of the disassembly cell: parametric battery modules, their true deformation,
the turntable and clamp, a ray-cast structured-light camera, calibration scenes, and ground truth.

>>> from batloc.sim import simulate_case, write_case, small_case
>>> case = small_case(seed=0)            # doctest: +SKIP
"""
from ._calib_scenes import CalibrationScene
from ._camera import CameraModel
from ._config import ModuleSpec, SimConfig
from ._deform import Deformation
from .case import SimCase, Truth, simulate_case, small_case, write_case

__all__ = ["ModuleSpec", "SimConfig", "SimCase", "Truth", "Deformation", "CameraModel", "CalibrationScene",
           "simulate_case", "small_case", "write_case"]
