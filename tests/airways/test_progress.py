"""Progress bars of the host-side bakes: on stderr, off on request, values unchanged."""

import jax
import numpy as np

from jaxbroncho.airways import Capsules, bake_capsules
from jaxbroncho.physics import contact_field
from jaxbroncho.render import render_grid_from_sdf

# A short bent tube of two branches (two bar steps per pass), baked coarse.
CAPS = Capsules(
    a=np.asarray([[[0.0, 0.0, 0.0]], [[0.0, 0.0, -0.02]]]),
    b=np.asarray([[[0.0, 0.0, -0.02]], [[0.01, 0.0, -0.035]]]),
    ra=np.asarray([[4e-3], [3e-3]]),
    rb=np.asarray([[4e-3], [3e-3]]),
    k=np.asarray([1e-3, 1e-3]),
)


def _leaves(x):
    return [np.asarray(v) for v in jax.tree.leaves(x)]


def _same(x, y):
    return all(a.tobytes() == b.tobytes() for a, b in zip(_leaves(x), _leaves(y), strict=True))


def test_bake_progress_is_on_stderr_and_changes_nothing(capsys):
    quiet = bake_capsules(CAPS, spacing=0.5e-3, band=2e-3, progress=False)
    assert capsys.readouterr().err == ""
    shown = bake_capsules(CAPS, spacing=0.5e-3, band=2e-3, progress=True)
    out = capsys.readouterr()
    # A bar counting the two branches (tqdm may skip redraws of a fast loop,
    # and leave=False erases the last, so only the opening line is certain).
    assert "SDF bake" in out.err and "0/2" in out.err and out.out == ""
    assert _same(quiet, shown)


def test_field_progress_is_on_stderr_and_chunking_changes_nothing(capsys):
    grid = bake_capsules(CAPS, spacing=0.5e-3, band=2e-3, progress=False)
    capsys.readouterr()
    # Chunks of 7 bricks leave a padded last chunk; the values must not move.
    quiet = contact_field(grid, chunk=7, progress=False)
    assert capsys.readouterr().err == ""
    shown = contact_field(grid, progress=True)
    out = capsys.readouterr()
    assert "contact field" in out.err and "brick" in out.err and out.out == ""
    assert _same(quiet, shown)
    render_grid_from_sdf(grid, layout="cells", progress=True)
    assert "render field" in capsys.readouterr().err
