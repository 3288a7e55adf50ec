"""Centerline tree of a lumen mask: skeleton, branches, generations and lobes.

Owns the path from a binary lumen mask on an isotropic lattice (with its
signed distance) to an ``AirwayTree``: 3-D thinning (scikit-image's
``skeletonize``, Lee et al. 1994), the skeleton's 26-neighbour voxel graph cut
to a tree (its minimum spanning tree: thinning leaves small triangles at
diagonal steps), spurs pruned, the root at the top of the trachea, branches
between branch points, radii from the distance transform, generations by
branching order and lobe labels (rules in ``label_lobes``).

Knows nothing of file formats, SDF grids, robots or rendering.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import warnings

import jax.numpy as jnp
import numpy as np
from scipy import ndimage, sparse
from scipy.sparse import csgraph

from jaxbroncho.airways.config import CENTRAL, LLL, LUL, RLL, RML, RUL
from jaxbroncho.airways.tree import AirwayTree

# The 13 "forward" offsets of the 26-neighbourhood (the other 13 are their negatives).
_OFFSETS = np.array(
    [o for o in itertools.product((-1, 0, 1), repeat=3) if o > (0, 0, 0)], np.int64
)
# Lobe rule direction: anterior and cranial (world y and z), see ``label_lobes``.
_UPPER = np.array([0.0, 1.0, 1.0]) / math.sqrt(2.0)


class AirwayImportWarning(UserWarning):
    """Something in an imported airway was repaired or guessed (the message says what)."""


@dataclasses.dataclass
class Skeleton:
    """The pruned skeleton as chains of voxels between end and branch points.

    Attributes:
      coords: (n, 3) int: skeleton voxel indices.
      radius: (n,) float, metres: lumen radius (distance to the wall) at each voxel.
      chains: chain id -> (n_k,) int array of voxel ids, end to end.
      spurs: number of spurs pruned.
    """

    coords: np.ndarray
    radius: np.ndarray
    chains: dict[int, np.ndarray]
    spurs: int = 0

    def ends(self) -> dict[int, list[int]]:
        """Node (voxel id at a chain end) -> ids of the chains meeting there."""
        out: dict[int, list[int]] = {}
        for cid, c in self.chains.items():
            out.setdefault(int(c[0]), []).append(cid)
            out.setdefault(int(c[-1]), []).append(cid)
        return out

    def length(self, cid: int, spacing: float) -> float:
        """Arc length of a chain, metres."""
        p = self.coords[self.chains[cid]].astype(np.float64)
        return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum()) * spacing


def _voxel_tree(skel: np.ndarray) -> tuple[np.ndarray, sparse.csr_matrix]:
    """Skeleton voxels (n, 3) and the minimum spanning tree of their 26-neighbour graph."""
    coords = np.argwhere(skel)
    lin = np.ravel_multi_index(coords.T, skel.shape)  # sorted: argwhere is C order
    rows, cols, w = [], [], []
    for off in _OFFSETS:
        nb = coords + off
        ok = np.all((nb >= 0) & (nb < skel.shape), axis=1)
        lin_nb = np.ravel_multi_index(nb[ok].T, skel.shape)
        pos = np.minimum(np.searchsorted(lin, lin_nb), len(lin) - 1)
        hit = lin[pos] == lin_nb
        rows.append(np.flatnonzero(ok)[hit])
        cols.append(pos[hit])
        w.append(np.full(int(hit.sum()), float(np.linalg.norm(off))))
    n = len(coords)
    graph = sparse.coo_matrix(
        (np.concatenate(w), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n)
    ).tocsr()
    mst = csgraph.minimum_spanning_tree(graph)
    return coords, (mst + mst.T).tocsr()


def _chains(adj: sparse.csr_matrix, keep: np.ndarray) -> dict[int, np.ndarray]:
    """Split a tree (voxel adjacency) into chains between nodes of degree != 2."""
    deg = np.diff(adj.indptr)
    nbrs = np.split(adj.indices, adj.indptr[1:-1])
    chains, seen = {}, set()
    for u in np.flatnonzero(keep & (deg != 2)):
        for v in nbrs[u]:
            if (u, v) in seen:
                continue
            path, prev, cur = [u], u, v
            while deg[cur] == 2:
                path.append(cur)
                a, b = nbrs[cur]
                prev, cur = cur, (b if a == prev else a)
            path.append(cur)
            seen.add((path[-1], path[-2]))
            chains[len(chains)] = np.asarray(path)
    return chains


def skeleton_chains(
    mask: np.ndarray, sdf: np.ndarray, spacing: float, spur_ratio: float, spur_min: float
) -> Skeleton:
    """Skeletonise ``mask`` and prune its spurs.

    A terminal chain (from an end point to a branch point) is a spur when it
    is shorter than ``spur_ratio * r + spur_min``, r being the lumen radius
    at its branch point: a bump in the wall grows a spur about as long as the
    radius, while a real terminal branch reaches past the parent's wall.
    Spurs go shortest first, one per branch point per round, and a branch
    point left with two chains joins them, until none is left.

    Args:
      mask: (nx, ny, nz) bool: the lumen, isotropic voxels.
      sdf: (nx, ny, nz) float, metres: its signed distance (negative inside),
        unsmoothed; the lumen radius at a skeleton voxel is the largest
        distance to the wall among it and its 26 neighbours (the skeleton
        can sit half a voxel off the medial axis).
      spacing: metres: the voxel edge.
      spur_ratio, spur_min: the spur rule above [-, metres].
    Raises:
      ValueError: when the skeleton is empty (a lumen thinner than a voxel).
    """
    from skimage.morphology import skeletonize

    skel = skeletonize(mask).astype(bool)
    if not skel.any():
        raise ValueError("the airway mask thins to an empty skeleton: is it thinner than a voxel?")
    coords, adj = _voxel_tree(skel)
    n_comp, comp = csgraph.connected_components(adj, directed=False)
    keep = comp == np.argmax(np.bincount(comp))
    near = coords[:, None, :] + np.concatenate([_OFFSETS, -_OFFSETS, [[0, 0, 0]]])[None]
    near = np.clip(near, 0, np.asarray(sdf.shape) - 1)
    # On the medial axis the nearest outside voxel centre is the closest of
    # many, so it lies about on the wall, not half a voxel past it as at a
    # flat wall (where the SDF's half-voxel correction is right): add it back.
    depth = 0.5 * spacing - sdf[near[..., 0], near[..., 1], near[..., 2]].min(axis=1)
    radius = np.maximum(depth, 0.5 * spacing).astype(np.float64)
    sk = Skeleton(coords, radius, _chains(adj, keep))
    if len(sk.chains) == 0:  # a single voxel
        sk.chains = {0: np.flatnonzero(keep)[:1].repeat(2)}
    changed = True
    while changed:
        changed = False
        ends = sk.ends()
        spurs = []
        for cid, c in sk.chains.items():
            a, b = int(c[0]), int(c[-1])
            for leaf, joint in ((a, b), (b, a)):
                if len(ends[leaf]) == 1 and len(ends[joint]) >= 3:
                    limit = spur_ratio * sk.radius[joint] + spur_min
                    length = sk.length(cid, spacing)
                    if length < limit:
                        spurs.append((length, cid, joint))
        done = set()
        for _, cid, joint in sorted(spurs):
            if joint not in done:
                del sk.chains[cid]
                done.add(joint)
                sk.spurs += 1
                changed = True
        _join_through(sk)
    return sk


def _join_through(sk: Skeleton) -> None:
    """Join the two chains at every node where exactly two meet (in place)."""
    while True:
        ends = sk.ends()
        node = next((n for n, c in ends.items() if len(c) == 2 and c[0] != c[1]), None)
        if node is None:
            return
        i, j = ends[node]
        a, b = sk.chains.pop(i), sk.chains.pop(j)
        a = a if a[-1] == node else a[::-1]
        b = b if b[0] == node else b[::-1]
        sk.chains[max([i, j, *sk.chains]) + 1] = np.concatenate([a, b[1:]])


def find_root(sk: Skeleton, spacing: float, near: np.ndarray | None = None) -> int:
    """The voxel id of the tree's root, the top end of the trachea.

    Automatic rule: the end point of the widest terminal chain (median lumen
    radius); among terminal chains at least 80% as wide, the most cranial
    (highest world z) end. With ``near`` (3,) (a point in voxel index
    units), the end point nearest to it.
    """
    ends = sk.ends()
    leaves = [n for n, c in ends.items() if len(c) == 1]
    if not leaves:
        raise ValueError("the airway skeleton has no end point to root the tree at")
    pts = sk.coords[leaves].astype(np.float64)
    if near is not None:
        return int(leaves[int(np.argmin(np.linalg.norm(pts - near, axis=1)))])
    width = np.array([np.median(sk.radius[sk.chains[ends[n][0]]]) for n in leaves])
    ok = width >= 0.8 * width.max()
    z = np.where(ok, pts[:, 2], -np.inf)
    return int(leaves[int(np.argmax(z))])


@dataclasses.dataclass
class Branches:
    """The rooted tree of chains: voxel paths, parents, children, generations."""

    paths: list[np.ndarray]  # voxel ids, proximal to distal
    parent: np.ndarray  # (nb,) int, -1 for the root
    children: list[list[int]]
    generation: np.ndarray  # (nb,) int
    dropped: int  # children beyond two at a branch point, left out


def root_tree(sk: Skeleton, root: int) -> Branches:
    """Orient the chains away from ``root``, breadth first (parents before children).

    The tree is binary like a generated one: at a branch point with more
    than two children (rare; thinning makes two close branch points of a
    trifurcation), the two with the longest subtrees are kept and the others
    left out of the tree with a warning (their lumen stays in the SDF).
    """
    ends = sk.ends()
    at_node: dict[int, list[int]] = ends
    first = at_node[root][0]
    c = sk.chains[first]
    paths = [c if c[0] == root else c[::-1]]
    parent, children, gen = [-1], [[]], [0]
    dropped = 0
    queue = [0]
    used = {first}

    def subtree_length(cid, start):
        total, stack = 0.0, [(cid, start)]
        while stack:
            k, s = stack.pop()
            path = sk.chains[k] if sk.chains[k][0] == s else sk.chains[k][::-1]
            total += len(path)
            stack.extend((m, int(path[-1])) for m in at_node[int(path[-1])] if m != k)
        return total

    while queue:
        b = queue.pop(0)
        tip = int(paths[b][-1])
        kids = [k for k in at_node[tip] if k not in used]
        if len(kids) > 2:
            kids.sort(key=lambda k: -subtree_length(k, tip))
            dropped += len(kids) - 2
            used.update(kids[2:])
            kids = kids[:2]
        for k in kids:
            used.add(k)
            ck = sk.chains[k]
            paths.append(ck if ck[0] == tip else ck[::-1])
            parent.append(b)
            children.append([])
            gen.append(gen[b] + 1)
            children[b].append(len(paths) - 1)
            queue.append(len(paths) - 1)
    if dropped:
        warnings.warn(
            f"{dropped} branch(es) left out of the tree at branch points with more than two "
            "children (their lumen stays in the SDF)", AirwayImportWarning, stacklevel=2)
    return Branches(paths, np.asarray(parent), children, np.asarray(gen), dropped)


def _smooth(p: np.ndarray, window: int) -> np.ndarray:
    """Moving average of a polyline (m, 3) with its end points kept."""
    if len(p) <= 2 or window <= 1:
        return p
    k = min(window, len(p) - 1 - (len(p) % 2 == 0))
    k = k if k % 2 == 1 else k - 1
    if k <= 1:
        return p
    pad = np.concatenate([np.repeat(p[:1], k // 2, 0), p, np.repeat(p[-1:], k // 2, 0)])
    out = ndimage.uniform_filter1d(pad, k, axis=0)[k // 2 : k // 2 + len(p)]
    out[0], out[-1] = p[0], p[-1]
    return out


def _resample(p: np.ndarray, values: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """``n`` points evenly spaced in arc length along ``p`` (m, 3), and ``values`` there."""
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
    if s[-1] <= 0.0:  # a degenerate (one-voxel) chain
        return np.repeat(p[:1], n, 0), np.repeat(values[:1], n)
    t = np.linspace(0.0, s[-1], n)
    pts = np.stack([np.interp(t, s, p[:, d]) for d in range(3)], 1)
    return pts, np.interp(t, s, values)


def _arc(p: np.ndarray) -> np.ndarray:
    """(m,) arc length along a polyline (m, 3), from 0."""
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])


def _line_fit(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(point, unit direction) of the least-squares line through points (m, 3), m >= 2."""
    c = p.mean(0)
    _, _, vt = np.linalg.svd(p - c, full_matrices=False)
    d = vt[0]
    return c, d if d @ (p[-1] - p[0]) >= 0 else -d


