"""``python -m jaxbroncho.viewer.record --policy explorer --task UL5 --out ul5.npz``.

Records one episode of a scripted policy (``env.rollout``'s ``explorer``,
``heuristic`` or ``random``) in the viewer's recording format, to play back
in the viewer (``--play ul5.npz`` or its Load button) or to add to Stage I
data. The policy drives a ``Session`` (one env, unbatched), the same step
the viewer replays, so the file replays exactly.
"""

from __future__ import annotations

import argparse
import json
import sys

import jax

from jaxbroncho.viewer.recording import Recording
from jaxbroncho.viewer.session import Session


def record_policy(session: Session, policy: str, seed: int = 0, max_steps: int | None = None,
                  explorer=None) -> Recording:
    """Reset ``session`` with ``seed`` and let ``policy`` drive it until the episode
    ends (or ``max_steps`` actions); returns the ``Recording`` (source = the policy).

    The policy's noise key for step t is ``fold_in(PRNGKey(seed), t)``.
    """
    from jaxbroncho.env.explorer import ExplorerConfig
    from jaxbroncho.env.rollout import POLICIES, make_policy

    if policy not in POLICIES:
        raise ValueError(f"unknown policy {policy!r}; use one of {', '.join(POLICIES)}")
    if max_steps is not None and (isinstance(max_steps, bool) or max_steps < 1):
        raise ValueError(f"max_steps must be a positive int, got {max_steps!r}")
    env = session.env
    choose = jax.jit(lambda tasks, es, key: make_policy(
        env.replace(tasks=tasks), policy, explorer or ExplorerConfig())(es, key))
    session.reset(seed)
    limit = env.config.max_actions if max_steps is None else max_steps
    base = jax.random.PRNGKey(seed)
    for t in range(limit):
        if session.done:
            break
        key = jax.random.fold_in(base, t)
        action = int(choose(session.tasks, session.state.pipeline_state, key))
        session.act(action)
    session.source = policy
    return session.recording()


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policy", default="explorer", help="explorer, heuristic or random")
    ap.add_argument("--case", default="default")
    ap.add_argument("--task", default="UL5")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--max-actions", type=int, default=None)
    ap.add_argument("--out", required=True, help="the recording (.npz)")
    args = ap.parse_args(argv)
    from jaxbroncho.agents.pipeline import use_compilation_cache
    from jaxbroncho.env import BronchoEnv, EnvConfig
    from jaxbroncho.env.rollout import POLICIES

    if args.policy not in POLICIES:
        raise SystemExit(f"record: unknown policy {args.policy!r}; "
                         f"use one of {', '.join(POLICIES)}")
    try:
        cfg = EnvConfig(case=args.case, task=args.task)
    except ValueError as err:
        raise SystemExit(f"record: {err}") from None
    use_compilation_cache()
    session = Session(BronchoEnv(cfg), seed=args.seed)
    rec = record_policy(session, args.policy, args.seed, args.max_actions)
    path = rec.save(args.out)
    m = session.view().metrics
    print(json.dumps({"out": str(path), "steps": rec.size, "policy": args.policy,
                      "task": args.task, "exit": m["exit"], "generation": m["generation"],
                      "distance_mm": round(1e3 * m["distance"], 1)}))
    sys.stdout.flush()


if __name__ == "__main__":
    main()
