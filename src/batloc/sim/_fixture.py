"""What the cell holds the module with (``SimConfig.fixture``), in the stand frame (see
:mod:`._scene`): a base block (pallet) under the module, two clamp jaws gripping an end plate in
contact, or both; the clear posts are :func:`._scene.clamp_mesh`.

- Base block: the deformed module's footprint plus 10-30 mm each side, 15-40 mm tall; the module
  rests on its top.
- Jaws, vertical stack: two boxes touching the +-x side faces of the bottom end plate (the part
  that does not move), covering 40-80 % of its depth and 40-90 % of its thickness from below.
- Jaws, horizontal stack: two boxes touching the outer faces of the two end plates (the top one
  where the stack growth has moved it), over 40-80 % of their width, up from the resting face
  (on the top plate, no higher than 2 mm below its connector, where it has one).
- Pallet and jaws: the jaws stand on the block, whose margin along the jaws is widened to hold them.

All sizes are drawn once per seed (:func:`draw_fixture`), whatever the variant, so two variants
of a seed share every other draw.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..transforms import apply
from ._config import ModuleSpec, SimConfig
from ._mesh import MeshBuilder, box
from ._scene import Stand, clamp_mesh

__all__ = ["FixtureDraw", "draw_fixture", "fixture_parts", "has_block", "build_fixture"]


@dataclass(frozen=True)
class FixtureDraw:
    """Drawn fixture sizes (mm; fractions of the gripped end plate)."""

    block_margin: np.ndarray  # (4,): -x, +x, -y, +y
    block_height: float
    jaw_thickness: float
    jaw_width_fraction: float
    jaw_height_fraction: float


def draw_fixture(config: SimConfig, rng: np.random.Generator) -> FixtureDraw:
    """Draw every fixture size from ``rng`` (always the same draws, whatever the variant)."""
    return FixtureDraw(rng.uniform(*config.block_margin_mm, 4), float(rng.uniform(*config.block_height_mm)),
                       float(rng.uniform(*config.jaw_thickness_mm)), float(rng.uniform(*config.jaw_width_fraction)),
                       float(rng.uniform(*config.jaw_height_fraction)))


def has_block(config: SimConfig) -> bool:
    return config.clamp and config.fixture in ("base_block", "pallet_jaws")


def _extent(V: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return V.min(axis=0), V.max(axis=0)


def fixture_parts(config: SimConfig, draw: FixtureDraw, stand: Stand, V_stand: np.ndarray,
                  bottom_plate: np.ndarray, top_plate: np.ndarray, keep_clear: np.ndarray | None = None) -> MeshBuilder:
    """The block and/or jaws (stand frame) of ``config.fixture`` around the deformed module.

    Parameters
    ----------
    config : SimConfig
    draw : FixtureDraw
    stand : Stand
    V_stand : ndarray, shape (n, 3), the deformed module's vertices in the stand frame
    bottom_plate, top_plate : ndarray, shape (k, 3), the deformed end plates' vertices, stand frame
    keep_clear : ndarray, shape (j, 3), optional
        Vertices of what a jaw must not clamp over (the connector on the top end plate, stand
        frame): a jaw on that plate stops 2 mm below it.

    Returns
    -------
    MeshBuilder with parts ``base_block`` (kind ``block``) and ``jaw_0``/``jaw_1`` (kind ``jaw``).
    """
    mb = MeshBuilder()
    jaws = config.fixture in ("jaws", "pallet_jaws")
    along = 0 if stand.orientation == "vertical" else 1  # the jaws' gripping direction
    jt = draw.jaw_thickness
    if has_block(config):
        lo, hi = _extent(V_stand)
        mg = draw.block_margin.copy()
        if jaws:
            mg[2 * along:2 * along + 2] = np.maximum(mg[2 * along:2 * along + 2], jt + 5.0)
        mb.add("base_block", "block",
               box((lo[0] - mg[0], lo[1] - mg[2], 0.0), (hi[0] + mg[1], hi[1] + mg[3], stand.base_mm)))
    if not jaws:
        return mb
    b_lo, b_hi = _extent(bottom_plate)
    t_lo, t_hi = _extent(top_plate)
    z0 = stand.base_mm
    if along == 0:  # both jaws on the bottom end plate's +-x side faces
        yc, dy = (b_lo[1] + b_hi[1]) / 2, draw.jaw_width_fraction * (b_hi[1] - b_lo[1]) / 2
        z1 = z0 + draw.jaw_height_fraction * (b_hi[2] - b_lo[2])
        mb.add("jaw_0", "jaw", box((b_lo[0] - jt, yc - dy, z0), (b_lo[0], yc + dy, z1)))
        mb.add("jaw_1", "jaw", box((b_hi[0], yc - dy, z0), (b_hi[0] + jt, yc + dy, z1)))
    else:  # one jaw on each end plate's outer face (the bottom plate is at +y in the stand frame)
        plates = ((b_lo, b_hi, b_hi[1], b_hi[1] + jt), (t_lo, t_hi, t_lo[1] - jt, t_lo[1]))
        for k, (lo, hi, y0, y1) in enumerate(plates):
            xc, dx = (lo[0] + hi[0]) / 2, draw.jaw_width_fraction * (hi[0] - lo[0]) / 2
            z1 = z0 + draw.jaw_height_fraction * (hi[2] - lo[2])
            if k == 1 and keep_clear is not None and len(keep_clear):
                z1 = min(z1, float(keep_clear[:, 2].min()) - 2.0)
            mb.add(f"jaw_{k}", "jaw", box((xc - dx, y0, z0), (xc + dx, y1, z1)))
    return mb


def build_fixture(spec: ModuleSpec, config: SimConfig, draw: FixtureDraw, stand: Stand, stand_to_object: np.ndarray,
                  V_stand: np.ndarray, vertex_kinds: np.ndarray):
    """The fixture of ``config`` in the object frame.

    Parameters
    ----------
    spec, config, draw, stand : the module, the settings, the drawn sizes, how the module stands
    stand_to_object : ndarray, shape (4, 4), the placement on the table
    V_stand : ndarray, shape (n, 3), the deformed module's vertices, stand frame
    vertex_kinds : ndarray, shape (n,), the part kind of every vertex

    Returns
    -------
    mesh : (V (k, 3), F (l, 3)) or None (no fixture)
    part_ids : ndarray, shape (l,) int, or None, index into ``names``
    names : tuple of str (``posts``; ``base_block``, ``jaw_0``, ``jaw_1``)
    """
    if not config.clamp or config.fixture == "none":
        return None, None, ()
    if config.fixture == "posts":
        mesh = clamp_mesh(spec, config, stand_to_object, stand)
        return mesh, np.zeros(len(mesh[1]), np.int32), ("posts",)
    mb = fixture_parts(config, draw, stand, V_stand, V_stand[vertex_kinds == "end_plate_bottom"],
                       V_stand[vertex_kinds == "end_plate_top"], V_stand[vertex_kinds == "connector"])
    V, F, ids, _ = mb.build()
    return (apply(stand_to_object, V), F), ids, tuple(p.name for p in mb.parts)
