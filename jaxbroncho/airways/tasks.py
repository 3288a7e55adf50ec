"""Navigation targets and their reference paths through the tree.

A task is a target branch at generation k in a named lobe, chosen by a
deterministic rule so that a tree always gives the same task. Its reference
path is the chain of branches from the trachea to the target, with the
branch end points g_k that the paper's reward steers towards, padded to a
fixed length so the environment can index it under jit.

Knows nothing of SDFs, robots or rendering.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from jaxbroncho.airways.config import LOBE_NAMES, MAX_SUPPORTED_GENERATION
from jaxbroncho.airways.tree import AirwayTree
from jaxbroncho.checks import check_number

# The paper's three tasks: 5th-generation targets in the upper-left,
# upper-right and lower-left lobes. Upper-lobe targets are the most cranial
# (apical) candidates, the lower-lobe target the most caudal (basal) one.
NAMED_TASKS = {
    "UL5": ("LUL", 5, "apical"),
    "UR5": ("RUL", 5, "apical"),
    "LL5": ("LLL", 5, "basal"),
}
RULES = ("apical", "basal", "lateral", "first")
MIN_PATH_DIAMETER = 3.0e-3  # the endoscope (2.63 mm) must fit the whole path
MAX_PATH = MAX_SUPPORTED_GENERATION + 1


@struct.dataclass
class ReferencePath:
    """The reference path to one target, padded to ``MAX_PATH`` branches.

    Attributes:
      branches: (MAX_PATH,) int32: branch ids from the trachea, -1 padded.
      starts: (MAX_PATH, 3) float, metres: start point of each path branch
        (padding repeats the target).
      ends: (MAX_PATH, 3) float, metres: the g_k of the reward, the end point
        of the k-th branch of the path (padding repeats the target).
      length: () float, metres: centerline length from the entry to the target.
      target: (3,) float, metres: the target point (end of the last branch).
      num: () int32: number of branches on the path (target generation + 1).
      centerline: (M, 3) float, metres: the path's centerline points, entry to
        target (for drawing and reference-following).
    """

    branches: jax.Array
    starts: jax.Array
    ends: jax.Array
    length: jax.Array
    target: jax.Array
    num: jax.Array
    centerline: jax.Array


@dataclasses.dataclass(frozen=True)
class TaskSpec:
    """A target at ``generation`` in ``lobe``, picked by ``rule``.

    rule: 'apical' (most cranial end point), 'basal' (most caudal), 'lateral'
    (farthest from the midline) or 'first' (lowest branch id).
    """

    lobe: str
    generation: int
    rule: str = "apical"

    def __post_init__(self):
        if self.lobe not in LOBE_NAMES[1:]:
            raise ValueError(f"TaskSpec.lobe {self.lobe!r} unknown; use one of {LOBE_NAMES[1:]}")
        check_number("TaskSpec", "generation", self.generation, 1, MAX_SUPPORTED_GENERATION,
                     integer=True)
        if self.rule not in RULES:
            raise ValueError(f"TaskSpec.rule {self.rule!r} unknown; use one of {RULES}")


def task_spec(name: str) -> TaskSpec:
    """The spec of a named task (UL5, UR5, LL5) or of 'LOBE:GEN[:RULE]'."""
    if name in NAMED_TASKS:
        return TaskSpec(*NAMED_TASKS[name])
    parts = name.split(":")
    if len(parts) in (2, 3) and parts[1].isdigit():
        return TaskSpec(parts[0], int(parts[1]), *(parts[2:] or ["apical"]))
    raise ValueError(
        f"unknown task {name!r}; use one of {', '.join(NAMED_TASKS)} or 'LOBE:GEN[:RULE]' "
        f"with LOBE in {LOBE_NAMES[1:]}"
    )


def candidates(tree: AirwayTree, spec: TaskSpec) -> np.ndarray:
    """Branch ids at the spec's generation and lobe whose whole path fits the endoscope."""
    gen, lobe = np.asarray(tree.generation), np.asarray(tree.lobe)
    rad = np.asarray(tree.radius)
    ids = np.flatnonzero((gen == spec.generation) & (lobe == LOBE_NAMES.index(spec.lobe)))
    return np.array(
        [i for i in ids if min(2 * rad[j].min() for j in tree.ancestors(i)) >= MIN_PATH_DIAMETER],
        dtype=int,
    )


def select_target(tree: AirwayTree, spec: TaskSpec) -> int:
    """The target branch of ``spec`` in ``tree`` (deterministic)."""
    ids = candidates(tree, spec)
    if ids.size == 0:
        raise ValueError(
            f"the tree has no generation-{spec.generation} branch in {spec.lobe} "
            f"wide enough ({MIN_PATH_DIAMETER * 1e3:.1f} mm) for the endoscope"
        )
    end = np.asarray(tree.points)[ids, -1]
    score = {
        "apical": end[:, 2],
        "basal": -end[:, 2],
        "lateral": np.abs(end[:, 0]),
        "first": -ids.astype(float),
    }[spec.rule]
    return int(ids[np.argmax(score)])


def reference_path(tree: AirwayTree, target_branch: int) -> ReferencePath:
    """The padded reference path from the trachea entry to ``target_branch``'s end."""
    path = tree.ancestors(target_branch)
    pts = np.asarray(tree.points, np.float64)
    n = len(path)
    branches = -np.ones(MAX_PATH, np.int32)
    branches[:n] = path
    starts = np.repeat(pts[path[-1], -1][None], MAX_PATH, 0)
    ends = starts.copy()
    starts[:n] = pts[path, 0]
    ends[:n] = pts[path, -1]
    line = np.concatenate([pts[path[0]]] + [pts[b, 1:] for b in path[1:]])
    length = float(np.linalg.norm(np.diff(line, axis=0), axis=-1).sum())
    return ReferencePath(
        branches=jnp.asarray(branches),
        starts=jnp.asarray(starts, jnp.float32),
        ends=jnp.asarray(ends, jnp.float32),
        length=jnp.asarray(length, jnp.float32),
        target=jnp.asarray(pts[path[-1], -1], jnp.float32),
        num=jnp.asarray(n, jnp.int32),
        centerline=jnp.asarray(line, jnp.float32),
    )
