"""The airway model every later layer reads: tree, capsules, baked SDF, tasks.

``build_airway(config)`` grows the tree, checks the grid fits in memory,
bakes the SDF (cached on disk, keyed by the config) and returns one
immutable ``Airway``; for an imported airway (``config.source``, a case file
written by ``save_case``) it loads the file instead. Knows nothing of robots,
cameras or RL.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from jaxbroncho.airways import sdf as sdf_lib
from jaxbroncho.airways import tasks as tasks_lib
from jaxbroncho.airways.config import (
    CASE_FORMAT,
    AirwayConfig,
    case_file_meta,
    get_case,
    is_case_file,
)
from jaxbroncho.airways.generator import generate_tree
from jaxbroncho.airways.tree import AirwayTree

CACHE_VERSION = 2  # bump whenever the generator or the bake changes
MIN_BLEND = 0.5e-3  # metres; keeps the grid's interpolation error small at junctions
MAX_BLEND = 3.0e-3


@struct.dataclass
class Airway:
    """One anatomy, ready for simulation.

    Attributes:
      tree: the branches (see ``AirwayTree``).
      caps: the capsule set of the analytic SDF.
      grid: the baked SDF grid (negative in the lumen, metres).
      entry: (3,) float, metres: the insertion point (top of the trachea).
      entry_dir: (3,) float: unit insertion direction (down the trachea).
      config: the config it was built from (static).
      stats: growth statistics (static).
    """

    tree: AirwayTree
    caps: sdf_lib.Capsules
    grid: sdf_lib.SDFGrid
    entry: jax.Array
    entry_dir: jax.Array
    config: AirwayConfig = struct.field(pytree_node=False)
    stats: dict = struct.field(pytree_node=False, default_factory=dict)

    def task(self, name: str) -> tasks_lib.ReferencePath:
        """The reference path of a named task ('UL5', 'UR5', 'LL5' or 'LOBE:GEN[:RULE]')."""
        spec = tasks_lib.task_spec(name)
        return tasks_lib.reference_path(self.tree, tasks_lib.select_target(self.tree, spec))

    def mesh(self, factor: int = 2, progress: bool = True):
        """The lumen surface as a watertight ``trimesh.Trimesh`` (see ``mesh.py``).

        ``progress`` shows the SDF sampling's progress bar on stderr.
        """
        from jaxbroncho.airways.mesh import grid_mesh

        return grid_mesh(self.grid, factor, progress)


def tree_capsules(tree: AirwayTree, blend: float) -> sdf_lib.Capsules:
    """Capsule segments of every branch, with blend radius ``blend * r`` (clipped)."""
    pts, rad = np.asarray(tree.points), np.asarray(tree.radius)
    k = np.clip(blend * rad[:, 0], MIN_BLEND, MAX_BLEND)
    return sdf_lib.Capsules(
        a=jnp.asarray(pts[:, :-1]),
        b=jnp.asarray(pts[:, 1:]),
        ra=jnp.asarray(rad[:, :-1]),
        rb=jnp.asarray(rad[:, 1:]),
        k=jnp.asarray(k, jnp.float32),
    )


def cache_dir() -> Path:
    root = os.environ.get("JAXBRONCHO_CACHE", os.path.join(Path.home(), ".cache", "jaxbroncho"))
    return Path(root) / "airways"


def _cache_key(cfg: AirwayConfig) -> str:
    fields = dataclasses.asdict(cfg)
    if not fields["source"]:  # generated trees keep the keys they had before imports
        del fields["source"]
    blob = json.dumps({"v": CACHE_VERSION, **fields}, sort_keys=True)
    return hashlib.sha1(blob.encode()).hexdigest()[:16]


def _load_grid(path: Path) -> sdf_lib.SDFGrid | None:
    try:
        with np.load(path) as z:
            return sdf_lib.SDFGrid(**{k: jnp.asarray(z[k]) for k in z.files})
    except (OSError, ValueError, KeyError):
        return None


def _save_grid(path: Path, grid: sdf_lib.SDFGrid) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    # A name of this process's own: two processes baking the same airway at
    # once (parallel test workers, two jobs) must not write one temporary file.
    tmp = path.with_name(f"{path.stem}.{os.getpid()}.tmp.npz")
    np.savez(tmp, **{f.name: np.asarray(getattr(grid, f.name)) for f in dataclasses.fields(grid)})
    os.replace(tmp, path)  # atomic: a killed bake never leaves a broken cache


def build_airway(
    config: AirwayConfig | str = "default", cache: bool = True, progress: bool = True
) -> Airway:
    """Grow, bake and assemble one anatomy.

    Args:
      config: an ``AirwayConfig`` or the name of a case ('default', 'case1'...).
      cache: reuse (and store) the baked grid in ``$JAXBRONCHO_CACHE``.
      progress: show the bake's progress bar on stderr (only when it bakes).
    Raises:
      ValueError: for an unknown case or a grid that would exceed
        ``config.max_grid_bytes``.
    """
    cfg = get_case(config) if isinstance(config, str) else config
    if cfg.source:
        if not is_case_file(cfg.source):
            raise ValueError(
                f"airway {cfg.name!r} was imported from {cfg.source!r} and not saved; build it "
                "from its case file (python -m jaxbroncho.airways.load ... --out CASE.npz)")
        return load_case(cfg.source)
    tree, stats = generate_tree(cfg)
    caps = tree_capsules(tree, cfg.blend)
    path = cache_dir() / f"{cfg.name}-{_cache_key(cfg)}.npz"
    grid = _load_grid(path) if cache else None
    if grid is None:
        try:
            grid = sdf_lib.bake_capsules(caps, spacing=cfg.grid_spacing, band=cfg.grid_band,
                                         max_bytes=cfg.max_grid_bytes, progress=progress)
        except sdf_lib.GridTooLarge as err:
            raise ValueError(
                f"AirwayConfig.grid_spacing = {cfg.grid_spacing} m needs {err.nbytes / 2**30:.2f} "
                f"GiB for the SDF grid, over max_grid_bytes = {err.limit / 2**30:.2f} GiB; use a "
                "coarser grid_spacing, a narrower grid_band or a lower max_generation") from None
        if cache:
            _save_grid(path, grid)
    trachea = np.asarray(tree.points[0])
    axis = trachea[-1] - trachea[0]
    return Airway(
        tree=tree,
        caps=caps,
        grid=grid,
        entry=jnp.asarray(trachea[0], jnp.float32),
        entry_dir=jnp.asarray(axis / np.linalg.norm(axis), jnp.float32),
        config=cfg,
        stats=stats,
    )


CASE_VERSION = 1
_TREE_FIELDS = ("points", "radius", "parent", "children", "generation", "lobe")
_GRID_FIELDS = ("origin", "spacing", "table", "subtable", "pool", "far", "band")


def save_case(airway: Airway, path: str) -> None:
    """Write an airway (an imported one) as a case file that ``--case PATH`` reads.

    One ``.npz`` (no pickles): the tree's and the grid's arrays, the entry
    pose, and a JSON ``meta`` entry with the config and the import's
    statistics. Written to a temporary name and renamed, so a killed write
    never leaves a broken case.
    """
    if not is_case_file(path):
        raise ValueError(f"case file {path!r}: the name must end in .npz")
    cfg = dataclasses.asdict(airway.config)
    del cfg["source"]
    meta = {"format": CASE_FORMAT, "version": CASE_VERSION, "config": cfg,
            "stats": airway.stats}
    arrays = {f"tree_{k}": np.asarray(getattr(airway.tree, k)) for k in _TREE_FIELDS}
    arrays.update({f"grid_{k}": np.asarray(getattr(airway.grid, k)) for k in _GRID_FIELDS})
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f"{out.stem}.{os.getpid()}.tmp.npz")
    np.savez_compressed(tmp, meta=np.asarray(json.dumps(meta)), entry=np.asarray(airway.entry),
                        entry_dir=np.asarray(airway.entry_dir), **arrays)
    os.replace(tmp, out)


def load_case(path: str) -> Airway:
    """The airway of a case file written by ``save_case``.

    Its ``caps`` (the analytic field's capsules) are the tubes of the
    imported centerlines and radii, an approximation of the lumen: the grid,
    from the mask's distance transform, is the airway that physics and
    rendering use.

    Raises:
      ValueError: a missing or foreign file, or one of a newer format.
    """
    meta = case_file_meta(path)
    if meta.get("version", 0) > CASE_VERSION:
        raise ValueError(f"case file {path!r} has format version {meta['version']}, newer than "
                         f"this jaxbroncho's {CASE_VERSION}")
    with np.load(path, allow_pickle=False) as z:
        missing = [k for k in ("entry", "entry_dir", *(f"tree_{f}" for f in _TREE_FIELDS),
                               *(f"grid_{f}" for f in _GRID_FIELDS)) if k not in z.files]
        if missing:
            raise ValueError(f"case file {path!r} lacks {', '.join(missing)}")
        tree = AirwayTree(**{k: jnp.asarray(z[f"tree_{k}"]) for k in _TREE_FIELDS})
        grid = sdf_lib.SDFGrid(**{k: jnp.asarray(z[f"grid_{k}"]) for k in _GRID_FIELDS})
        entry, entry_dir = jnp.asarray(z["entry"]), jnp.asarray(z["entry_dir"])
    cfg = AirwayConfig(**meta["config"], source=os.path.abspath(path))
    return Airway(tree=tree, caps=tree_capsules(tree, cfg.blend), grid=grid, entry=entry,
                  entry_dir=entry_dir, config=cfg, stats=meta.get("stats", {}))
