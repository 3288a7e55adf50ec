"""Procedural, seeded bronchial-tree generator (numpy; runs once per anatomy).

The central airways (trachea, main bronchi, lobar bronchi, bronchus
intermedius) follow an anatomical template: right main bronchus short, wide
and steep, left main bronchus long, narrow and flat, upper-lobe bronchi
leaving at a sharp angle and pointing upward. Past the lobar bronchi the tree
fills each lobe's volume in the manner of Tawhai et al. (2004): every branch
owns a cloud of points of its territory, splits it by a plane through its
centroid across the territory's longest axis, and sends each daughter 40% of
the way towards the centroid of its half. Diameters follow a generalised
Murray law (flow proportional to the territory volume) scaled so that a
symmetric split reproduces the Weibel ratio of that generation. Every new
branch is checked against the tree grown so far; a collision is resolved by
shortening or turning the branch, or, as a last resort, by not growing it.

Knows nothing of SDFs, robots or rendering.
"""

from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp
import numpy as np

from jaxbroncho.airways import geometry
from jaxbroncho.airways.config import (
    CENTRAL,
    LLL,
    LUL,
    RLL,
    RML,
    RUL,
    AirwayConfig,
    horsfield_angle,
    weibel_diameter,
)
from jaxbroncho.airways.tree import AirwayTree

CLEARANCE = 0.3e-3  # metres of tissue kept between unrelated branches
MAX_TURN = math.radians(75.0)  # daughter-to-parent angle limit


@dataclasses.dataclass
class _Branch:
    start: np.ndarray
    end: np.ndarray
    diameter: float  # at the start, metres
    generation: int
    lobe: int
    parent: int
    cloud: np.ndarray  # (n,) indices into the lung point cloud
    bend: np.ndarray  # (3,) sagitta vector of the centerline arc, metres
    children: list = dataclasses.field(default_factory=list)

    @property
    def direction(self) -> np.ndarray:
        v = self.end - self.start
        return v / np.linalg.norm(v)



