"""Benchmark of the endoscope camera: frames per second at a batch.

``bench_render(batch)`` renders ``batch`` cameras (poses along the three
task paths of the default airway, jittered and tilted) with one jitted
``vmap(render)`` and reports the rate after compilation, in the project's
bench contract (``what``, ``batch``, ``seconds``, ``per_s``, ``compile_s``,
``devices``). ``python -m jaxbroncho.bench render`` calls it;
``python -m jaxbroncho.render.bench`` runs it alone.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from jaxbroncho.render.camera import CameraConfig
from jaxbroncho.render.render import render
from jaxbroncho.render.scene import load_scene
from jaxbroncho.render.views import path_views

TASKS = ("UL5", "UR5", "LL5")


def bench_poses(scene, batch: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(batch, 3) positions and (batch, 3, 3) rotations along the task paths."""
    pos, rot = [], []
    per = -(-batch // len(TASKS))
    for k, name in enumerate(TASKS):
        p, r = path_views(
            scene.path(name), per, jitter=0.5e-3, tilt_deg=25.0, seed=seed + k, max_offset=0.5e-3
        )
        pos.append(p)
        rot.append(r)
    return np.concatenate(pos)[:batch], np.concatenate(rot)[:batch]


def bench_render(
    batch: int, cfg: CameraConfig | None = None, repeats: int = 3, case: str = "default",
    fast: bool = True,
) -> dict:
    """Frames per second of ``vmap(render)`` over ``batch`` cameras.

    Args:
      batch: number of cameras rendered per call.
      cfg: camera (default: ``CameraConfig()``, 64x64).
      repeats: timed calls after the compiling one (the best is reported).
      case: airway case name.
      fast: render from the scene's fast field (else the airway grid as is).
    Returns:
      dict with ``what``, ``batch``, ``seconds`` (one timed call),
      ``per_s`` (frames per second), ``compile_s``, ``devices``,
      ``cpu_ms_per_frame`` (process CPU time of the fastest call, all
      threads, per frame: steadier than wall time on a shared machine) and
      the camera's ``resolution`` and ``steps``.
    """
    cfg = cfg or CameraConfig()
    scene = load_scene(case)
    field = scene.field if fast else scene.grid
    pos, rot = bench_poses(scene, batch)
    pos, rot = jnp.asarray(pos), jnp.asarray(rot)

    fn = jax.jit(jax.vmap(lambda p, r: render(cfg, field, p, r), in_axes=(0, 0)))
    t0 = time.perf_counter()
    jax.block_until_ready(fn(pos, rot))
    compile_s = time.perf_counter() - t0
    best, cpu = float("inf"), float("inf")
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        jax.block_until_ready(fn(pos, rot))
        best = min(best, time.perf_counter() - t0)
        cpu = min(cpu, time.process_time() - c0)
    return {
        "what": "render",
        "batch": batch,
        "seconds": best,
        "per_s": batch / best,
        "cpu_ms_per_frame": 1e3 * cpu / batch,
        "compile_s": compile_s,
        "devices": [str(d) for d in jax.devices()],
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "resolution": [cfg.height, cfg.width],
        "steps": cfg.steps,
    }


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--res", type=int, default=64)
    ap.add_argument("--steps", type=int, default=CameraConfig.steps)
    ap.add_argument("--slow", action="store_true", help="trace the airway grid as baked")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    cfg = dataclasses.replace(CameraConfig(), width=args.res, height=args.res, steps=args.steps)
    from jaxbroncho.bench import check_report

    out = check_report("render", bench_render(args.batch, cfg, fast=not args.slow))
    if args.json:
        print(json.dumps(out))
    else:
        print(f"render {args.res}x{args.res} batch {args.batch}: {out['per_s']:.0f} frames/s "
              f"({out['seconds'] * 1e3:.1f} ms a call, compile {out['compile_s']:.1f} s)")


if __name__ == "__main__":
    main()
