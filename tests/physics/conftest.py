"""The physics tests' walls, baked once per session and padded to one set of array
shapes (``airways.pad_grids``), so that the jitted init_state, step and solve of the
tiny robot compile once for the straight tube, the bent tube and free space alike
(test_physics.py and test_chain_solve.py run on one xdist worker: tests/conftest.py)."""

import numpy as np
import pytest

from jaxbroncho.airways.sdf import Capsules, bake_capsules, pad_grids
from jaxbroncho.physics import free_space_grid, validate


@pytest.fixture(scope="session")
def _walls():
    caps = Capsules(a=np.asarray([[[0.0, 0.0, 0.01]]]), b=np.asarray([[[0.0, 0.0, -0.12]]]),
                    ra=np.full((1, 1), 5e-3), rb=np.full((1, 1), 5e-3), k=np.full((1,), 1e-3))
    tube = bake_capsules(caps, spacing=0.5e-3, band=3e-3, progress=False)
    return pad_grids([tube, validate.bent_tube_grid()])


@pytest.fixture(scope="session")
def tube(_walls):
    """Straight tube of radius 5 mm down -z, 12 cm long."""
    return _walls[0]


@pytest.fixture(scope="session")
def bent(_walls):
    """``validate.bent_tube_grid``: 6 cm down -z, then bending 60 degrees towards +x."""
    return _walls[1]


@pytest.fixture(scope="session")
def free(tube):
    """No walls, in the tube's array shapes."""
    return free_space_grid(like=tube)