def _nearest_to_lines(lines) -> np.ndarray:
    """(3,) the point nearest (least squares) to lines [(point, unit direction), ...]."""
    a, b = np.zeros((3, 3)), np.zeros(3)
    for c, d in lines:
        m = np.eye(3) - np.outer(d, d)
        a += m
        b += m @ c
    return np.linalg.solve(a, b)


def relocate_junction(parent: np.ndarray, kids: list[np.ndarray], reach: float):
    """Move a skeleton branch point to where its branches' straight parts meet.

    Thinning puts the branch point of a bifurcation downstream of the
    geometric one, where the lumens of the two children part (about a
    radius further for the acute angles of the airways), and bends the
    skeleton towards it: the children's skeletons then run up to 1.3 mm off
    the true centerlines within a few millimetres of the junction (the
    default tree's round trip). The branch point is moved to the point
    nearest (least squares) to the lines fitted to the parent's and the
    children's paths between ``reach`` and 3 ``reach`` from the skeleton's
    branch point; the parent is cut (or extended straight) to it, and each
    child runs straight from it to its path beyond ``reach``.

    Args:
      parent: (m, 3) the parent's path, ending at the skeleton's branch point.
      kids: the children's paths (k, 3) each, starting there.
      reach: metres: the junction zone's size (the branch point's inscribed
        radius, say).
    Returns:
      (parent, kids), the same when a path is too short to fit a line
      outside the zone or the point found is more than 3 ``reach`` away
      (the skeleton's branch point was found up to 2.2 ``reach`` downstream).
    """
    j = parent[-1]
    sp = _arc(parent)
    sp = sp[-1] - sp  # distance back from the branch point
    seg_p = parent[(sp >= reach) & (sp <= 3 * reach)]
    segs = []
    for k in kids:
        sk = _arc(k)
        segs.append(k[(sk >= reach) & (sk <= 3 * reach)])
    if len(seg_p) < 3 or any(len(g) < 3 for g in segs):
        return parent, kids
    lines = [_line_fit(seg_p)] + [_line_fit(g) for g in segs]
    try:
        b = _nearest_to_lines(lines)
    except np.linalg.LinAlgError:
        return parent, kids
    if not np.all(np.isfinite(b)) or np.linalg.norm(b - j) > 3 * reach:
        return parent, kids
    # The parent: its path up to the point nearest to b, then b.
    cut = int(np.argmin(np.linalg.norm(parent - b, axis=1)))
    new_parent = np.concatenate([parent[: max(cut, 1)], b[None]])
    new_kids = []
    for k in kids:
        sk = _arc(k)
        new_kids.append(np.concatenate([b[None], k[sk >= reach]]))
    return new_parent, new_kids


