"""The targets an environment can draw, stacked for indexing under jit.

A ``TaskTable`` holds T reference paths (T = 1 for a fixed task on one
anatomy) padded to ``MAX_PATH`` branches, with each path branch's centerline
polyline, so the reward can find the current branch without leaving jit.
With several anatomies (domain randomisation, ``EnvConfig.anatomies``) each
row also carries its anatomy's index and insertion pose, all in the
combined grid's world frame (``airways.combine_grids``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from jaxbroncho.airways import LOBE_NAMES, Airway
from jaxbroncho.airways.tasks import MIN_PATH_DIAMETER, reference_path, select_target, task_spec
from jaxbroncho.env.config import RANDOM, EnvConfig


@struct.dataclass
class TaskTable:
    """T stacked reference paths.

    Attributes:
      ends: (T, K, 3) float, m: g_k, end of the k-th path branch.
      starts: (T, K, 3) float, m: start of the k-th path branch.
      lines: (T, K, P, 3) float, m: centerline of the k-th path branch.
      num: (T,) int32: branches on each path (target generation + 1).
      target: (T, 3) float, m: target points.
      length: (T,) float, m: reference path lengths.
      branch: (T,) int32: target branch ids in the tree.
      radius: (T, K) float, m: mean lumen radius of the k-th path branch
        (padding repeats the target branch's).
      entry: (T, 3) float, m: insertion point of the row's anatomy.
      entry_dir: (T, 3) float: unit insertion direction of the row's anatomy.
      anatomy: (T,) int32: which anatomy the row's path runs in.
    """

    ends: jax.Array
    starts: jax.Array
    lines: jax.Array
    num: jax.Array
    target: jax.Array
    length: jax.Array
    branch: jax.Array
    radius: jax.Array
    entry: jax.Array
    entry_dir: jax.Array
    anatomy: jax.Array

    @property
    def size(self) -> int:
        return int(self.num.shape[0])


def target_branches(airway: Airway, config: EnvConfig) -> list[int]:
    """Target branch ids for the config's task (one, or all random candidates)."""
    tree = airway.tree
    if config.task != RANDOM:
        return [select_target(tree, task_spec(config.task))]
    gen, lobe = np.asarray(tree.generation), np.asarray(tree.lobe)
    rad = np.asarray(tree.radius)
    g0, g1 = config.random_generations
    lobes = [LOBE_NAMES.index(name) for name in config.random_lobes]
    ids = [
        int(i)
        for i in np.flatnonzero((gen >= g0) & (gen <= g1) & np.isin(lobe, lobes))
        if min(2 * rad[j].min() for j in tree.ancestors(i)) >= MIN_PATH_DIAMETER
    ]
    if not ids:
        raise ValueError(
            f"no random targets in generations {config.random_generations} of "
            f"{config.random_lobes} wide enough for the endoscope"
        )
    return ids


def task_table(
    airway: Airway, branches: list[int], shift=(0.0, 0.0, 0.0), anatomy: int = 0
) -> TaskTable:
    """Stack the reference paths to ``branches`` of ``airway``.

    Args:
      airway: the anatomy.
      branches: target branch ids in its tree.
      shift: (3,) m: where the anatomy sits in the env's grid
        (``combine_grids``); added to every point.
      anatomy: the anatomy's index, stored in each row.
    """
    shift = np.asarray(shift, np.float64)
    pts = np.asarray(airway.tree.points) + shift
    mean_radius = np.asarray(airway.tree.radius).mean(axis=1)
    rows = []
    for b in branches:
        path = reference_path(airway.tree, b)
        ids = np.asarray(path.branches)
        n = int(path.num)
        target = np.asarray(path.target) + shift
        lines = np.repeat(target[None, None], len(ids), 0).repeat(pts.shape[1], 1)
        lines[:n] = pts[ids[:n]]
        radius = np.full(len(ids), mean_radius[b])
        radius[:n] = mean_radius[ids[:n]]
        rows.append((
            np.asarray(path.ends) + shift, np.asarray(path.starts) + shift, lines, path.num,
            target, path.length, b, radius,
        ))
    cols = list(zip(*rows, strict=True))
    f32 = lambda x: jnp.asarray(np.stack(x), jnp.float32)  # noqa: E731
    t = len(rows)
    return TaskTable(
        ends=f32(cols[0]),
        starts=f32(cols[1]),
        lines=f32(cols[2]),
        num=jnp.stack([jnp.asarray(x) for x in cols[3]]),
        target=f32(cols[4]),
        length=jnp.stack([jnp.asarray(x) for x in cols[5]]),
        branch=jnp.asarray(cols[6], jnp.int32),
        radius=f32(cols[7]),
        entry=jnp.asarray(np.tile(np.asarray(airway.entry) + shift, (t, 1)), jnp.float32),
        entry_dir=jnp.asarray(np.tile(np.asarray(airway.entry_dir), (t, 1)), jnp.float32),
        anatomy=jnp.full((t,), anatomy, jnp.int32),
    )


def concat_tables(tables: list[TaskTable]) -> TaskTable:
    """The rows of several tables (one per anatomy) in one table."""
    return jax.tree.map(lambda *cols: jnp.concatenate(cols), *tables)
