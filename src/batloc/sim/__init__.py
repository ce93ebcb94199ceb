"""The digital twin of the disassembly cell: parametric battery modules, their true deformation,
the turntable and clamp, a ray-cast structured-light camera, calibration scenes, and ground truth.

Model (all mm, degrees; frames as in docs/conventions.md):

- **Module** (:class:`ModuleSpec`): a vertical stack of pouch cells (default 12 x 300 x 100 x
  10 mm, chamfered sealed edges leaving a ~1.2 mm groove between cells, two steel straps per
  +-x side) or prismatic cells (default 8 x 148 x 91 x 26 mm, 1.5 mm spacers, side housing
  plates), end plates top and bottom, two terminals/tabs per cell on +y and series busbars
  (alternating sides) plus two main terminals. Support points: busbar weld spots (path ""),
  strap/housing weld seams (path ``seam_*``), a milling path on a housing face (``mill_*``).
- **Deformation** (:class:`Deformation`): each cell's thickness scales by ``1 + d``, ``d`` in
  +-``thickness_tolerance`` (Beta law, mean ``swelling_bias * tolerance``), which moves
  everything above it along +z (the top end plate rigidly by the total change); the stack's side
  faces bulge outward by 0.8-2 mm at mid-stack (``sin`` along the stack, parabolic across the
  face); straps and housing plates stretch with the stack. The map is continuous across parts.
  Cylindrical (``kind="cylindrical"``): rows of 21700 cells (axes along y) in a plastic holder,
  nickel strips across each row's caps (weld spots, ``cut_strip_*`` paths); the rows are the
  stack (pitch tolerance x ``tolerance_scale`` 0.2), cells rigid, each seated +-0.3 mm along y.
- **Cell**: the module stands on the turntable at a random yaw and 3-20 mm off the axis; table
  top disc (z = 0 in the object frame) and four clamp posts are in every capture.
- **Variants** (issue 12; ``SimConfig`` fields, defaults = the cell above): ``export_frame``
  ``"random"`` writes the CAD in a random rigid frame (``SimCase.canonical_to_reference``; the
  truth is unchanged); ``orientation="horizontal"`` lays the module on its -y side face (stack
  horizontal, terminals up); ``fixture`` ``"none"``, ``"base_block"`` (a pallet under the
  module), ``"jaws"`` (two jaws in contact with the bottom end plate; horizontal: one on each end
  plate's outer face), ``"pallet_jaws"`` (both) instead of the clear ``"posts"``. Fixtures turn
  with the table (``SimCase.fixture_mesh``, object frame). :func:`draw_variant` draws one,
  :data:`VARIANTS` names a benchmark set.
- **Camera** (:class:`CameraModel`): Zivid-Two-like pinhole, 1944 x 1200 px, f = 1745 px,
  ~700 mm from the module centre at 25-35 deg elevation (farther for very tall modules), a random
  mounting tilt of up to 2 deg; the object frame's +x is the horizontal projection of the
  axis-to-camera direction. Ray casting (Open3D) at a pixel ``stride``; depth noise
  ``sigma = 0.1 mm / cos(incidence)`` (capped at 4x) along the ray, dropout rising from 70 to
  85 deg incidence, 1 % flying pixels at depth edges (pushed 10-90 % of the way to the
  background). View at table angle a: ``p_cam = object_to_camera @ Rz(a) @ p_obj``.
- **Calibration scenes**: a checkerboard (odd x even inner corners, white border) lying on the
  table, captured at 8 angles, and one on the robot flange at 14 poses (10-35 deg tilts),
  organized xyz + rgb captures at ``calib_stride``, with the true poses.

Random streams: ``numpy.random.default_rng([seed, stage])`` per stage (module, deformation,
placement, views, turntable, hand-eye), so a case is reproducible for a seed, and
``small_case(seed, kind=k)`` has the same module, deformation and placement as
``simulate_case(seed, kind=k)`` (only the camera stride and the captures differ).

>>> from batloc.sim import simulate_case, write_case, small_case
>>> case = small_case(seed=0)            # doctest: +SKIP
>>> write_case(simulate_case(3), "out")  # doctest: +SKIP
"""
from ._calib_scenes import CalibrationScene
from ._camera import CameraModel
from ._config import ModuleSpec, SimConfig
from ._deform import Deformation
from ._variants import VARIANTS, Variant, draw_variant, split_variant, variant_by_name
from .case import SimCase, Truth, simulate_case, small_case, write_case

__all__ = ["ModuleSpec", "SimConfig", "SimCase", "Truth", "Deformation", "CameraModel", "CalibrationScene",
           "simulate_case", "small_case", "write_case", "Variant", "VARIANTS", "draw_variant", "split_variant",
           "variant_by_name"]
