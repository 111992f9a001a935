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



@pytest.fixture
def bench_streams(tmp_path, monkeypatch):
    """The mirror streams a simulated camera reads, in a private MILK_SHM_DIR."""
    import numpy as np

    from streams import Stream
    monkeypatch.setenv("MILK_SHM_DIR", str(tmp_path))
    made = {"dm00disp": Stream.create("dm00disp", (11, 11)),
            "dm01disp": Stream.create("dm01disp", (50, 50)),
            "dm00disp_src": Stream.create("dm00disp_src", (12,), np.uint64),
            "dm01disp_src": Stream.create("dm01disp_src", (12,), np.uint64),
            "dm01disp10": Stream.create("dm01disp10", (50, 50))}
    yield made
    for s in made.values():
        s.destroy()
