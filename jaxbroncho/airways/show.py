"""``python -m jaxbroncho.airways.show --case default --out tree.png [--mesh tree.stl]``.

Draws the tree like the paper's Fig. 2(a): centerlines coloured by
generation (line width by diameter) in a frontal and a lateral view, lobe
labels, and the UL5 / UR5 / LL5 targets with their reference paths.
"""

from __future__ import annotations

import argparse

import numpy as np

from jaxbroncho.airways.airway import Airway, build_airway
from jaxbroncho.airways.config import CASES, LOBE_NAMES, get_case
from jaxbroncho.airways.tasks import NAMED_TASKS


def draw_tree(airway: Airway, path: str, tasks=tuple(NAMED_TASKS)) -> None:
    """Write a two-view picture of ``airway`` to ``path`` (PNG, PDF or SVG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib import cm

    tree = airway.tree
    pts = np.asarray(tree.points) * 1e3
    rad = np.asarray(tree.radius) * 1e3
    gen = np.asarray(tree.generation)
    lobe = np.asarray(tree.lobe)
    gmax = int(gen.max())
    cmap = matplotlib.colormaps["viridis"].resampled(gmax + 1)
    fig, axes = plt.subplots(1, 2, figsize=(13, 7.5), gridspec_kw={"width_ratios": [1.6, 1]})
    views = (("frontal (x: patient left, z: cranial)", 0), ("lateral (y: anterior)", 1))
    paths = {}
    for name in tasks:
        try:
            paths[name] = np.asarray(airway.task(name).centerline) * 1e3
        except ValueError:  # the tree has no such target (an imported one)
            pass
    for ax, (title, h) in zip(axes, views, strict=True):
        order = np.argsort(-gen)  # draw the trachea last, on top
        for i in order[::-1]:
            ax.plot(
                pts[i, :, h],
                pts[i, :, 2],
                color=cmap(gen[i]),
                lw=max(0.4, rad[i, 0] * 0.9),
                solid_capstyle="round",
            )
        for name, line in paths.items():
            ax.plot(line[:, h], line[:, 2], color="crimson", lw=0.8, ls="--", alpha=0.8)
            ax.plot(line[-1, h], line[-1, 2], marker="*", ms=16, color="crimson", mec="k")
            ax.annotate(
                name,
                (line[-1, h], line[-1, 2]),
                xytext=(6, 6),
                textcoords="offset points",
                fontsize=11,
                weight="bold",
                color="crimson",
            )
        for lab in range(1, len(LOBE_NAMES)):
            sel = lobe == lab
            if np.any(sel):
                c = pts[sel].reshape(-1, 3).mean(0)
                ax.text(
                    c[h],
                    c[2],
                    LOBE_NAMES[lab],
                    fontsize=12,
                    ha="center",
                    va="center",
                    bbox=dict(boxstyle="round", fc="white", alpha=0.7),
                )
        ax.set_aspect("equal")
        ax.set_title(title)
        ax.set_xlabel("x (mm)" if h == 0 else "y (mm)")
        ax.set_ylabel("z (mm)")
        ax.grid(alpha=0.2)
    sm = cm.ScalarMappable(cmap=cmap, norm=plt.Normalize(-0.5, gmax + 0.5))
    fig.colorbar(sm, ax=axes, ticks=range(gmax + 1), label="generation", shrink=0.8)
    origin = "imported" if airway.config.source else f"seed {airway.config.seed}"
    fig.suptitle(
        f"airway '{airway.config.name}' ({origin}): "
        f"{tree.num_branches} branches, generations 0-{gmax}"
    )
    fig.savefig(path, dpi=130)
    plt.close(fig)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--case", default="default",
                    help=f"one of {', '.join(CASES)}, or an imported case file (.npz)")
    ap.add_argument("--seed", type=int, default=None, help="override the case's seed")
    ap.add_argument("--out", default="tree.png", help="picture to write")
    ap.add_argument("--mesh", default=None, help="also write the surface mesh (.stl/.obj/.ply)")
    args = ap.parse_args(argv)
    try:
        cfg = get_case(args.case) if args.seed is None else get_case(args.case, seed=args.seed)
    except (ValueError, FileNotFoundError) as err:
        raise SystemExit(f"airways.show: {err}") from None
    if args.mesh:
        from jaxbroncho.airways.mesh import MESH_FORMATS

        if not args.mesh.lower().endswith(MESH_FORMATS):
            raise SystemExit(f"--mesh {args.mesh!r}: use one of {', '.join(MESH_FORMATS)}")
    airway = build_airway(cfg)
    draw_tree(airway, args.out)
    print(f"wrote {args.out}")
    if args.mesh:
        from jaxbroncho.airways.mesh import export_mesh

        mesh = airway.mesh()
        export_mesh(mesh, args.mesh)
        print(f"wrote {args.mesh} ({len(mesh.faces)} faces, watertight={mesh.is_watertight})")


if __name__ == "__main__":
    main()
