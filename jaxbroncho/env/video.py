"""Video of one trial: the endoscope view beside a frontal view of the robot.

Host-side (numpy, matplotlib, imageio); reads a trace recorded by
``rollout.run_trials`` and renders the camera again at 256x256.
"""

from __future__ import annotations

import io

import jax
import numpy as np

from jaxbroncho.render import CameraConfig, render

SIZE = 256


def _background(env, size: int, task: int = 0):
    """Frontal picture of the task row's tree and the world-to-pixel map for x-z points."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    k = int(env.tasks.anatomy[task])
    pts = np.asarray(env.airways[k].tree.points) + env.shifts[k]
    rad = np.asarray(env.airways[k].tree.radius)
    lo, hi = pts.reshape(-1, 3).min(0) - 0.01, pts.reshape(-1, 3).max(0) + 0.01
    span = max(hi[0] - lo[0], hi[2] - lo[2])
    cx, cz = 0.5 * (lo[0] + hi[0]), 0.5 * (lo[2] + hi[2])
    x0, z0 = cx - span / 2, cz - span / 2
    fig = plt.figure(figsize=(size / 100, size / 100), dpi=100)
    ax = fig.add_axes([0, 0, 1, 1])
    ax.set_xlim(x0, x0 + span)
    ax.set_ylim(z0, z0 + span)
    ax.axis("off")
    fig.patch.set_facecolor("white")
    for i in range(len(pts)):
        ax.plot(pts[i, :, 0], pts[i, :, 2], color="0.75", lw=max(0.3, rad[i, 0] * 400))
    target = np.asarray(env.tasks.target[task])
    ax.plot(target[0], target[2], marker="*", color="crimson", ms=9)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    import imageio.v3 as iio

    img = iio.imread(buf.getvalue())[..., :3]

    def to_px(p):
        return np.stack([(p[:, 0] - x0) / span * size, (1 - (p[:, 2] - z0) / span) * size], -1)

    return img, to_px


def write_video(env, trace, path: str, fps: int = 15) -> None:
    """Write ``trace`` (list of (tip pos, tip rot, robot nodes, task row)) as an MP4 or GIF."""
    import imageio.v2 as imageio
    from PIL import Image, ImageDraw

    cam = CameraConfig(width=SIZE, height=SIZE, fov_deg=env.camera.fov_deg)
    draw = jax.jit(lambda pos, rot: render(cam, env.grid, pos, rot)[0])
    bg, to_px = _background(env, SIZE, trace[0][3] if trace else 0)
    frames = []
    for pos, rot, nodes, _ in trace:
        view = (np.clip(np.asarray(draw(pos, rot)), 0, 1) * 255).astype(np.uint8)
        side = Image.fromarray(bg.copy())
        pen = ImageDraw.Draw(side)
        pen.line([tuple(p) for p in to_px(nodes)], fill=(20, 60, 200), width=3)
        tip = to_px(nodes[-1:])[0]
        pen.ellipse([tip[0] - 3, tip[1] - 3, tip[0] + 3, tip[1] + 3], fill=(230, 120, 0))
        frames.append(np.concatenate([view, np.asarray(side)[..., :3]], axis=1))
    if path.lower().endswith(".gif"):
        imageio.mimsave(path, frames, duration=1.0 / fps, loop=0)
    else:
        imageio.mimsave(path, frames, fps=fps, macro_block_size=1)
