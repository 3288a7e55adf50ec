import pytest

from jaxbroncho.airways import AirwayConfig, build_airway, get_case, task_spec
from jaxbroncho.airways.tasks import TaskSpec


@pytest.mark.parametrize(
    "field, value",
    [
        ("max_generation", 2),
        ("max_generation", 11),
        ("size_scale", -1.0),
        ("diameter_scale", 0.0),
        ("grid_spacing", 1e-3),
        ("grid_spacing", -0.25e-3),
        ("points_per_branch", 1),
        ("taper", 0.5),
        ("seed", -3),
        ("max_generation", 5.5),
        ("grid_band", float("nan")),
    ],
)
def test_bad_values_name_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        AirwayConfig(**{field: value})


def test_unknown_case_lists_the_known_ones():
    with pytest.raises(ValueError, match="unknown airway case 'nope'.*default"):
        get_case("nope")


def test_unknown_lobe_and_task():
    with pytest.raises(ValueError, match="lobe"):
        TaskSpec("XYZ", 5)
    for bad in (0, 2.5, "3", True):  # out of range, a fraction, a string, a bool
        with pytest.raises(ValueError, match="TaskSpec.generation"):
            TaskSpec("LUL", bad)
    with pytest.raises(ValueError, match="unknown task"):
        task_spec("UL9x")
    assert task_spec("RML:4:lateral") == TaskSpec("RML", 4, "lateral")


def test_grid_too_large_is_refused_before_baking():
    cfg = get_case("default", max_grid_bytes=2**20)
    with pytest.raises(ValueError, match="grid_spacing.*max_grid_bytes"):
        build_airway(cfg, cache=False)
