"""``python -m jaxbroncho.evaluate``: the paper's metrics for a trained agent or a baseline.

  python -m jaxbroncho.evaluate runs/ul5-small --trials 80 --json --out ul5_agent.gif
  python -m jaxbroncho.evaluate runs/ul5-small --task UR5      # another target, same agent
  python -m jaxbroncho.evaluate --method aea --task UL5 --trials 80 --seeds 3 --json

RUN is the ``--logdir`` of ``python -m jaxbroncho.train`` (it holds
``checkpoints/`` and ``encoder/``): the latest checkpoint's agent runs
``--trials`` randomised episodes, greedy and sampled, on the run's case and
task or on ``--case``/``--task``. ``--method dqnn RUN`` evaluates a DQNN
run (``python -m jaxbroncho.agents.dqn``) greedily. ``--method aea`` (the paper's image-based
baseline, ``agents/baselines.py``) or ``--method explorer`` (the scripted
look-ahead explorer, without replanning) needs no run. ``--seeds N`` repeats
the trials with N reset seeds (``--seed``, ``--seed + 1``, ...) and reports
SR as the mean and standard deviation over them, the paper's form; the
other metrics pool every trial. F max and F avg are also given in the
paper's unit, 0.1 N (``f_max_01n``, ``f_avg_01n``). ``--out`` writes a
video of trial 0 of the first seed (its view beside the robot in the
airway). With ``--json`` the last line is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

METHODS = ("agent", "aea", "explorer", "dqnn")


def pooled(summaries: list[dict], metrics: list[dict]) -> dict:
    """The paper's Table I row over seeds: SR mean and std (percent) over the
    seeds' summaries; NA and TL over the successful trials of all seeds; F
    max and F avg over all trials (N and 0.1 N); for the agent, the share of
    each action taken (mean over the seeds)."""
    from jaxbroncho.env.rollout import summarise

    sr = np.array([100.0 * s["success_rate"] for s in summaries])
    allm = {k: np.concatenate([m[k] for m in metrics]) for k in metrics[0]}
    total = summarise(allm)
    row = {"sr": float(sr.mean()), "sr_std": float(sr.std()), "na": total["mean_actions"],
            "tl": total["tl"], "f_max": total["f_max"], "f_avg": total["f_mean"],
            "f_max_01n": 10.0 * total["f_max"], "f_avg_01n": 10.0 * total["f_mean"],
            "generation_reached": total["generation_reached"], "exits": total["exits"],
            "trials": total["trials"], "seeds": len(summaries),
            "sr_per_seed": [float(v) for v in sr]}
    if all("action_share" in s for s in summaries):  # the agent's: mean over the seeds
        names = summaries[0]["action_share"]
        row["action_share"] = {k: round(float(np.mean([s["action_share"][k] for s in summaries])),
                                        4) for k in names}
    return row


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", nargs="?", default=None,
                    help="the training run folder (train --logdir); --method agent only")
    ap.add_argument("--method", default="agent", choices=METHODS,
                    help="agent (a trained run), dqnn (a DQNN run), aea (the image-based "
                         "baseline) or explorer")
    ap.add_argument("--task", default=None, help="default: the run's task (baselines: UL5)")
    ap.add_argument("--case", default=None, help="default: the run's case (baselines: default)")
    ap.add_argument("--trials", type=int, default=80, help="trials per seed")
    ap.add_argument("--seeds", type=int, default=1, help="reset seeds (SR mean +- std)")
    ap.add_argument("--seed", type=int, default=1000, help="the first reset seed")
    ap.add_argument("--mask-revisit", type=int, default=None, metavar="H",
                    help="--method agent: evaluate with the env's mask_revisit set to H (the "
                         "mask leaves out actions that return to one of the last H actuations; "
                         "the policy's logits are unchanged, only masked; default: the run's)")
    ap.add_argument("--greedy-only", action="store_true", help="skip the sampled policy")
    ap.add_argument("--out", default=None, help="video of greedy trial 0 (.gif or .mp4)")
    ap.add_argument("--track", default=None, metavar="NPZ",
                    help="greedy trial 0's tip positions and the task's reference path "
                         "(.npz; scripts/fig5_trajectories.py plots them)")
    ap.add_argument("--json", action="store_true", help="one JSON object on the last line")
    ap.add_argument("--no-progress", action="store_true",
                    help="no progress bars (they go to stderr, the JSON to stdout)")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    if args.trials < 1:
        raise SystemExit(f"evaluate: --trials {args.trials}: use at least 1")
    if args.seeds < 1:
        raise SystemExit(f"evaluate: --seeds {args.seeds}: use at least 1")
    if args.out and not args.out.lower().endswith((".gif", ".mp4")):
        raise SystemExit(f"evaluate: --out {args.out!r}: use a .gif or .mp4 file")
    if args.track and not args.track.lower().endswith(".npz"):
        raise SystemExit(f"evaluate: --track {args.track!r}: use a .npz file")
    if args.method in ("agent", "dqnn") and args.run is None:
        raise SystemExit(f"evaluate: --method {args.method} needs a run folder"
                         if args.method == "dqnn" else
                         "evaluate: give a training run folder, or a baseline with --method")
    if args.method in ("aea", "explorer") and args.run is not None:
        raise SystemExit(f"evaluate: --method {args.method} takes no run folder")
    out = run_agent(args) if args.method == "agent" else run_baseline(args)
    out["wall_s"] = round(time.perf_counter() - t0, 1)
    print(json.dumps(out) if args.json else json.dumps(out, indent=1))


def save_track(env, trace, metrics: dict, path: str) -> str:
    """Write trial 0's ``trace`` (``run_episodes``' record) as ``path`` (.npz): ``tips``
    (actions, 3) m, the tip before each of the episode's actions (from the reset on;
    the last one is a step short of the end); ``task`` (its name); ``lines`` (K, P, 3) m,
    the task's reference path branches; ``target`` (3,) m; ``success`` and ``exit``
    (the exit name) of that trial. Returns ``path``."""
    from jaxbroncho.env.config import EXIT_NAMES

    row = int(trace[0][3]) if trace else 0
    t = env.tasks
    num = int(t.num[row])
    n = max(1, int(metrics["episode/actions"][0]))  # the trace runs on after its end
    np.savez_compressed(
        path, tips=np.stack([np.asarray(tr[0]) for tr in trace[:n]]),
        lines=np.asarray(t.lines[row, :num]), target=np.asarray(t.target[row]),
        task=env.config.task,
        success=bool(metrics["episode/success"][0] > 0),
        exit=EXIT_NAMES[int(metrics["episode/exit_reason"][0])])
    return path


def run_baseline(args) -> dict:
    """AEA, the explorer or a DQNN run over ``args.seeds`` x ``args.trials`` episodes."""
    import jax

    from jaxbroncho.agents.pipeline import use_compilation_cache
    from jaxbroncho.env.rollout import reset_keys, run_episodes, summarise

    use_compilation_cache()
    progress = not args.no_progress
    try:
        env, step, task, case = _baseline(args, progress)
    except ValueError as err:
        raise SystemExit(f"evaluate: {err}") from None
    reset = jax.jit(jax.vmap(env.reset))
    summaries, metrics, trace = [], [], []
    for i in range(args.seeds):
        seed = args.seed + i
        log = np.full((args.trials, env.config.max_actions), -1, np.int32)
        state, tr = run_episodes(env, step, reset(reset_keys(seed, args.trials)),
                                 jax.random.PRNGKey(seed), log,
                                 record=bool(args.out or args.track) and i == 0,
                                 progress=progress, desc=f"{args.method} seed {seed}")
        m = {k: np.array(v) for k, v in state.metrics.items()}
        summaries.append(summarise(m))
        metrics.append(m)
        trace = trace or tr
    out = {"method": args.method, "case": case, "task": task, **pooled(summaries, metrics)}
    if args.track:
        out["track"] = save_track(env, trace, metrics[0], args.track)
    if args.out:
        from jaxbroncho.env.video import write_video

        write_video(env, trace, args.out)
        out["video"] = args.out
    return out


def _baseline(args, progress: bool):
    """(env, jitted batched step (state, keys) -> (state, action), task, case) of
    ``args.method``; ``ValueError`` for a bad task, case or run folder."""
    import jax
    import jax.numpy as jnp

    from jaxbroncho.env import BronchoEnv, EnvConfig
    from jaxbroncho.env.rollout import make_policy, policy_step, step_unfinished

    if args.method == "dqnn":
        from jaxbroncho.agents import dqn

        meta = dqn.read_meta(args.run)
        task, case = args.task or meta["task"], args.case or meta["case"]
        env = dqn.make_env(case, task, meta["image_size"], meta["max_actions"],
                           progress=progress)
        net, params, _, _ = dqn.load(args.run, env.observation_size["pixels/frames"])

        @jax.jit
        def step(state, keys):  # greedy: the keys are not used
            del keys
            action = jnp.argmax(net.apply(params, state.obs["pixels/frames"]), axis=-1)
            return step_unfinished(env, state, action), action

        return env, step, task, case
    task, case = args.task or "UL5", args.case or "default"
    # The paper gives its baselines the convenience prior.
    env = BronchoEnv(EnvConfig(case=case, task=task, prior=True), progress=progress)
    if args.method == "aea":
        from jaxbroncho.agents.baselines import aea_action

        policy = lambda es, key: aea_action(env, es, key)  # noqa: E731
    else:
        policy = make_policy(env, "explorer")
    return env, policy_step(env, policy), task, case


def run_agent(args) -> dict:
    """A trained run's latest checkpoint, greedy (and sampled) over the seeds."""
    from jaxbroncho.agents import checkpoint as ckpt

    try:
        cfg, step = ckpt.saved_config(args.run)
        cfg = cfg.replace(task=args.task or cfg.task, case=args.case or cfg.case,
                          eval_trials=args.trials)
        if args.mask_revisit is not None:
            cfg = cfg.replace(mask_revisit=args.mask_revisit)
        from jaxbroncho.env import EnvConfig

        EnvConfig(**cfg.env_settings())
    except ValueError as err:
        raise SystemExit(f"evaluate: {err}") from None

    from jaxbroncho.agents.evaluation import Evaluator
    from jaxbroncho.agents.pipeline import Run, use_compilation_cache

    use_compilation_cache()
    progress = not args.no_progress
    run = Run(cfg, Path(args.run), progress=progress)
    params, norm, env_steps = run.load_agent(step)
    evaluate = Evaluator(run.env, run.agent)  # one compiled step for every seed and policy

    def over_seeds(greedy: bool):
        runs = [evaluate(params, norm, args.trials, greedy, args.seed + i,
                         record=greedy and bool(args.out or args.track) and i == 0,
                         progress=progress)
                for i in range(args.seeds)]
        return [r[0] for r in runs], [r[1] for r in runs], runs[0][2]

    sums, mets, trace = over_seeds(True)
    greedy = pooled(sums, mets)
    out = {"method": "agent", "run": str(args.run), "step": step, "env_steps": env_steps,
           "case": cfg.case, "task": cfg.task, "mask_revisit": cfg.mask_revisit, **greedy,
           "eval_success_rate": greedy["sr"] / 100.0, "f_mean": greedy["f_avg"]}
    if not args.greedy_only:
        sampled = pooled(*over_seeds(False)[:2])
        out["eval_success_rate_sampled"] = sampled["sr"] / 100.0
        out["eval_sampled"] = sampled
    if args.track:
        out["track"] = save_track(run.env, trace, mets[0], args.track)
    if args.out:
        from jaxbroncho.env.video import write_video

        write_video(run.env, trace, args.out)
        out["video"] = args.out
    return out


if __name__ == "__main__":
    main()
