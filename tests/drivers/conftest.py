"""Fixtures of the driver tests: the vendor-SDK doubles.

``doubles.py`` is loaded under a unique module name, so that another test
folder's ``doubles.py`` cannot shadow it on ``sys.path``.
"""

import importlib.util
import pathlib
import sys

import pytest

_spec = importlib.util.spec_from_file_location(
    "rtcd_tests_drivers_doubles", pathlib.Path(__file__).with_name("doubles.py")
)
_doubles = importlib.util.module_from_spec(_spec)
sys.modules[_spec.name] = _doubles
_spec.loader.exec_module(_doubles)


@pytest.fixture
def doubles():
    """The module of SDK test doubles."""
    return _doubles
