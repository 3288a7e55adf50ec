"""Benchmarks: ``python -m jaxbroncho.bench WHAT [--batch N] [--json]``.

Each subcommand prints one JSON object as its last line with ``what``,
``batch``, ``seconds``, ``per_s`` (after compilation), ``compile_s`` and
``devices`` (DESIGN.md). Subcommands register themselves in ``COMMANDS``;
``render``, ``env`` and ``train`` are added by their layers.
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp
import numpy as np


def bench_physics(args) -> dict:
    """Vmapped quasi-static steps with contact under random actions, and the MuJoCo peer.

    JAX: one jitted ``vmap(step)`` over the batch per env step (warm-started
    Newton to the residual tolerance, the stall search's batch rule running
    the robots still iterating in compacted buffers, contact against the
    airway's ``ContactField``), timed over
    ``--steps`` env steps after a compile step and ``--warmup`` untimed steps
    (so the robots are inside the airway, many of them touching the wall).
    Peer: ``physics.peer``, one catheter on one thread, each env step = one
    action + 200 implicit 1 ms MuJoCo steps (run to rest), timed over the same
    number of actions. ``--stages`` adds ``stages_us_per_robot``, the median
    time of each solver stage on the final states (``physics.profile``).
    """
    from jaxbroncho.physics import RobotConfig, init_state, make_model, step
    from jaxbroncho.physics.peer import bench_peer
    from jaxbroncho.physics.validate import default_airway, random_actions
    from jaxbroncho.physics.wall import contact_field

    grid, entry, entry_dir, name = default_airway()
    grid = contact_field(grid)  # baked once per airway, outside the timing
    cfg = RobotConfig()
    model = make_model(cfg)
    s0 = jax.jit(init_state)(model, grid, entry, entry_dir)
    states = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (args.batch,) + x.shape), s0)
    f = jax.jit(jax.vmap(step, in_axes=(None, None, 0, 0, None, None)))
    acts = random_actions(jax.random.PRNGKey(0), (args.warmup + args.steps + 1, args.batch))
    t = time.perf_counter()
    states = jax.block_until_ready(f(model, grid, states, acts[0], entry, entry_dir))
    compile_s = time.perf_counter() - t
    # Untimed warm-up steps carry the robots from the entry, where nothing
    # touches, into the airway, so the timed steps see contact.
    for i in range(1, args.warmup + 1):
        states = f(model, grid, states, acts[i], entry, entry_dir)
    in_contact = float(jnp.mean(jnp.max(states.contact_force, -1) > 0))
    acts = acts[args.warmup:]
    t = time.perf_counter()
    conv = []
    for i in range(1, args.steps + 1):
        states = f(model, grid, states, acts[i], entry, entry_dir)
        conv.append(states.converged)
    jax.block_until_ready(states)
    seconds = time.perf_counter() - t
    per_s = args.batch * args.steps / seconds
    stages = None
    if args.stages:
        from jaxbroncho.physics.profile import stage_times

        nxt = random_actions(jax.random.PRNGKey(1), (1, args.batch))[0]  # the next step's
        stages = stage_times(model, grid, states, nxt, entry, entry_dir)
    peer = bench_peer(cfg.n_sheath + cfg.n_endo, 0.1, cfg.endo_diameter / 2,
                      cfg.endo_E * cfg.endo_I, cfg.step_bend,
                      np.asarray(acts[:, 0]).repeat(max(1, 50 // args.steps + 1))[:50])
    out = {
        "what": "physics",
        "batch": args.batch,
        "seconds": seconds,
        "per_s": per_s,
        "compile_s": compile_s,
        "devices": [str(d) for d in jax.devices()],
        "peer": "mujoco-catheter-capsule-chain",
        "peer_per_s": peer["peer_per_s"],
        "ratio": per_s / peer["peer_per_s"],
        "airway": name,
        "steps": args.steps,
        "warmup_steps": args.warmup,
        "in_contact_fraction": in_contact,
        "stalled_fraction": float(jnp.mean(states.stalled)),
        "mean_iterations": float(jnp.mean(states.iterations)),
        "converged_fraction": float(jnp.mean(jnp.stack(conv))),
        "jax_stepping": "jit(vmap(step)) per env step; Newton to tolerance with the "
                        "actuator stall search, <= max_iters iterations in all, the "
                        "unfinished robots compacted after 4, 8 and 12; "
                        "wall from the baked ContactField",
        "peer_stepping": f"1 thread; per action mj_step x {peer['peer_substeps']} (1 ms, "
                         "implicitfast) to rest",
        "peer_max_qvel_after_step": peer["peer_max_qvel_after_step"],
    }
    if stages is not None:
        out["stages_us_per_robot"] = stages
    return out


def bench_render(args) -> dict:
    """Frames per second of the endoscope camera (``jaxbroncho.render.bench``)."""
    from jaxbroncho.render.bench import bench_render as run

    return run(args.batch)


def bench_env(args) -> dict:
    """Full environment steps per second (``jaxbroncho.env.bench``)."""
    from jaxbroncho.env.bench import bench_env as run

    return run(args.batch, args.steps)


COMMANDS = {"physics": bench_physics, "render": bench_render, "env": bench_env}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("what", choices=sorted(COMMANDS))
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--steps", type=int, default=5, help="timed env steps (physics)")
    ap.add_argument("--warmup", type=int, default=20,
                    help="untimed env steps before timing (physics)")
    ap.add_argument("--stages", action="store_true",
                    help="physics: also time each solver stage (physics.profile; ~2 min more)")
    ap.add_argument("--json", action="store_true", help="print one JSON object last")
    args = ap.parse_args(argv)
    out = COMMANDS[args.what](args)
    if not args.json:
        for k, v in out.items():
            print(f"{k:20s} {v}")
    print(json.dumps(out))


if __name__ == "__main__":
    main()
