"""``python -m jaxbroncho.main``: the main job on the default small config.

What ``bash scripts/run.sh`` runs. It grows the default anatomy, writes its
picture, mesh and morphometry report under ``out/``, and then runs each later
stage of the pipeline that is installed (rendering, the environment, training),
so the command stays the same as the project grows.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--case", default="default", help="airway case")
    ap.add_argument("--out", default="out", help="output folder")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    from jaxbroncho.airways import build_airway, get_case
    from jaxbroncho.airways.mesh import export_mesh
    from jaxbroncho.airways.report import airway_report
    from jaxbroncho.airways.show import draw_tree

    print(
        f"[1/2] airway '{args.case}': growing the tree and baking its SDF "
        "(cached after the first run)"
    )
    airway = build_airway(get_case(args.case))
    draw_tree(airway, str(out / "tree.png"))
    mesh = airway.mesh()
    export_mesh(mesh, str(out / "tree.stl"))
    report = airway_report(airway, samples=50_000, mesh=False)
    report["mesh_watertight"] = bool(mesh.is_watertight)
    (out / "airway_report.json").write_text(json.dumps(report, indent=1))
    print(f"      wrote {out / 'tree.png'}, {out / 'tree.stl'}, {out / 'airway_report.json'}")

    print("[2/2] later stages (rendering, environment, training) are not installed yet")
    print(
        json.dumps(
            {
                "case": args.case,
                "branches": report["branches"],
                "max_generation": report["max_generation"],
                "tasks": report["tasks"],
            }
        )
    )


if __name__ == "__main__":
    main()
