import pytest

from jaxbroncho.airways import build_airway, get_case

# A small anatomy that bakes in seconds: generations 0-4 at the default fine
# spacing (0.25 mm) with a 2 mm band.
SMALL = dict(max_generation=4, grid_band=2e-3, cloud_points=3000)


@pytest.fixture(scope="session")
def small_airway():
    return build_airway(get_case("default").replace(name="test-small", **SMALL))
