"""``python -m jaxbroncho.airways.report --case NAME --json``: morphometry and checks.

Prints a readable summary, or with ``--json`` one JSON object on its last
line: lobes, generations, branch count, diameters and lengths by generation
against Weibel, SDF grid accuracy, mesh watertightness, self-intersections and
the paper's three tasks. ``--case`` may be an imported case file (``.npz``);
checks that do not apply to it are null: the seed, the grid error (there is
no analytic field to compare with), dropped branches, and any statistic or
task its tree has no branches for.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from jaxbroncho.airways import checks
from jaxbroncho.airways.airway import build_airway
from jaxbroncho.airways.config import CASES, LOBE_NAMES, WEIBEL_DIAMETER, get_case
from jaxbroncho.airways.tasks import NAMED_TASKS


def _mean_or_none(values: np.ndarray, k: int = 2):
    """Rounded mean, or None (JSON null) when there is nothing to average."""
    return round(float(values.mean()), k) if values.size else None


def airway_report(airway, samples: int = 200_000, mesh: bool = True) -> dict:
    tree = airway.tree
    imported = bool(airway.config.source)
    gen = np.asarray(tree.generation)
    lobe = np.asarray(tree.lobe)
    d = 2.0 * np.asarray(tree.radius)[:, 0]
    length = tree.lengths()
    upto = 8
    rnd = lambda v, k=3: None if v is None else round(v, k)  # noqa: E731
    angles = checks.branching_angles(tree)[gen >= 2]
    out = {
        "case": airway.config.name,
        "seed": None if imported else airway.config.seed,
        "imported": imported,
        "lobes": tree.lobes_present(),
        "max_generation": int(gen.max()),
        "max_generation_by_lobe": {
            LOBE_NAMES[i]: int(gen[lobe == i].max())
            for i in range(1, len(LOBE_NAMES))
            if np.any(lobe == i)
        },
        "branches": tree.num_branches,
        "diameter_mm_by_generation": [
            rnd(v and v * 1e3) for v in checks.by_generation(d, gen, upto)
        ],
        "weibel_diameter_mm": [round(v * 1e3, 3) for v in WEIBEL_DIAMETER[: upto + 1]],
        "length_mm_by_generation": [
            rnd(v and v * 1e3) for v in checks.by_generation(length, gen, upto)
        ],
        "weibel_diameter_rel_err": round(checks.weibel_diameter_error(tree, 6), 4),
        "branching_angle_deg_mean": _mean_or_none(angles[np.isfinite(angles)]),
        "plane_rotation_deg_mean": _mean_or_none(checks.plane_rotations(tree)),
        "dropped_branches": None if imported else airway.stats.get("dropped", 0),
        "self_intersections": checks.self_intersections(tree),
        "grid_spacing_mm": round(float(airway.grid.spacing) * 1e3, 4),
        "grid_mb": round(airway.grid.nbytes / 1e6, 1),
        "sdf_grid_max_err_mm": None if imported else round(
            checks.grid_max_error(airway, samples) * 1e3, 4),
    }
    if imported:
        out["import"] = {k: v for k, v in airway.stats.items() if k != "imported"}
    if mesh:
        m = airway.mesh()
        out["mesh_watertight"] = bool(m.is_watertight)
        out["mesh_faces"] = int(len(m.faces))
    tasks = {}
    for name in NAMED_TASKS:
        try:
            path = airway.task(name)
        except ValueError:  # no such target in this tree (an imported one)
            tasks[name] = None
            continue
        target = int(path.branches[int(path.num) - 1])
        tasks[name] = {
            "generation": int(gen[target]),
            "lobe": LOBE_NAMES[int(lobe[target])],
            "branch": target,
            "path_length_mm": round(float(path.length) * 1e3, 2),
            "target_mm": [round(float(v) * 1e3, 2) for v in path.target],
        }
    out["tasks"] = tasks
    return out


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--case", default="default",
                    help=f"one of {', '.join(CASES)}, or an imported case file (.npz)")
    ap.add_argument("--seed", type=int, default=None, help="override the case's seed")
    ap.add_argument("--max-generation", type=int, default=None, help="override max_generation")
    ap.add_argument("--grid-spacing", type=float, default=None, help="override grid_spacing (m)")
    ap.add_argument("--grid-band", type=float, default=None, help="override grid_band (m)")
    ap.add_argument("--samples", type=int, default=200_000, help="SDF error samples")
    ap.add_argument("--no-mesh", action="store_true", help="skip the marching-cubes check")
    ap.add_argument("--json", action="store_true", help="print one JSON object on the last line")
    args = ap.parse_args(argv)
    overrides = {
        k: v
        for k, v in (
            ("seed", args.seed),
            ("max_generation", args.max_generation),
            ("grid_spacing", args.grid_spacing),
            ("grid_band", args.grid_band),
        )
        if v is not None
    }
    try:
        cfg = get_case(args.case, **overrides)
    except ValueError as err:
        raise SystemExit(f"airways.report: {err}") from None
    t0 = time.perf_counter()
    airway = build_airway(cfg)
    rep = airway_report(airway, args.samples, mesh=not args.no_mesh)
    rep["seconds"] = round(time.perf_counter() - t0, 1)
    if args.json:
        print(json.dumps(rep))
    else:
        for k, v in rep.items():
            print(f"{k:28s} {v}")


if __name__ == "__main__":
    main()
