"""The real cell's variants (issue 12): module kind x orientation x fixture x CAD export frame.

A variant is a dict of overrides: ``kind`` and :class:`SimConfig` fields, so that
``small_case(seed, **v)`` or ``simulate_case(seed, config=SimConfig(**cfg), kind=k)`` (with
``k, cfg = split_variant(v)``) simulate it.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

__all__ = ["KINDS", "ORIENTATIONS", "FIXTURES", "EXPORT_FRAMES", "Variant", "VARIANTS", "draw_variant",
           "split_variant", "variant_by_name"]

KINDS = ("pouch", "prismatic", "cylindrical")
ORIENTATIONS = ("vertical", "horizontal")
FIXTURES = ("posts", "none", "base_block", "jaws", "pallet_jaws")
EXPORT_FRAMES = ("canonical", "random")


class Variant(NamedTuple):
    """A named variant of the cell."""

    kind: str
    orientation: str
    fixture: str
    export_frame: str

    @property
    def name(self) -> str:
        return f"{self.kind}_{self.orientation}_{self.fixture}_{self.export_frame}"

    def overrides(self) -> dict:
        """``kind`` and the :class:`SimConfig` fields of this variant."""
        return dict(self._asdict())


#: Variants for benchmarks: today's cell first, then the paper's clamp (stack vertical, jaws on
#: the bottom end plate, pallet), horizontal stacks and the cylindrical family, CAD in a random frame.
VARIANTS = tuple(Variant(*v) for v in (
    ("pouch", "vertical", "posts", "canonical"),
    ("pouch", "vertical", "jaws", "random"),
    ("pouch", "vertical", "pallet_jaws", "random"),
    ("pouch", "horizontal", "base_block", "random"),
    ("prismatic", "vertical", "base_block", "random"),
    ("prismatic", "vertical", "none", "random"),
    ("prismatic", "horizontal", "jaws", "random"),
    ("cylindrical", "vertical", "jaws", "random"),
    ("cylindrical", "horizontal", "pallet_jaws", "random"),
))


def draw_variant(rng: np.random.Generator) -> dict:
    """A variant drawn uniformly over kind x orientation x fixture x export frame (60 in all).

    Returns
    -------
    dict with ``kind``, ``orientation``, ``fixture``, ``export_frame``
    """
    return Variant(*(str(opts[int(rng.integers(len(opts)))]) for opts in (KINDS, ORIENTATIONS, FIXTURES,
                                                                           EXPORT_FRAMES))).overrides()


def split_variant(variant: dict) -> tuple[str | None, dict]:
    """``(kind, SimConfig overrides)`` of a variant dict."""
    v = dict(variant)
    return v.pop("kind", None), v


def variant_by_name(name: str) -> Variant:
    """The :class:`Variant` named ``kind_orientation_fixture_frame`` (any of the 60, not only
    :data:`VARIANTS`); ValueError for an unknown name."""
    for v in (Variant(k, o, f, e) for k in KINDS for o in ORIENTATIONS for f in FIXTURES for e in EXPORT_FRAMES):
        if v.name == name:
            return v
    raise ValueError(f"unknown variant {name!r}: use kind_orientation_fixture_frame, e.g. {VARIANTS[1].name!r}")
