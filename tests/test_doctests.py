"""The numpydoc ``Examples`` of the public API run (``make test`` runs this file): a module
listed here fails the test when one of its examples prints something else or raises."""
from __future__ import annotations

import doctest
import importlib

import pytest

MODULES = [
    "batloc._threads",
    "batloc.transforms",
    "batloc.config",
    "batloc.quality",
    "batloc.registration.bcpd",
    "batloc.registration.fine",
    "batloc.registration.deform",
]


@pytest.mark.parametrize("name", MODULES)
def test_examples_run(name):
    module = importlib.import_module(name)
    res = doctest.testmod(module, optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE, report=True)
    assert res.attempted > 0, f"{name} has no examples"
    assert res.failed == 0, f"{res.failed} of {res.attempted} examples of {name} failed (output above)"