def branch_geometry(
    sk: Skeleton, br: Branches, origin: np.ndarray, spacing: float, n_points: int
) -> tuple[np.ndarray, np.ndarray]:
    """Centerline samples and lumen radii of every branch.

    The voxel path is smoothed (moving average over about one lumen radius),
    its branch points moved to where the branches' straight parts meet
    (``relocate_junction``, over the branch point's inscribed radius), and
    resampled evenly in arc length; a child starts at its parent's end, as
    in a generated tree. The radius is the distance transform along the
    voxel path, leaving out its ends inside the inscribed spheres of the
    branch points (where the lumen is wider than the branch) and at a closed
    tip, then held constant to the ends, and sampled at the same fractions
    of the arc length.

    Returns:
      points: (nb, n_points, 3) float64, metres, world frame.
      radius: (nb, n_points) float64, metres.
    """
    nb = len(br.paths)
    paths, profiles = [], []
    for b, path in enumerate(br.paths):
        p = origin + sk.coords[path] * spacing
        r = sk.radius[path]
        s = _arc(p)
        med = float(np.median(r))
        lo = r[0] if br.parent[b] >= 0 else med
        hi = s[-1] - (r[-1] if br.children[b] else med)
        inner = (s >= lo) & (s <= hi)
        if inner.sum() < 2:  # short branch: its middle third
            inner = (s >= s[-1] / 3) & (s <= 2 * s[-1] / 3)
        if not inner.any():
            inner = np.ones_like(s, bool)
        profile = np.interp(s, s[inner], ndimage.uniform_filter1d(r[inner], 3))
        window = max(3, int(round(med / spacing)))
        paths.append(_smooth(p, window))
        profiles.append((s / max(s[-1], 1e-12), profile))
    # Junctions, parents before children (br is breadth first); each from the
    # smoothed paths as they stand, so a branch's start moves before its end.
    for b in range(nb):
        kids = br.children[b]
        if len(kids) == 2:
            reach = float(sk.radius[br.paths[b][-1]])
            paths[b], new = relocate_junction(paths[b], [paths[k] for k in kids], reach)
            for k, q in zip(kids, new, strict=True):
                paths[k] = q
    points = np.empty((nb, n_points, 3))
    radius = np.empty((nb, n_points))
    for b in range(nb):
        p = paths[b]
        s = _arc(p)
        frac, profile = profiles[b]
        points[b], _ = _resample(p, s, n_points)
        radius[b] = np.interp(np.linspace(0.0, 1.0, n_points), frac, profile)
        if br.parent[b] >= 0:
            points[b, 0] = points[br.parent[b], -1]
    return points, radius


