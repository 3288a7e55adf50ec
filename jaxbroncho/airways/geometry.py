"""Small numpy geometry helpers for building trees (not traced)."""

from __future__ import annotations

import numpy as np


def arc_points(start: np.ndarray, end: np.ndarray, bend: np.ndarray, n: int) -> np.ndarray:
    """(n, 3) points of a gently curved centerline from ``start`` to ``end``.

    ``bend`` (3,) is the sagitta vector (perpendicular to the chord, metres);
    the curve is the parabola through both ends with that mid-chord offset.
    """
    t = np.linspace(0.0, 1.0, n)[:, None]
    return start + t * (end - start) + 4.0 * t * (1.0 - t) * bend


def polyline_segments(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Start (m, 3) and end (m, 3) points of the segments of a polyline (m+1, 3)."""
    return points[:-1], points[1:]


def rotate(v: np.ndarray, axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotate ``v`` (3,) about the unit ``axis`` (3,) by ``angle`` radians (Rodrigues)."""
    k = axis / np.linalg.norm(axis)
    return v * np.cos(angle) + np.cross(k, v) * np.sin(angle) + k * (k @ v) * (1 - np.cos(angle))


def segment_segment_distance(p0, p1, q0, q1) -> np.ndarray:
    """Closest distance between segments [p0, p1] and [q0, q1] (broadcast, ..., 3)."""
    d1, d2, r = p1 - p0, q1 - q0, p0 - q0
    a = np.sum(d1 * d1, -1)
    e = np.sum(d2 * d2, -1)
    f = np.sum(d2 * r, -1)
    c = np.sum(d1 * r, -1)
    b = np.sum(d1 * d2, -1)
    denom = a * e - b * b
    s = np.where(denom > 1e-20, np.clip((b * f - c * e) / np.maximum(denom, 1e-20), 0, 1), 0.0)
    t = (b * s + f) / np.maximum(e, 1e-20)
    # Re-clamp t, then recompute s for the clamped t.
    t_c = np.clip(t, 0.0, 1.0)
    s = np.where(
        t < 0,
        np.clip(-c / np.maximum(a, 1e-20), 0, 1),
        np.where(t > 1, np.clip((b - c) / np.maximum(a, 1e-20), 0, 1), s),
    )
    cp = p0 + s[..., None] * d1
    cq = q0 + t_c[..., None] * d2
    return np.linalg.norm(cp - cq, axis=-1)


def trimmed_polyline(points: np.ndarray, skip: float) -> np.ndarray:
    """A copy of ``points`` (m, 3) with the first point moved ``skip`` metres along the chord.

    The start of a branch lies inside its parent's junction; intersection
    tests leave it out (at most half the chord).
    """
    out = np.array(points, np.float64)
    v = out[-1] - out[0]
    ell = np.linalg.norm(v)
    out[0] = out[0] + v / ell * min(skip, 0.5 * ell)
    return out
