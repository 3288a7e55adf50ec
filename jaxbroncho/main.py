"""``python -m jaxbroncho.main``: the main job on the default small config.

What ``bash scripts/run.sh`` runs. It grows the default anatomy and writes its
picture, mesh and morphometry report under ``out/``, then drives the robot
towards the UL5 target with the scripted explorer (replanning failed trials
from the hand-over, ``--replan``) and writes a video of the first attempt of
trial 0 and the paper's metrics. Last it trains the BronchoCopilot agent (all three
stages) on a generation-3 target with a budget that fits about 20 minutes on two cores,
evaluates it and writes its video, learning curve and metrics under ``out/agent/``.
That short budget takes the ``bc`` preset's imitation warm start: from the reward
alone (the ``small`` preset, ``train``'s default) 100k steps of LLL:3 reached the
target in 90% of sampled trials and in no greedy one (docs/log/agents.md).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

TRAIN_TASK = "LLL:3"
TRAIN_STEPS = 30_000
TRAIN_TRIALS = 20


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--case", default="default", help="airway case")
    ap.add_argument("--task", default="UL5", help="navigation task of the rollout")
    ap.add_argument("--trials", type=int, default=4, help="explorer trials")
    ap.add_argument("--replan", type=int, default=4, metavar="K",
                    help="continuations the explorer simulates per failed trial (0: off)")
    ap.add_argument("--train-task", default=TRAIN_TASK, help="the agent's task")
    ap.add_argument("--train-steps", type=int, default=TRAIN_STEPS,
                    help="the agent's PPO budget in env steps (0: skip training)")
    ap.add_argument("--eval-trials", type=int, default=TRAIN_TRIALS,
                    help="the agent's evaluation trials")
    ap.add_argument("--out", default="out", help="output folder")
    args = ap.parse_args(argv)
    if args.train_steps < 0 or args.eval_trials < 1:
        raise SystemExit("--train-steps must be >= 0 and --eval-trials >= 1")
    if args.trials < 1:
        raise SystemExit("--trials must be at least 1")
    if args.replan < 0:
        raise SystemExit(f"--replan {args.replan}: use 0 (off) or a positive count")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    from jaxbroncho.airways import build_airway, get_case
    from jaxbroncho.airways.mesh import export_mesh
    from jaxbroncho.airways.report import airway_report
    from jaxbroncho.airways.show import draw_tree

    print(f"[1/3] airway '{args.case}': growing the tree and baking its SDF "
          "(a few minutes the first time, cached after)")
    airway = build_airway(get_case(args.case))
    draw_tree(airway, str(out / "tree.png"))
    mesh = airway.mesh()
    export_mesh(mesh, str(out / "tree.stl"))
    report = airway_report(airway, samples=50_000, mesh=False)
    report["mesh_watertight"] = bool(mesh.is_watertight)
    (out / "airway_report.json").write_text(json.dumps(report, indent=1))
    print(f"      wrote {out / 'tree.png'}, {out / 'tree.stl'}, {out / 'airway_report.json'}")

    from jaxbroncho.env import BronchoEnv, EnvConfig
    from jaxbroncho.env.rollout import make_policy, run_trials, summarise
    from jaxbroncho.env.video import write_video

    print(f"[2/3] environment: the scripted explorer on {args.task}, {args.trials} trials "
          "(compiles first, a minute or two)")
    env = BronchoEnv(EnvConfig(case=args.case, task=args.task), airway=airway)
    metrics, trace = run_trials(env, make_policy(env, "explorer"), args.trials, record=True,
                                replan=args.replan)
    summary = {"case": args.case, "task": args.task, "policy": "explorer",
               "replan": args.replan, **summarise(metrics)}
    video = out / f"{args.task.lower().replace(':', '_')}.gif"
    write_video(env, trace, str(video))
    (out / "rollout.json").write_text(json.dumps(summary, indent=1))
    print(f"      wrote {video}, {out / 'rollout.json'}")
    agent = {}
    if args.train_steps:
        from jaxbroncho import train

        print(f"[3/3] agent: the staged encoder and PPO on {args.train_task}, "
              f"{args.train_steps} env steps, then {args.eval_trials} evaluation trials")
        video_agent = out / "agent" / f"{args.train_task.lower().replace(':', '_')}.gif"
        # The bc preset (imitation, then RL with the DAPG term) on 32 environments:
        # 64 would make 30k steps 14 updates; 16 demonstrations of the short
        # generation-3 path, not the preset's 64.
        argv_train = ["--config", "bc", "--task", args.train_task, "--case", args.case,
                      "--steps", str(args.train_steps), "--envs", "32", "--bc-warm-start", "16",
                      "--trials", str(args.eval_trials),
                      "--logdir", str(out / "agent"), "--out", str(video_agent)]
        agent = train.run(train.parse(argv_train))
        print(f"      wrote {video_agent}, {out / 'agent' / 'learning_curve.png'}, "
              f"{out / 'agent' / 'eval.json'}")
    print(json.dumps({"branches": report["branches"], "max_generation": report["max_generation"],
                      **summary,
                      **{f"agent_{k}": agent.get(k) for k in
                         ("eval_success_rate", "eval_success_rate_sampled", "wall_s")
                         if agent}}))


if __name__ == "__main__":
    main()
