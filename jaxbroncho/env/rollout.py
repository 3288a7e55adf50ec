"""``python -m jaxbroncho.env.rollout --task UL5 --policy explorer --trials 80 --json``.

Runs ``--trials`` episodes in parallel (one vmapped, jitted step), each until
success, an exit or 500 actions, and reports the paper's metrics: success
rate, mean actions (successful trials), TL (tip path over reference path
length, successful trials), F max and F mean (newtons). ``--out ul5.mp4``
(or ``.gif``) writes a video of the first trial: the camera view beside a
frontal view of the robot in the airway.

The explorer replans (``--replan K``, 4 by default for ``--policy
explorer``): each episode that failed is simulated again from its state
before its first step in generation ``--replan-generation`` (3, where the
convenience prior hands over to the endoscope) K times with fresh noise,
and becomes its first part followed by the first continuation that reaches
the target. The physics is deterministic, so that is an episode the actions
taken produce from the reset, within the same action budget; the JSON says
how many episodes were replanned (``replanned``). ``--replan 0`` gives the
greedy explorer alone.

Each trial starts where its reset puts it: with ``EnvConfig``'s reset jitter
(3 mm of insertion, 0.05 rad per bend plane) unless ``--insertion-jitter 0
--bend-jitter 0`` asks for the fixed straight start; the JSON line says which.
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp
import numpy as np

from jaxbroncho import physics
from jaxbroncho.env.bronchoscopy import BronchoEnv
from jaxbroncho.env.config import EXIT_NAMES, EnvConfig
from jaxbroncho.env.explorer import (
    ExplorerConfig,
    explorer_action,
    lookahead_action,
    random_action,
)

POLICIES = ("explorer", "heuristic", "random")
REPLAN_DEFAULT = 4  # continuations per failed explorer episode on the command line


def make_policy(env: BronchoEnv, name: str, explorer: ExplorerConfig = ExplorerConfig()):
    """(EnvState, key) -> action for one environment."""
    if name == "explorer":
        return lambda es, key: lookahead_action(env, es, key, explorer)
    if name == "heuristic":
        return lambda es, key: explorer_action(env, es, key, explorer)
    if name == "random":
        return lambda es, key: random_action(env, es, key)
    raise ValueError(f"unknown policy {name!r}; use one of {', '.join(POLICIES)}")


def step_unfinished(env: BronchoEnv, state, action: jax.Array):
    """``vmap(env.step)`` of a batch (n, ...) with actions (n,), where the episodes
    that had already finished stay as they ended."""
    nxt = jax.vmap(env.step)(state, action)
    done = state.done > 0
    return jax.tree.map(
        lambda a, b: jnp.where(done.reshape(done.shape + (1,) * (a.ndim - 1)), a, b), state, nxt)


def policy_step(env: BronchoEnv, policy):
    """jit: (state (n, ...), keys (n, 2)) -> (state, action (n,)) for a policy
    ``(EnvState, key) -> action`` of one env; finished episodes stay as they ended."""

    def step(state, keys):
        action = jax.vmap(policy)(state.pipeline_state, keys)
        return step_unfinished(env, state, action), action

    return jax.jit(step)


@jax.jit
def _where_episode(hit, a, b):
    """Per episode (leading axis), the pytree ``a`` where ``hit`` (n,) bool, else ``b``."""
    return jax.tree.map(lambda x, y: jnp.where(hit.reshape((-1,) + (1,) * (x.ndim - 1)), x, y),
                        a, b)


def _run(env, step, state, key, log, record=False, progress=True, branch_generation=None,
         desc="rollout"):
    """Step a batch of episodes until all are done or ``max_actions`` steps.

    ``log`` (n, max_actions) int32 numpy receives, in place, each episode's
    action at its step index (``EnvState.steps``). Returns (final state,
    branch state, trace). The branch state holds, per episode, the state
    before the first step taken with the tip in generation
    ``branch_generation`` or deeper (the reset state where the tip never got
    there, or when ``branch_generation`` is None).
    """
    from tqdm import tqdm

    n = state.done.shape[0]
    branch = state
    taken = jnp.zeros(n, bool)
    trace = []
    bar = tqdm(total=env.config.max_actions, desc=desc, disable=not progress, leave=False)
    for _ in range(env.config.max_actions):
        if record:
            es = jax.tree.map(lambda x: x[0], state.pipeline_state)
            pos, rot = physics.tip_pose(env.model, es.robot)
            trace.append(
                (np.asarray(pos), np.asarray(rot), np.asarray(es.robot.nodes), int(es.task))
            )
        if branch_generation is not None:
            hit = (state.pipeline_state.k >= branch_generation) & ~taken & (state.done == 0)
            branch = _where_episode(hit, state, branch)
            taken = taken | hit
        live = np.asarray(state.done == 0)
        at = np.asarray(state.pipeline_state.steps)
        key, k = jax.random.split(key)
        state, action = step(state, jax.random.split(k, n))
        log[live, at[live]] = np.asarray(action)[live]
        bar.update(1)
        if bool(jnp.all(state.done > 0)):
            break
    bar.close()
    return state, branch, trace


def run_episodes(env, step, state, key, log, record=False, progress=True, desc="rollout"):
    """Step a batch of episodes with ``step(state, keys (n, 2)) -> (state, action (n,))``
    (finished episodes must stay as they ended) until all are done.

    For policies other than the scripted ones (the trained agent). ``log``
    as in ``_run``. Returns (final state, trace of episode 0 when ``record``).
    """
    state, _, trace = _run(env, step, state, key, log, record, progress, desc=desc)
    return state, trace


def reset_keys(seed: int, trials: int) -> jax.Array:
    """The (trials, 2) reset keys ``run_trials`` uses for ``seed``."""
    _, k_reset = jax.random.split(jax.random.PRNGKey(seed))
    return jax.random.split(k_reset, trials)


def run_trials(
    env: BronchoEnv, policy, trials: int, seed: int = 0, record: bool = False,
    progress: bool = True, replan: int = 0, replan_generation: int = 3,
    return_actions: bool = False,
):
    """Run ``trials`` episodes to their end.

    With ``replan`` > 0 the explorer replans the episodes that failed: from
    each one's state before its first step in generation
    ``replan_generation`` (by default where the convenience prior hands over
    to the endoscope; the reset state if it never got there) it simulates
    ``replan`` continuations with fresh noise, and the episode becomes its
    first part followed by the first continuation that reaches the target
    (kept as it was if none does). The physics is deterministic, so the
    episode reported is one that the actions taken produce from the reset
    (``reset_keys``; tests/env/test_rollout.py replays them); the action
    budget counts the whole episode.

    Returns:
      metrics: per-trial ``state.metrics`` at the end, numpy (trials,) each;
        with ``replan``, also ``episode/replanned`` (1 where the episode is a
        replanned one).
      trace: with ``record``, trial 0's (tip position (3,), tip rotation
        (3, 3), robot nodes (n, 3), task row) per step, for ``write_video``
        (the first attempt, also where trial 0 was replanned).
      actions: with ``return_actions``, (trials, max_actions) int32, each
        episode's actions in order as the policy chose them (before the
        convenience prior), -1 after its end.
    """
    if replan < 0:
        raise ValueError(f"replan = {replan}: use 0 (off) or a number of continuations")
    if not 0 <= replan_generation <= 32:
        raise ValueError(f"replan_generation = {replan_generation}: use a generation in [0, 32]")
    reset = jax.jit(jax.vmap(env.reset))
    step = policy_step(env, policy)
    key, _ = jax.random.split(jax.random.PRNGKey(seed))
    k_replan = jax.random.fold_in(jax.random.PRNGKey(seed), 1)
    state = reset(reset_keys(seed, trials))
    log = np.full((trials, env.config.max_actions), -1, np.int32)
    state, branch, trace = _run(env, step, state, key, log, record, progress,
                                replan_generation if replan else None)
    metrics = {k: np.array(v) for k, v in state.metrics.items()}
    failed = np.flatnonzero(metrics["episode/success"] <= 0) if replan else []
    if replan:
        metrics["episode/replanned"] = np.zeros(trials, np.float32)
    if len(failed):
        # replan continuations of each failed episode, side by side in one batch.
        idx = np.repeat(failed, replan)
        start = jax.tree.map(lambda x: x[jnp.asarray(idx)], branch)
        first = np.asarray(start.pipeline_state.steps)
        sub = np.where(np.arange(log.shape[1]) < first[:, None], log[idx], -1)
        end, _, _ = _run(env, step, start, k_replan, sub, progress=progress, desc="replan")
        ok = np.asarray(end.metrics["episode/success"] > 0).reshape(len(failed), replan)
        for i, trial in enumerate(failed):
            if ok[i].any():
                j = i * replan + int(np.argmax(ok[i]))
                for name, v in end.metrics.items():
                    metrics[name][trial] = np.asarray(v[j])
                metrics["episode/replanned"][trial] = 1.0
                log[trial] = sub[j]
    return (metrics, trace, log) if return_actions else (metrics, trace)


def summarise(metrics: dict) -> dict:
    ok = metrics["episode/success"] > 0
    reasons = metrics["episode/exit_reason"].astype(int)
    pick = (lambda v: float(np.mean(v[ok]))) if ok.any() else (lambda v: None)
    out = {
        "success_rate": float(ok.mean()),
        "mean_actions": pick(metrics["episode/actions"]),
        "tl": pick(metrics["episode/tl"]),
        "f_max": float(np.mean(metrics["episode/f_max"])),
        "f_mean": float(np.mean(metrics["episode/f_mean"])),
        "generation_reached": float(np.mean(metrics["episode/generation"])),
        "exits": {EXIT_NAMES[i]: int(np.sum(reasons == i)) for i in np.unique(reasons)},
        "trials": int(len(ok)),
    }
    if "episode/replanned" in metrics:
        out["replanned"] = int(np.sum(metrics["episode/replanned"] > 0))
    anatomy = metrics.get("episode/anatomy")
    if anatomy is not None and np.any(anatomy != 0):
        out["success_by_anatomy"] = {
            int(a): float(ok[anatomy == a].mean()) for a in np.unique(anatomy.astype(int))
        }
    return out


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--case", default="default")
    ap.add_argument("--task", default="UL5", help="UL5, UR5, LL5, LOBE:GEN[:RULE] or random")
    ap.add_argument("--policy", default="explorer", choices=POLICIES)
    ap.add_argument("--trials", type=int, default=80)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--max-actions", type=int, default=500)
    ap.add_argument("--anatomies", type=int, default=1,
                    help="domain randomisation: the case and N-1 trees from the next seeds")
    ap.add_argument("--insertion-jitter", type=float, default=EnvConfig.insertion_jitter,
                    metavar="M", help="reset jitter of the start's insertion, m (0: fixed)")
    ap.add_argument("--bend-jitter", type=float, default=EnvConfig.bend_jitter,
                    metavar="RAD", help="reset jitter of the start's bends, rad (0: straight)")
    ap.add_argument("--noise", type=float, default=ExplorerConfig.noise, help="explorer noise")
    ap.add_argument("--explorer", default="{}", metavar="JSON",
                    help='ExplorerConfig fields, e.g. \'{"sheath_bend_max": 0.65}\'')
    ap.add_argument("--replan", type=int, default=None, metavar="K",
                    help="replan each failed episode with K continuations from generation "
                         f"--replan-generation (0: off; default {REPLAN_DEFAULT} for the "
                         "explorer, 0 for the other policies)")
    ap.add_argument("--replan-generation", type=int, default=3, metavar="G")
    ap.add_argument("--out", default=None, help="video of trial 0 (.mp4 or .gif)")
    ap.add_argument("--json", action="store_true", help="one JSON object on the last line")
    args = ap.parse_args(argv)
    if args.trials < 1:
        raise SystemExit("--trials must be at least 1")
    if args.replan is None:
        args.replan = REPLAN_DEFAULT if args.policy == "explorer" else 0
    if args.replan < 0:
        raise SystemExit(f"--replan {args.replan}: use 0 (off) or a positive count")
    if not 0 <= args.replan_generation <= 32:
        raise SystemExit(f"--replan-generation {args.replan_generation}: use 0 (the reset) to 32")
    if args.out and not args.out.lower().endswith((".mp4", ".gif")):
        raise SystemExit(f"--out {args.out!r}: use a .mp4 or .gif file")
    try:
        cfg = EnvConfig(case=args.case, task=args.task, max_actions=args.max_actions,
                        anatomies=args.anatomies, insertion_jitter=args.insertion_jitter,
                        bend_jitter=args.bend_jitter)
    except ValueError as err:
        raise SystemExit(str(err)) from None
    try:
        fields = json.loads(args.explorer)
        if not isinstance(fields, dict):
            raise ValueError("--explorer must be a JSON object")
        explorer = ExplorerConfig(**{"noise": args.noise, **fields})
    except (ValueError, TypeError) as err:
        raise SystemExit(f"--explorer {args.explorer!r}: {err}") from None
    env = BronchoEnv(cfg)
    policy = make_policy(env, args.policy, explorer)
    t0 = time.perf_counter()
    metrics, trace = run_trials(
        env, policy, args.trials, args.seed, record=bool(args.out), progress=not args.json,
        replan=args.replan, replan_generation=args.replan_generation,
    )
    out = {
        "case": args.case,
        "task": args.task,
        "policy": args.policy,
        **({"explorer": fields} if fields and args.policy != "random" else {}),
        **({"replan": args.replan, "replan_generation": args.replan_generation}
           if args.replan else {}),
        "insertion_jitter": cfg.insertion_jitter,
        "bend_jitter": cfg.bend_jitter,
        **summarise(metrics),
        "seconds": round(time.perf_counter() - t0, 1),
    }
    if args.out:
        from jaxbroncho.env.video import write_video

        write_video(env, trace, args.out)
        out["video"] = args.out
    print(json.dumps(out) if args.json else json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