def label_lobes(points: np.ndarray, parent: np.ndarray, children: list[list[int]]) -> np.ndarray:
    """Lobe labels by the anatomy of the central airways (``config.LOBE_NAMES``).

    Rules (world frame: x to the patient's left, y anterior, z cranial):
    the trachea (the root) and its two children, the main bronchi, are
    central; of the two, the one whose subtree lies further to the patient's
    left (centroid x) is the left main bronchus. Of two sibling branches
    below a main bronchus (and below the bronchus intermedius), the upper is
    the one whose subtree centroid, seen from their branch point, lies
    further anterior and cranial (along y + z):
    left main bronchus -> LUL (upper) and LLL; right main bronchus -> RUL
    (upper) and the bronchus intermedius (central); bronchus intermedius ->
    RML (upper) and RLL. Every other branch inherits its parent's lobe. A
    main bronchus or bronchus intermedius with one child or none leaves its
    subtree central.

    Args:
      points: (nb, P, 3) float, metres: branch centerlines.
      parent: (nb,) int: parent branch, -1 for the root (branch 0).
      children: each branch's child ids.
    Returns:
      (nb,) int32 lobe labels.
    """
    nb = len(parent)
    lobe = np.full(nb, CENTRAL, np.int32)
    order = list(range(nb))

    def subtree(b):
        out, stack = [], [b]
        while stack:
            k = stack.pop()
            out.append(k)
            stack.extend(children[k])
        return out

    def centroid(b):
        return points[subtree(b)].reshape(-1, 3).mean(0)

    def split(b, upper_label, lower_label):
        kids = children[b]
        if len(kids) != 2:
            return None
        origin = points[b, -1]
        score = [(centroid(k) - origin) @ _UPPER for k in kids]
        up, low = (kids[0], kids[1]) if score[0] >= score[1] else (kids[1], kids[0])
        lobe[up], lobe[low] = upper_label, lower_label
        return up, low

    mains = children[0] if nb else []
    if len(mains) == 2:
        left, right = sorted(mains, key=lambda k: -centroid(k)[0])
        split(left, LUL, LLL)
        ul = split(right, RUL, CENTRAL)
        if ul is not None:
            split(ul[1], RML, RLL)
    for b in order:  # parents precede children
        if lobe[b] == CENTRAL and parent[b] >= 0 and lobe[parent[b]] != CENTRAL:
            lobe[b] = lobe[parent[b]]
    return lobe


