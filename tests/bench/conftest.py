"""Fixtures of the simulated-bench tests: the expensive optics are built once."""

import pytest

hcipy = pytest.importorskip("hcipy")

from drivers.bench.dms import DeformableMirrors  # noqa: E402
from drivers.bench.modes import make_fourier_modes  # noqa: E402
from drivers.bench.optics import make_magaox_aperture, make_magaox_pupil_grid  # noqa: E402


@pytest.fixture(scope="session")
def pupil_grid():
    return make_magaox_pupil_grid()


@pytest.fixture(scope="session")
def aperture(pupil_grid):
    return make_magaox_aperture(pupil_grid)


@pytest.fixture(scope="session")
def mirrors(pupil_grid):
    return DeformableMirrors(pupil_grid)


@pytest.fixture(scope="session")
def modes1000(mirrors, aperture):
    return make_fourier_modes(1000, mirrors, aperture)

