"""Every Examples section in the package runs and gives what it says."""

import doctest
import importlib
import pkgutil

import pytest

import facesynth

MODULES = sorted(
    m.name
    for m in pkgutil.walk_packages(facesynth.__path__, prefix="facesynth.")
    if not m.name.endswith("__main__")
)


@pytest.mark.parametrize("name", MODULES)
def test_examples(name):
    module = importlib.import_module(name)
    result = doctest.testmod(module, optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    assert result.failed == 0, f"{result.failed} example(s) failed in {name}"