def check_sides(points: np.ndarray, radius: np.ndarray, children: list[list[int]],
                lobe: np.ndarray) -> None:
    """Warn when left and right look swapped (a flipped x axis in the input).

    The right main bronchus is normally shorter, wider and steeper than the
    left; when the bronchus labelled right is longer, narrower and flatter,
    the input's orientation is probably wrong.
    """
    if len(children[0]) != 2 or not children[children[0][0]] or not children[children[0][1]]:
        return
    a, b = children[0]
    left = a if lobe[children[a][0]] in (LUL, LLL) else b
    right = b if left == a else a

    def describe(k):
        chord = points[k, -1] - points[k, 0]
        length = float(np.linalg.norm(chord))
        steep = -chord[2] / max(length, 1e-12)
        return length, float(radius[k].mean()), steep

    (ll, lr, ls), (rl, rr, rs) = describe(left), describe(right)
    if rl > ll and rr < lr and rs < ls:
        warnings.warn(
            "the right main bronchus looks longer, narrower and flatter than the left: "
            "left and right may be swapped (check the input's orientation, --axes)",
            AirwayImportWarning, stacklevel=2)


def tree_from_mask(
    mask: np.ndarray,
    sdf: np.ndarray,
    origin: np.ndarray,
    spacing: float,
    n_points: int = 8,
    root: np.ndarray | None = None,
    spur_ratio: float = 1.0,
    spur_min: float | None = None,
) -> tuple[AirwayTree, dict]:
    """The ``AirwayTree`` of a lumen mask on an isotropic lattice.

    Args:
      mask: (nx, ny, nz) bool: the lumen (one connected component).
      sdf: (nx, ny, nz) float, metres: its signed distance (negative inside),
        unsmoothed (smoothing lowers it on the medial axis), for the radii.
      origin: (3,) float, metres, world frame: position of voxel (0, 0, 0).
      spacing: metres: the voxel edge.
      n_points: centerline samples per branch.
      root: (3,) float, metres, world frame: a point near the top of the
        trachea (default: found by ``find_root``'s rule).
      spur_ratio, spur_min: the spur rule of ``skeleton_chains`` [-, metres;
        default spur_min: two voxels].
    Returns:
      the tree, and statistics: ``spurs`` (pruned), ``dropped`` (children
      beyond two left out) and ``root_voxel``.
    """
    origin = np.asarray(origin, np.float64)
    spur_min = 2.0 * spacing if spur_min is None else spur_min
    sk = skeleton_chains(mask, sdf, spacing, spur_ratio, spur_min)
    near = None if root is None else (np.asarray(root, np.float64) - origin) / spacing
    rid = find_root(sk, spacing, near)
    br = root_tree(sk, rid)
    points, radius = branch_geometry(sk, br, origin, spacing, n_points)
    lobe = label_lobes(points, br.parent, br.children)
    check_sides(points, radius, br.children, lobe)
    kids = -np.ones((len(br.paths), 2), np.int32)
    for b, c in enumerate(br.children):
        kids[b, : len(c)] = c
    tree = AirwayTree(
        points=jnp.asarray(points, jnp.float32),
        radius=jnp.asarray(radius, jnp.float32),
        parent=jnp.asarray(br.parent, jnp.int32),
        children=jnp.asarray(kids),
        generation=jnp.asarray(br.generation, jnp.int32),
        lobe=jnp.asarray(lobe, jnp.int32),
    )
    stats = {"spurs": sk.spurs, "dropped": br.dropped,
             "root_voxel": [int(v) for v in sk.coords[rid]]}
    return tree, stats