def _lung_cloud(cfg: AirwayConfig, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Points filling both lungs (n, 3) metres and their lobe labels (n,)."""
    s = cfg.size_scale
    right = dict(c=np.array([-0.075, -0.005, -0.165]), ax=np.array([0.055, 0.080, 0.105]))
    left = dict(c=np.array([0.075, -0.010, -0.170]), ax=np.array([0.050, 0.078, 0.100]))
    pts, labels = [], []
    for side, lung in (("R", right), ("L", left)):
        got = []
        while sum(len(g) for g in got) < cfg.cloud_points:
            u = rng.uniform(-1.0, 1.0, (cfg.cloud_points, 3))
            u = u[np.sum(u * u, axis=1) <= 1.0]
            p = lung["c"] + u * lung["ax"]
            medial = np.abs(p[:, 0]) > 0.025
            if side == "L":  # the heart indents the left lung
                medial &= np.linalg.norm(p - np.array([0.03, 0.045, -0.215]), axis=1) > 0.06
            got.append(p[medial])
        p = np.concatenate(got)[: cfg.cloud_points]
        oblique = (p[:, 2] + 0.165) + 0.9 * p[:, 1]  # > 0: above/anterior of the fissure
        if side == "R":
            lab = np.where(oblique > 0, np.where(p[:, 2] > -0.150, RUL, RML), RLL)
        else:
            lab = np.where(oblique > 0, LUL, LLL)
        pts.append(p * s)
        labels.append(lab)
    return np.concatenate(pts), np.concatenate(labels)


def _direction(theta_deg: float, phi_deg: float) -> np.ndarray:
    """Unit vector at ``theta`` from -z, azimuth ``phi`` from +x towards +y."""
    t, f = math.radians(theta_deg), math.radians(phi_deg)
    return np.array([math.sin(t) * math.cos(f), math.sin(t) * math.sin(f), -math.cos(t)])


def _jitter(v: np.ndarray, deg: float, rng: np.random.Generator) -> np.ndarray:
    w = v + rng.normal(0.0, math.radians(deg), 3)
    return w / np.linalg.norm(w)


def _lift(v: np.ndarray, deg: float) -> np.ndarray:
    """Rotate ``v`` towards +z by ``deg`` degrees (in the plane of v and z)."""
    if deg == 0.0:
        return v
    z = np.array([0.0, 0.0, 1.0])
    side = z - v * v[2]
    if np.linalg.norm(side) < 1e-9:
        return v
    side /= np.linalg.norm(side)
    a = math.radians(deg)
    return math.cos(a) * v + math.sin(a) * side


# Central airways template (metres, degrees from -z and azimuth from +x):
# name, theta, phi, length, diameter, territory lobes. Right main bronchus
# short, wide and steep; left long, narrow and flat (standard anatomy).
_MAIN_BRONCHI = (
    ("RMB", 25.0, 185.0, 0.025, 14e-3, (RUL, RML, RLL)),
    ("LMB", 45.0, -5.0, 0.05, 11e-3, (LUL, LLL)),
)
# Lobar bronchi: name, parent, generation, lobe label, territory lobes,
# template direction, template weight, length, diameter, upper lobe (lifted).
# The upper-lobe bronchi point up and out, at a sharp angle to their parent.
_LOBAR = (
    ("RUL", "RMB", 2, RUL, (RUL,), (110.0, 175.0), 0.5, 0.016, 8.0e-3, True),
    ("BI", "RMB", 2, CENTRAL, (RML, RLL), (10.0, 200.0), 0.6, 0.022, 10.0e-3, False),
    ("RML", "BI", 3, RML, (RML,), (60.0, 120.0), 0.3, 0.014, 5.6e-3, False),
    ("RLL", "BI", 3, RLL, (RLL,), (15.0, 240.0), 0.3, 0.012, 7.5e-3, False),
    ("LUL", "LMB", 2, LUL, (LUL,), (100.0, 30.0), 0.5, 0.014, 8.5e-3, True),
    ("LLL", "LMB", 2, LLL, (LLL,), (25.0, -60.0), 0.3, 0.014, 8.5e-3, False),
)


class _Grower:
    def __init__(self, cfg: AirwayConfig):
        self.cfg = cfg
        self.rng = np.random.default_rng(cfg.seed)
        self.cloud, self.cloud_lobe = _lung_cloud(cfg, self.rng)
        self.branches: list[_Branch] = []
        self.dropped = 0
        # Segments of the branches grown so far, for collision checks.
        self.seg_a: list[np.ndarray] = []
        self.seg_b: list[np.ndarray] = []
        self.seg_r: list[np.ndarray] = []
        self.seg_owner: list[np.ndarray] = []

    # -- primitives ---------------------------------------------------------
    def _bend_vector(self, start, end, lobe) -> np.ndarray:
        cfg = self.cfg
        deg = cfg.tortuosity_deg + (cfg.upper_tortuosity_deg if lobe in (RUL, LUL) else 0.0)
        theta = abs(self.rng.normal(0.0, 1.0)) * math.radians(deg)
        chord = end - start
        length = np.linalg.norm(chord)
        n = np.cross(chord / length, self.rng.normal(size=3))
        n /= np.linalg.norm(n)
        return n * 0.5 * length * math.tan(min(theta, 1.2) / 4.0)

    def _collides(self, points, radius, skip: set[int]) -> bool:
        """Whether a proposed branch would touch branches other than ``skip``."""
        if not self.seg_owner:
            return False
        owner = np.concatenate(self.seg_owner)
        keep = ~np.isin(owner, list(skip))
        if not keep.any():
            return False
        a, b = np.concatenate(self.seg_a)[keep], np.concatenate(self.seg_b)[keep]
        r = np.concatenate(self.seg_r)[keep]
        pa, pb = geometry.polyline_segments(points)
        d = geometry.segment_segment_distance(pa[:, None], pb[:, None], a[None], b[None])
        return bool(np.any(d < radius + r[None] + CLEARANCE))

    def _points(self, br: _Branch, n: int | None = None) -> np.ndarray:
        return geometry.arc_points(br.start, br.end, br.bend, n or self.cfg.points_per_branch)

    def add(
        self, start, direction, length, diameter, generation, lobe, parent, cloud, check=True
    ) -> int:
        """Grow one branch, resolving collisions; returns its id or -1 if dropped."""
        skip = {parent} | (set(self.branches[parent].children) if parent >= 0 else set())
        radius = diameter / 2
        rp = self.branches[parent].diameter / 2 if parent >= 0 else 0.0
        axis = self.branches[parent].direction if parent >= 0 else direction
        candidates = [(direction, length)]
        if check:
            for scale in (0.8, 0.6):
                candidates.append((direction, length * scale))
            for turn in (15.0, -15.0, 30.0, -30.0, 45.0, -45.0):
                rot = geometry.rotate(direction, axis, math.radians(turn))
                for scale in (1.0, 0.7):
                    candidates.append((rot, length * scale))
        for v, ell in candidates:
            end = start + v * ell
            bend = self._bend_vector(start, end, lobe)
            pts = geometry.arc_points(start, end, bend, self.cfg.points_per_branch)
            trimmed = geometry.trimmed_polyline(pts, rp + radius) if parent >= 0 else pts
            if not check or not self._collides(trimmed, radius, skip):
                self.branches.append(
                    _Branch(start, end, diameter, generation, lobe, parent, cloud, bend)
                )
                bid = len(self.branches) - 1
                seg_a, seg_b = geometry.polyline_segments(trimmed)
                self.seg_a.append(seg_a)
                self.seg_b.append(seg_b)
                self.seg_r.append(np.full(len(seg_a), radius))
                self.seg_owner.append(np.full(len(seg_a), bid))
                if parent >= 0:
                    self.branches[parent].children.append(bid)
                return bid
        self.dropped += 1
        return -1

    # -- growth -------------------------------------------------------------
    def grow(self) -> None:
        cfg, rng = self.cfg, self.rng
        s, ds, jit = cfg.size_scale, cfg.diameter_scale, cfg.angle_jitter_deg
        lobe_of = self.cloud_lobe

        def members(*lobes):
            return np.flatnonzero(np.isin(lobe_of, lobes))

        def toward(br_end, idx, template, weight):
            c = self.cloud[idx].mean(0) - br_end
            v = (1 - weight) * c / np.linalg.norm(c) + weight * template
            return v / np.linalg.norm(v)

        def dj():
            return float(np.exp(rng.normal(0.0, 0.05)))

        # The trachea and main bronchi: fixed anatomical directions.
        tr = self.add(
            np.zeros(3),
            _jitter(np.array([0, 0, -1.0]), 2.0, rng),
            0.11 * s * dj(),
            18e-3 * ds * dj(),
            0,
            CENTRAL,
            -1,
            np.arange(len(self.cloud)),
            check=False,
        )
        made = {"trachea": tr}
        for name, theta, phi, length, diameter, lobes in _MAIN_BRONCHI:
            made[name] = self.add(
                self.branches[tr].end,
                _jitter(_direction(theta, phi), jit * 0.5, rng),
                length * s * dj(),
                diameter * ds * dj(),
                1,
                CENTRAL,
                tr,
                members(*lobes),
                check=False,
            )
        # Lobar bronchi: towards their territory, blended with the template.
        for name, parent, gen, lobe, lobes, (theta, phi), weight, length, diameter, upper in _LOBAR:
            e = self.branches[made[parent]].end
            v = toward(e, members(*lobes), _direction(theta, phi), weight)
            made[name] = self.add(
                e,
                _lift(v, cfg.upper_lift_deg) if upper else v,
                length * s * dj(),
                diameter * ds * dj(),
                gen,
                lobe,
                made[parent],
                members(*lobes),
            )

        queue = [i for i, b in enumerate(self.branches) if b.lobe != CENTRAL]
        while queue:
            nxt = []
            for bid in queue:
                nxt.extend(self._split(bid))
            queue = nxt

    def _split(self, bid: int) -> list[int]:
        cfg, rng = self.cfg, self.rng
        br = self.branches[bid]
        gen = br.generation + 1
        if gen > cfg.max_generation or len(br.cloud) < 2:
            return []
        pts = self.cloud[br.cloud]
        centroid = pts.mean(0)
        v = br.direction
        x = pts - centroid
        x_perp = x - np.outer(x @ v, v)
        _, _, vt = np.linalg.svd(x_perp, full_matrices=False)
        axis = vt[0]
        # Successive branching planes turn by about 90 degrees: lean the split
        # axis towards the normal of the plane this branch was born in.
        sib = [c for c in self.branches[br.parent].children if c != bid] if br.parent >= 0 else []
        if sib:
            n = np.cross(v, self.branches[sib[0]].direction)
            n -= v * (n @ v)
            if np.linalg.norm(n) > 1e-9:
                n /= np.linalg.norm(n)
                axis = axis * np.sign(axis @ n or 1.0)
                axis = 0.25 * axis + n
                axis /= np.linalg.norm(axis)
        side = x @ axis >= 0.0
        halves = [br.cloud[side], br.cloud[~side]]
        if min(len(h) for h in halves) == 0:
            return []
        ratio = weibel_diameter(gen) / weibel_diameter(gen - 1)
        # Murray-style split, normalised so the pair's mean follows Weibel's ratio
        # (the taper along the parent is not compounded into later generations).
        share = [
            float(np.clip(2.0 * len(h) / len(br.cloud), 0.35, 1.65)) ** (1 / 3) for h in halves
        ]
        mean_share = 0.5 * sum(share)
        born = []
        for half, sh in zip(halves, share, strict=True):
            c = self.cloud[half].mean(0)
            to_c = c - br.end
            dist = float(np.linalg.norm(to_c))
            u = to_c / dist if dist > 1e-9 else v
            # Keep the daughter within the anatomical turning range.
            ang = math.acos(float(np.clip(u @ v, -1.0, 1.0)))
            floor = 0.5 * horsfield_angle(gen)
            if ang > MAX_TURN or ang < floor:
                target = min(max(ang, floor), MAX_TURN)
                perp = u - v * (u @ v)
                if np.linalg.norm(perp) < 1e-9:
                    perp = np.cross(v, rng.normal(size=3))
                perp /= np.linalg.norm(perp)
                u = math.cos(target) * v + math.sin(target) * perp
            u = _jitter(u, cfg.angle_jitter_deg, rng)
            diameter = br.diameter * ratio * sh / mean_share
            length = float(np.clip(0.4 * dist, 1.2 * diameter, 5.0 * diameter))
            nid = self.add(br.end, u, length, diameter, gen, br.lobe, bid, half)
            if nid >= 0:
                born.append(nid)
        return born

    # -- output -------------------------------------------------------------
    def tree(self) -> AirwayTree:
        cfg = self.cfg
        nb = len(self.branches)
        pts = np.stack([self._points(b) for b in self.branches])
        t = np.linspace(0.0, 1.0, cfg.points_per_branch)
        rad = np.stack([0.5 * b.diameter * (1.0 - cfg.taper * t) for b in self.branches])
        children = -np.ones((nb, 2), np.int32)
        for i, b in enumerate(self.branches):
            children[i, : len(b.children)] = b.children
        return AirwayTree(
            points=jnp.asarray(pts, jnp.float32),
            radius=jnp.asarray(rad, jnp.float32),
            parent=jnp.asarray([b.parent for b in self.branches], jnp.int32),
            children=jnp.asarray(children),
            generation=jnp.asarray([b.generation for b in self.branches], jnp.int32),
            lobe=jnp.asarray([b.lobe for b in self.branches], jnp.int32),
        )


def generate_tree(cfg: AirwayConfig) -> tuple[AirwayTree, dict]:
    """Grow the tree of ``cfg``.

    Returns:
      the tree, and growth statistics: ``dropped`` (branches not grown because
      every resolution of a collision failed).
    """
    grower = _Grower(cfg)
    grower.grow()
    return grower.tree(), {"dropped": grower.dropped}
