"""``python -m jaxbroncho.evaluate RUN``: evaluate a trained agent saved under a run folder.

  python -m jaxbroncho.evaluate runs/ul5-small --trials 80 --json --out ul5_agent.gif
  python -m jaxbroncho.evaluate runs/ul5-small --task UR5      # another target, same agent

RUN is the ``--logdir`` of ``python -m jaxbroncho.train`` (it holds
``checkpoints/`` and ``encoder/``). The latest checkpoint's agent runs
``--trials`` randomised episodes, greedy and sampled, on the run's case and
task or on ``--case``/``--task``; ``--out`` writes a video of greedy trial 0
(its view beside the robot in the airway). With ``--json`` the last line is
one JSON object.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", help="the training run folder (train --logdir)")
    ap.add_argument("--task", default=None, help="default: the run's task")
    ap.add_argument("--case", default=None, help="default: the run's case")
    ap.add_argument("--trials", type=int, default=80)
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--greedy-only", action="store_true", help="skip the sampled policy")
    ap.add_argument("--out", default=None, help="video of greedy trial 0 (.gif or .mp4)")
    ap.add_argument("--json", action="store_true", help="one JSON object on the last line")
    ap.add_argument("--no-progress", action="store_true",
                    help="no progress bars (they go to stderr, the JSON to stdout)")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    if args.trials < 1:
        raise SystemExit(f"evaluate: --trials {args.trials}: use at least 1")
    if args.out and not args.out.lower().endswith((".gif", ".mp4")):
        raise SystemExit(f"evaluate: --out {args.out!r}: use a .gif or .mp4 file")
    from jaxbroncho.agents import checkpoint as ckpt

    try:
        cfg, step = ckpt.saved_config(args.run)
        cfg = cfg.replace(task=args.task or cfg.task, case=args.case or cfg.case,
                          eval_trials=args.trials)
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
    evaluate = Evaluator(run.env, run.agent)  # one compiled step for both policies
    greedy, _, trace = evaluate(params, norm, args.trials, True, args.seed,
                                record=bool(args.out), progress=progress)
    out = {"run": str(args.run), "step": step, "env_steps": env_steps, "case": cfg.case,
           "task": cfg.task, "eval_success_rate": greedy["success_rate"],
           "na": greedy["mean_actions"], "tl": greedy["tl"], "f_max": greedy["f_max"],
           "f_mean": greedy["f_mean"], "generation_reached": greedy["generation_reached"],
           "exits": greedy["exits"], "trials": greedy["trials"]}
    if not args.greedy_only:
        sampled, _, _ = evaluate(params, norm, args.trials, False, args.seed,
                                 progress=progress)
        out["eval_success_rate_sampled"] = sampled["success_rate"]
        out["eval_sampled"] = sampled
    if args.out:
        from jaxbroncho.env.video import write_video

        write_video(run.env, trace, args.out)
        out["video"] = args.out
    out["wall_s"] = round(time.perf_counter() - t0, 1)
    print(json.dumps(out) if args.json else json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
