"""Tip error of coarse robots against a fine one (docs/physics.md, element counts).

One free-space solve in float64 per element count, of the same actuation
(insertion 0.20 m, sheath bend (0.6, 0.2) rad, extension 0.06 m, endoscope
bend (1.0, -0.4) rad), without and with a 0.05 N lateral dead load at the
tip; each robot's tip against that of 80 + 48 elements. Prints one JSON
line per count. Usage: ``.venv/bin/python scripts/discretisation_error.py``
(about 2 minutes).
"""

import json

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from jaxbroncho.physics import (  # noqa: E402
    Actuation,
    RobotConfig,
    free_space_grid,
    init_state,
    make_model,
    solve,
)

COUNTS = [(80, 48), (40, 24), (20, 12), (14, 8), (10, 6), (10, 4)]  # the first is the reference
LOAD = 0.05  # N, along world x


def tips(n_sheath: int, n_endo: int) -> tuple[np.ndarray, np.ndarray]:
    """(3,) m tip positions, free and loaded, of one element count."""
    cfg = RobotConfig(n_sheath=n_sheath, n_endo=n_endo, max_iters=80, tol=1e-10, rtol=1e-10)
    model = make_model(cfg, jnp.float64)
    grid, entry, down = free_space_grid(), jnp.zeros(3), jnp.array([0.0, 0.0, -1.0])
    act = Actuation(jnp.asarray(0.20), jnp.asarray([0.6, 0.2]), jnp.asarray(0.06),
                    jnp.asarray([1.0, -0.4]))
    s0 = init_state(model, grid, entry, down).replace(actuation=act)
    out = []
    for load in (0.0, LOAD):
        s = solve(model, grid, s0, entry, down, jnp.array([load, 0.0, 0.0]))
        if not bool(s.converged):
            raise RuntimeError(f"{n_sheath} + {n_endo} elements, load {load} N: not converged")
        out.append(np.asarray(s.nodes[-1]))
    return out[0], out[1]


def main() -> None:
    ref_free, ref_loaded = tips(*COUNTS[0])
    for counts in COUNTS[1:]:
        free, loaded = tips(*counts)
        print(json.dumps({
            "elements": list(counts),
            "tip_err_mm_free": 1e3 * float(np.linalg.norm(free - ref_free)),
            "tip_err_mm_loaded": 1e3 * float(np.linalg.norm(loaded - ref_loaded)),
            "load_deflection_mm": 1e3 * float(np.linalg.norm(ref_loaded - ref_free)),
        }))


if __name__ == "__main__":
    main()
