"""Benchmarks: ``python -m jaxbroncho.bench WHAT [--batch N] [--json]``.

Each subcommand prints one JSON object as its last line with ``what``,
``batch``, ``seconds``, ``per_s`` (after compilation), ``compile_s`` and
``devices`` (``CONTRACT``; ``check_report`` refuses a report that lacks one
or has one of the wrong type, before it is printed).
Without ``--json`` a table of the fields comes first. ``COMMANDS`` maps each
subcommand to its layer's bench: ``jaxbroncho.physics.bench``, ``jaxbroncho.render.bench``,
``jaxbroncho.env.bench`` and ``jaxbroncho.agents.bench``; this module parses
the arguments, checks each report against the contract and prints it.
"""

from __future__ import annotations

import argparse
import json
import math


def bench_physics(args) -> dict:
    """Vmapped physics steps with contact, and the MuJoCo peer (``jaxbroncho.physics.bench``)."""
    from jaxbroncho.physics.bench import bench_physics as run

    return run(args.batch, args.steps, args.warmup, args.n_sheath, args.n_endo, args.stages)


def bench_render(args) -> dict:
    """Frames per second of the endoscope camera (``jaxbroncho.render.bench``)."""
    from jaxbroncho.render.bench import bench_render as run

    return run(args.batch)


def bench_env(args) -> dict:
    """Full environment steps per second (``jaxbroncho.env.bench``); with
    ``--autoreset``, what the training auto-reset adds per step
    (``bench_autoreset``, for a ``--rollout``-step rollout)."""
    from jaxbroncho.env import bench as env_bench

    if args.autoreset:
        return env_bench.bench_autoreset(args.batch, args.steps, args.rollout)
    return env_bench.bench_env(args.batch, args.steps)


def bench_train(args) -> dict:
    """PPO training env-steps per second, the update included (``jaxbroncho.agents.bench``)."""
    from jaxbroncho.agents.bench import bench_train as run

    return run(args.batch, args.steps)


COMMANDS = {"physics": bench_physics, "render": bench_render, "env": bench_env,
            "train": bench_train}

# The fields every report carries, and those only the physics bench adds.
CONTRACT = {"what": str, "batch": int, "seconds": float, "per_s": float, "compile_s": float,
            "devices": list}
PHYSICS_CONTRACT = {"peer": str, "peer_per_s": float, "ratio": float}


def check_report(what: str, out: dict) -> dict:
    """``out`` if it keeps the bench contract, else a ``ValueError`` naming the field.

    Numbers must be finite (and ``seconds`` and ``per_s`` positive): a bench
    that timed nothing must not print a rate.
    """
    want = dict(CONTRACT, **(PHYSICS_CONTRACT if what == "physics" else {}))
    for name, kind in want.items():
        if name not in out:
            raise ValueError(f"bench {what!r}: the report has no {name!r} field")
        value, bound = out[name], ">= 0" if name == "compile_s" else "> 0"
        if isinstance(value, bool):  # a bool is an int to Python, never a count or a rate
            ok = False
        elif kind is float:
            ok = isinstance(value, (int, float)) and math.isfinite(value) and (
                value >= 0 if name == "compile_s" else value > 0)
        else:
            ok = isinstance(value, kind)
        if not ok:
            raise ValueError(f"bench {what!r}: field {name!r} = {value!r} is not "
                             + (f"a finite number {bound}" if kind is float else
                                f"of type {kind.__name__}"))
    if out["what"] != what or out["batch"] < 1 or not out["devices"]:
        raise ValueError(f"bench {what!r}: 'what', 'batch' or 'devices' wrong in {out!r}")
    if what == "physics" and not math.isclose(out["ratio"], out["per_s"] / out["peer_per_s"],
                                              rel_tol=1e-6):
        raise ValueError(f"bench 'physics': ratio {out['ratio']} != per_s / peer_per_s")
    return out


def _count(lo: int):
    """An argparse type: an int >= ``lo``, refused with its bound before anything runs."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
        if value < lo:
            raise argparse.ArgumentTypeError(f"{value} must be >= {lo}")
        return value

    return parse


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("what", choices=sorted(COMMANDS))
    ap.add_argument("--batch", type=_count(1), default=1024)
    ap.add_argument("--steps", type=_count(1), default=5,
                    help="what is timed: env steps (physics, env), PPO updates (train)")
    ap.add_argument("--warmup", type=_count(0), default=None,
                    help="physics: untimed env steps before timing (default 20)")
    ap.add_argument("--n-sheath", type=_count(1), default=None,
                    help="physics: sheath elements (default RobotConfig's, 20)")
    ap.add_argument("--n-endo", type=_count(1), default=None,
                    help="physics: endoscope elements (default RobotConfig's, 12)")
    ap.add_argument("--stages", action="store_true",
                    help="physics: also time each solver stage (~2 min more)")
    ap.add_argument("--autoreset", action="store_true",
                    help="env: time the cached auto-reset's step and refresh against the "
                         "plain step (and ResampleAutoReset's step)")
    ap.add_argument("--rollout", type=_count(1), default=None,
                    help="env --autoreset: rollout length per refresh (default 32)")
    ap.add_argument("--json", action="store_true", help="print one JSON object last")
    args = ap.parse_args(argv)
    given = {"--warmup": args.warmup is not None, "--n-sheath": args.n_sheath is not None,
             "--n-endo": args.n_endo is not None, "--stages": args.stages}
    physics_only = [flag for flag, on in given.items() if on]
    if args.what != "physics" and physics_only:
        verb = "apply" if len(physics_only) > 1 else "applies"
        ap.error(f"{', '.join(physics_only)} only {verb} to 'physics', not {args.what!r}")
    if args.what != "env" and args.autoreset:
        ap.error(f"--autoreset only applies to 'env', not {args.what!r}")
    if args.rollout is not None and not args.autoreset:
        ap.error("--rollout only applies to 'env --autoreset'")
    if args.warmup is None:
        args.warmup = 20
    if args.rollout is None:
        args.rollout = 32
    out = check_report(args.what, COMMANDS[args.what](args))
    if not args.json:
        for k, v in out.items():
            print(f"{k:20s} {v}")
    print(json.dumps(out))


if __name__ == "__main__":
    main()
