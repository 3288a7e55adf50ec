"""MuJoCo peer for the physics benchmark: a CathSim-style catheter.

A chain of capsule bodies (as many as the JAX rod has elements) joined by
pairs of hinge springs whose stiffness matches the endoscope's bending
stiffness (k = EI / h), pushed through a fixed base slide joint (position
actuator = insertion) and bent by motor torques on the distal hinges (the
cable moment of the bending section). Walls are a bent tube built from
convex boxes (CathSim decomposes vessels into convex hulls). Each env step
applies one action and runs ``substeps`` implicit steps of 1 ms, enough for
the heavily damped chain to come to rest (checked and reported).

Knows nothing of JAX; used only by ``jaxbroncho.physics.bench``.
"""

from __future__ import annotations

import time

import mujoco
import numpy as np


def catheter_xml(n: int, length: float, radius: float, ei: float, tube_r: float = 5e-3) -> str:
    h = length / n
    k = ei / h
    body = ""
    for i in range(n):
        body += (
            f'<body name="b{i}" pos="0 0 {-h if i else 0}">'
            f'<joint name="jx{i}" type="hinge" axis="1 0 0" stiffness="{k}" damping="{k * 0.02}"/>'
            f'<joint name="jy{i}" type="hinge" axis="0 1 0" stiffness="{k}" damping="{k * 0.02}"/>'
            f'<geom type="capsule" fromto="0 0 0 0 0 {-h}" size="{radius}" density="1100"/>'
        )
    body += "</body>" * n
    walls = ""
    # Tube: 6 cm straight down, then 6 segments turning 10 deg each towards +x.
    pts = [np.array([0.0, 0.0, 0.0]), np.array([0.0, 0.0, -0.06])]
    ang = 0.0
    for _ in range(8):
        ang += np.deg2rad(10.0)
        pts.append(pts[-1] + 0.01 * np.array([np.sin(ang), 0.0, -np.cos(ang)]))
    for a, b in zip(pts[:-1], pts[1:], strict=True):
        mid, d = (a + b) / 2, b - a
        seg = np.linalg.norm(d)
        z = d / seg
        x = np.cross([0.0, 1.0, 0.0], z)
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        for j in range(8):
            phi = 2 * np.pi * j / 8
            off = (tube_r + 1e-3) * (np.cos(phi) * x + np.sin(phi) * y)
            bx = np.cos(phi) * x + np.sin(phi) * y
            by = np.cross(z, bx)
            p = mid + off
            walls += (f'<geom type="box" size="1e-3 {tube_r * 0.42} {seg / 2 + 1e-3}" '
                      f'pos="{p[0]} {p[1]} {p[2]}" xyaxes="{bx[0]} {bx[1]} {bx[2]} '
                      f'{by[0]} {by[1]} {by[2]}" contype="1" conaffinity="1"/>')
    nb = max(1, n // 4)
    motors = "".join(
        f'<motor joint="j{ax}{i}" gear="1" ctrlrange="-1 1"/>'
        for ax in ("x", "y") for i in range(n - nb, n))
    return f"""<mujoco><option timestep="1e-3" integrator="implicitfast" gravity="0 0 0"/>
<worldbody>{walls}<body name="base" pos="0 0 0.0">
<joint name="slide" type="slide" axis="0 0 -1" damping="5"/>
<geom type="sphere" size="1e-3" contype="0" conaffinity="0" density="1100"/>{body}</body>
</worldbody><actuator><position joint="slide" kp="50"/>{motors}</actuator></mujoco>"""


class CatheterPeer:
    """One MuJoCo catheter, stepped action by action."""

    def __init__(self, n: int, length: float, radius: float, ei: float, bend_step: float,
                 substeps: int = 200):
        self.model = mujoco.MjModel.from_xml_string(catheter_xml(n, length, radius, ei))
        self.data = mujoco.MjData(self.model)
        self.substeps = substeps
        self.nb = max(1, n // 4)
        h = length / n
        # Cable moment for a bend step: M = EI * (bend / section length).
        self.moment_step = ei * bend_step / (self.nb * h)
        self.insert_step = 3e-3

    def step(self, action: int) -> float:
        """Apply one of the 12 actions (both tubes map to the one chain); return |qvel|max."""
        d = self.data
        kind = action % 6
        if kind < 2:
            d.ctrl[0] += self.insert_step * (1 if kind == 0 else -1)
        else:
            sign = 1.0 if kind % 2 == 0 else -1.0
            sl = slice(1, 1 + self.nb) if kind < 4 else slice(1 + self.nb, 1 + 2 * self.nb)
            d.ctrl[sl] = np.clip(d.ctrl[sl] + sign * self.moment_step, -1, 1)
        mujoco.mj_step(self.model, d, nstep=self.substeps)
        return float(np.max(np.abs(d.qvel)))


def bench_peer(n: int, length: float, radius: float, ei: float, bend_step: float,
               actions: np.ndarray) -> dict:
    """Time env steps of the peer; returns per_s and the rest check."""
    peer = CatheterPeer(n, length, radius, ei, bend_step)
    for a in actions[:5]:
        peer.step(int(a))
    t = time.perf_counter()
    vmax = 0.0
    for a in actions:
        vmax = max(vmax, peer.step(int(a)))
    dt = time.perf_counter() - t
    return {"peer_per_s": len(actions) / dt, "peer_substeps": peer.substeps,
            "peer_max_qvel_after_step": vmax, "peer_ncon_last": int(peer.data.ncon)}
