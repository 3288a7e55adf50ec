"""Every layer's config refuses bad values the same way: a ValueError naming the field."""

import math

import numpy as np
import pytest

from jaxbroncho.agents.config import EncoderConfig, PPOConfig, PretrainConfig, TrainConfig
from jaxbroncho.airways.config import AirwayConfig
from jaxbroncho.checks import check_number
from jaxbroncho.env.config import EnvConfig
from jaxbroncho.env.explorer import ExplorerConfig
from jaxbroncho.physics.config import RobotConfig
from jaxbroncho.render.camera import CameraConfig
from jaxbroncho.render.overlay import OverlayConfig
from jaxbroncho.render.shade import ShadingConfig

# (config class, a count field, a real field); None where a class has no count.
FIELDS = [
    (AirwayConfig, "seed", "size_scale"),
    (RobotConfig, "n_endo", "force_limit"),
    (CameraConfig, "steps", "far"),
    (ShadingConfig, None, "gamma"),
    (OverlayConfig, None, "opacity"),
    (EnvConfig, "max_actions", "success_radius"),
    (ExplorerConfig, None, "noise"),
    (EncoderConfig, "embed", None),
    (PretrainConfig, "samples", "lr"),
    (PPOConfig, "num_envs", "gamma"),
    (TrainConfig, "image_size", None),
]
BAD_REAL = ["0.5", True, None, math.nan, math.inf]
BAD_COUNT = ["8", True, 2.5, math.nan]


@pytest.mark.parametrize("cls,count,real", FIELDS, ids=[f[0].__name__ for f in FIELDS])
def test_bad_values_name_the_field(cls, count, real):
    for name, bad_values in ((real, BAD_REAL), (count, BAD_COUNT)):
        if name is None:
            continue
        for bad in bad_values:
            with pytest.raises(ValueError, match=rf"{cls.__name__}\.{name}\b"):
                cls(**{name: bad})


def test_check_number_ranges_and_numpy_scalars():
    check_number("C", "x", np.float32(0.5), 0.0, 1.0)
    check_number("C", "n", np.int64(3), 1, 8, integer=True)
    check_number("C", "x", 1.0, 0.0, 1.0)  # closed ends by default
    with pytest.raises(ValueError, match=r"C\.x = 0.0 is out of range \(0.0, 1.0\]"):
        check_number("C", "x", 0.0, 0.0, 1.0, lo_open=True)
    with pytest.raises(ValueError, match=r"out of range \[0.0, 1.0\)"):
        check_number("C", "x", 1.0, 0.0, 1.0, hi_open=True)
    with pytest.raises(ValueError, match=r"C\.n must be an int"):
        check_number("C", "n", np.float64(3.0), 1, 8, integer=True)


def test_all_finite_checks_every_floating_leaf_on_the_host():
    import jax.numpy as jnp

    from jaxbroncho.checks import all_finite

    tree = {"w": jnp.ones((3, 2)), "b": np.zeros(4, np.float32), "n": jnp.arange(3),
            "h": jnp.ones(2, jnp.bfloat16)}
    assert all_finite(tree) and all_finite({})
    for leaf, bad in (("w", jnp.nan), ("b", np.inf), ("h", -jnp.inf)):
        broken = dict(tree, **{leaf: jnp.asarray(tree[leaf]).at[0].set(bad)})
        assert not all_finite(broken), leaf
    assert all_finite(dict(tree, n=jnp.asarray([2**31 - 1])))  # integers have no NaN
