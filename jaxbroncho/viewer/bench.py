"""``python -m jaxbroncho.viewer.bench --json``: how fast the viewer answers an action.

Starts the viewer as ``python -m jaxbroncho.viewer`` does (the case's env,
the wall mesh, a viser server on a free loopback port, no browser needed),
then times ``--actions`` presses of random actions through ``ViewerApp.press``,
the path a button or key takes on the server: the env step (physics and one
frame), the copy to the host and the scene and GUI updates queued for the
browser. An episode that ends is undone one step, as a person would. The
last line is one JSON object: ``what`` = ``viewer``, the per-action
milliseconds (``p50_ms``, ``p95_ms``, ``max_ms``, ``mean_ms``), ``step_ms``
(the env step alone, median), ``compile_s`` (reset and step), ``actions``,
``case``, ``image_size``, ``goal_ms`` (100) and ``met`` (p95 within the goal).
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

GOAL_MS = 100.0


def bench_viewer(env, actions: int = 200, seed: int = 0, progress: bool = True,
                 wall=None) -> dict:
    """Per-action latency of a ``ViewerApp`` on ``env`` (see the module docstring);
    ``wall``: the airway mesh (default: ``surface_mesh(env.airway)``)."""
    import jax
    import viser

    from jaxbroncho.viewer.app import ViewerApp, surface_mesh
    from jaxbroncho.viewer.session import EpisodeOver, Session

    if wall is None:
        wall = surface_mesh(env.airway, 4, progress=progress)
    t0 = time.perf_counter()
    session = Session(env, seed=seed)
    session.warm()
    compile_s = time.perf_counter() - t0
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        app = ViewerApp(server, session, wall)
        rng = np.random.default_rng(seed)
        press, step = [], []
        for _ in range(actions):
            if session.done:
                app.undo()
            a = int(rng.integers(0, 12))
            t = time.perf_counter()
            try:
                app.press(a)
            except EpisodeOver:
                continue
            press.append(time.perf_counter() - t)
            # The env step alone, from the same state again (then undone).
            t = time.perf_counter()
            jax.block_until_ready(session._step(session.tasks, session.states[-2],
                                                np.int32(a)))
            step.append(time.perf_counter() - t)
    finally:
        server.stop()
    ms = 1e3 * np.asarray(press)
    p50 = float(np.median(ms))
    return {
        "what": "viewer",
        # The bench contract (jaxbroncho.bench.CONTRACT): one key press at a time,
        # its median round trip as the time and its inverse as the rate.
        "batch": 1,
        "seconds": p50 / 1e3,
        "per_s": 1e3 / p50,
        "case": env.airway.config.name,
        "max_generation": int(env.airway.config.max_generation),
        "image_size": int(env.camera.height),
        "actions": int(len(ms)),
        "p50_ms": round(p50, 2),
        "p95_ms": round(float(np.percentile(ms, 95)), 2),
        "max_ms": round(float(ms.max()), 2),
        "mean_ms": round(float(ms.mean()), 2),
        "step_ms": round(1e3 * float(np.median(step)), 2),
        "compile_s": round(compile_s, 1),
        "goal_ms": GOAL_MS,
        "met": bool(np.percentile(ms, 95) <= GOAL_MS),
        "devices": [str(d) for d in jax.devices()],
    }


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--case", default="default")
    ap.add_argument("--task", default="UL5")
    ap.add_argument("--actions", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--max-generation", type=int, default=None, metavar="G",
                    help="grow the case's tree to generation G only: the same robot, camera "
                         "and step in a smaller grid (less memory; the default tree's env "
                         "peaks near 6 GB while it builds)")
    ap.add_argument("--json", action="store_true", help="one JSON object on the last line")
    args = ap.parse_args(argv)
    from jaxbroncho.agents.pipeline import use_compilation_cache
    from jaxbroncho.env import BronchoEnv, EnvConfig

    if args.actions < 1:
        raise SystemExit("--actions must be at least 1")
    try:
        cfg = EnvConfig(case=args.case, task=args.task)
    except ValueError as err:
        raise SystemExit(f"viewer bench: {err}") from None
    from jaxbroncho.airways import build_airway
    from jaxbroncho.viewer.app import surface_mesh

    use_compilation_cache()
    quiet = args.json
    from jaxbroncho.airways import get_case

    acfg = get_case(cfg.case)
    if args.max_generation is not None:
        try:
            acfg = acfg.replace(name=f"{cfg.case}-g{args.max_generation}",
                                max_generation=args.max_generation)
        except ValueError as err:
            raise SystemExit(f"viewer bench: {err}") from None
    airway = build_airway(acfg, progress=not quiet)
    wall = surface_mesh(airway, 4, progress=not quiet)  # before the env, as the viewer does
    out = bench_viewer(BronchoEnv(cfg, airway=airway, progress=not quiet), args.actions,
                       args.seed, progress=not quiet, wall=wall)
    from jaxbroncho.bench import check_report

    out = check_report("viewer", out)
    print(json.dumps(out) if args.json else json.dumps(out, indent=1))
    sys.stdout.flush()


if __name__ == "__main__":
    main()
