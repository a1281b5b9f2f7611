"""The Examples in the package's docstrings run and print what they say (simulation ones are marked SKIP)."""

import doctest
import importlib
import pkgutil

import pytest

import actaim2

MODULES = sorted(m.name for m in pkgutil.walk_packages(actaim2.__path__, "actaim2."))


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples(name):
    module = importlib.import_module(name)
    res = doctest.testmod(module, optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE, verbose=False,
                          report=True)
    assert res.failed == 0, f"{res.failed} of {res.attempted} docstring examples in {name} failed (output above)"
