"""Camera poses along a path, for the show, validate and bench commands.

A bronchoscope looks roughly down the lumen it is in. Poses here sit on a
centreline polyline and look along its tangent a few millimetres ahead, with
optional random offsets and tilts so that views also graze the wall.
Numpy, not traced: these are test fixtures and figure set-ups, not
simulation.
"""

from __future__ import annotations

import numpy as np


def _resample(
    points: np.ndarray, n: int, start: float, stop: float
) -> tuple[np.ndarray, np.ndarray]:
    """n points at fractions [start, stop] of the polyline's length, and unit tangents."""
    seg = np.diff(points, axis=0)
    seglen = np.linalg.norm(seg, axis=1)
    keep = seglen > 1e-9
    points = np.concatenate([points[:1], points[1:][keep]], 0)
    s = np.concatenate([[0.0], np.cumsum(seglen[keep])])
    q = np.linspace(start, stop, n) * s[-1]
    p = np.stack([np.interp(q, s, points[:, k]) for k in range(3)], -1)
    ahead = np.stack([np.interp(q + 4e-3, s, points[:, k]) for k in range(3)], -1)
    behind = np.stack([np.interp(q - 1e-3, s, points[:, k]) for k in range(3)], -1)
    tan = ahead - behind
    return p, tan / np.linalg.norm(tan, axis=1, keepdims=True)


def frame_from_forward(forward: np.ndarray, up_hint=(0.0, 1.0, 0.0)) -> np.ndarray:
    """Camera-to-world rotation (3, 3) with column 2 = ``forward`` (unit (3,)).

    Column 1 (image down) is the component of ``-up_hint`` orthogonal to the
    viewing direction; falls back to world x when they are parallel.
    """
    f = forward / np.linalg.norm(forward)
    up = np.asarray(up_hint, float)
    if abs(np.dot(up, f)) > 0.95:
        up = np.array([1.0, 0.0, 0.0])
    right = np.cross(f, up)
    right /= np.linalg.norm(right)
    down = np.cross(f, right)
    return np.stack([right, down, f], axis=1)


def path_views(
    centerline: np.ndarray,
    n: int,
    start: float = 0.05,
    stop: float = 0.95,
    jitter: float = 0.0,
    tilt_deg: float = 0.0,
    seed: int = 0,
    max_offset: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """n camera poses along a centreline.

    Args:
      centerline: (M, 3) float, metres, world frame.
      n: number of views.
      start, stop: fractions of the path length of the first and last view.
      jitter: metres: random sideways offset of each camera (uniform in a
        disc of this radius, clipped to ``max_offset``).
      tilt_deg: random tilt of the viewing direction, degrees (uniform in a
        cone).
      seed: numpy seed of the offsets and tilts.
      max_offset: metres or None: bound on the offset (keep it well inside
        the narrowest lumen on the path).
    Returns:
      positions: (n, 3) float32, metres; rotations: (n, 3, 3) float32.
    """
    rng = np.random.default_rng(seed)
    p, tan = _resample(np.asarray(centerline, np.float64), n, start, stop)
    pos, rot = [], []
    for k in range(n):
        f = tan[k]
        base = frame_from_forward(f)
        off = np.zeros(3)
        if jitter > 0:
            r = jitter * np.sqrt(rng.uniform())
            if max_offset is not None:
                r = min(r, max_offset)
            a = rng.uniform(0, 2 * np.pi)
            off = r * (np.cos(a) * base[:, 0] + np.sin(a) * base[:, 1])
        if tilt_deg > 0:
            th = np.radians(tilt_deg) * np.sqrt(rng.uniform())
            a = rng.uniform(0, 2 * np.pi)
            f = np.cos(th) * f + np.sin(th) * (np.cos(a) * base[:, 0] + np.sin(a) * base[:, 1])
        pos.append(p[k] + off)
        rot.append(frame_from_forward(f))
    return np.asarray(pos, np.float32), np.asarray(rot, np.float32)
