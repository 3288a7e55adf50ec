"""``python -m jaxbroncho.train``: train the BronchoCopilot agent (stages I-III) and evaluate it.

  python -m jaxbroncho.train --task UL5                 # all stages, small preset
  python -m jaxbroncho.train --task LUL:3 --config small --steps 100000
  python -m jaxbroncho.train --task UL5 --stage 3 --logdir runs/ul5 --resume

Stages: 1 (collect the dataset, pretrain the visual model and the proprio
autoencoder), 2 (the fusion), 3 (PPO), eval (80 trials, greedy and sampled);
``encoder`` runs 1 and 2 (the encoder a transfer run copies: scripts/reproduce_table2.py),
``all`` runs them all in order, reusing what ``--logdir`` already holds. With
``--json`` the last line is one JSON object (``eval_success_rate``,
``eval_success_rate_sampled``, ``na``, ``tl``, ``f_max``, ``f_mean``,
``wall_s``, ``env_steps``, ``checkpoint``, ...). Everything is checked
before anything is built.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

from jaxbroncho.agents.config import FUSIONS, MODALITIES, PRESETS, RESTART_SOURCES, preset


def parse(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="small", choices=PRESETS,
                    help="preset (default small: learning from the reward, with start states "
                         "along scripted explorer episodes; rl: the same without them; bc: "
                         "the small sizes with an imitation warm start and DAPG)")
    ap.add_argument("--task", default="UL5", help="UL5, UR5, LL5, LOBE:GEN[:RULE] or random")
    ap.add_argument("--case", default="default", help="airway case")
    ap.add_argument("--stage", default="all", choices=("all", "encoder", "1", "2", "3", "eval"))
    ap.add_argument("--logdir", default=None, help="run folder (default runs/<task>-<config>)")
    ap.add_argument("--resume", action="store_true",
                    help="continue the PPO run checkpointed under --logdir exactly")
    ap.add_argument("--seed", type=int, default=None)
    ap.add_argument("--steps", type=int, default=None,
                    help="PPO budget in env steps (small: 600,000)")
    ap.add_argument("--envs", type=int, default=None, help="parallel PPO environments (small: 64)")
    ap.add_argument("--log-every", type=int, default=None,
                    help="PPO updates between logged scalars and checkpoints (small: 5)")
    ap.add_argument("--lr", type=float, default=None,
                    help="the actor's and critic's Adam learning rate (default 3e-4)")
    ap.add_argument("--entropy", type=float, default=None,
                    help="PPO's entropy bonus c2 (small: 0.001; the paper preset 0.01)")
    ap.add_argument("--fusion", choices=FUSIONS, default=None)
    ap.add_argument("--modality", choices=MODALITIES, default=None,
                    help="both, vision (w/o P) or proprio (w/o V)")
    tune = ap.add_mutually_exclusive_group()
    tune.add_argument("--freeze-encoder", action="store_true",
                      help="train the actor and critic only (the transfer mode; the small "
                           "preset's default)")
    tune.add_argument("--fine-tune-encoder", action="store_true",
                      help="let the RL gradients fine-tune the encoder (the paper's stage "
                           "III; the paper preset's default)")
    ap.add_argument("--no-action-mask", action="store_true",
                    help="let the policy take actions spent at a limit (clipped no-ops), "
                         "as the paper's agent may")
    ap.add_argument("--no-head-proprio", action="store_true",
                    help="the actor and critic read the encoder's state alone, as the "
                         "paper's (default: also the backbone and the actuation)")
    ap.add_argument("--restart-share", type=float, default=None,
                    help="share of the envs whose next episode starts from a copy of a "
                         "running one, spread over the path branches (a curriculum; small: "
                         "0.25; 0 = off)")
    ap.add_argument("--restart-source", choices=RESTART_SOURCES, default=None,
                    help="what restarts copy: the running episodes or the states along "
                         "scripted explorer episodes (a reverse curriculum: their states, "
                         "none of their actions; they use the reference path; small: explorer)")
    ap.add_argument("--episode-actions", type=int, default=None,
                    help="truncate training episodes after this many actions (small: 200; "
                         "otherwise --max-actions; evaluation keeps --max-actions)")
    ap.add_argument("--bc-warm-start", type=int, default=None, metavar="N",
                    help="before PPO, clone the actions of the successful ones of N scripted "
                         "explorer episodes into the actor (not the paper's; the bc preset: "
                         "64; 0 = off, the paper's)")
    ap.add_argument("--bc-epochs", type=int, default=None,
                    help="passes of the warm start over the demonstrations (default 200)")
    ap.add_argument("--bc-weight", type=float, default=None,
                    help="keep imitating during PPO: the demonstrations' cross-entropy, at "
                         "this weight times 0.99 per update, joins the PPO loss (DAPG; "
                         "needs --bc-warm-start and a frozen encoder; bc: 1.0, 0 with "
                         "--bc-warm-start 0; 0 = off)")
    ap.add_argument("--w-progress", type=float, default=None,
                    help="weight of the path-progress reward, 1/m (default 100; 0 with "
                         "--w-distance 1 is the paper's reward)")
    ap.add_argument("--w-stall", type=float, default=None,
                    help="cost of a step whose actuators stalled on the wall (small, rl, bc: "
                         "0.05, otherwise 0.3; 0 is the paper's reward)")
    ap.add_argument("--mask-undo", action=argparse.BooleanOptionalAction, default=None,
                    help="the action mask also leaves out the inverse of the last action "
                         "that moved the robot, so a greedy policy cannot loop on an action "
                         "and its inverse (not the paper's; on in the small preset)")
    ap.add_argument("--mask-revisit", type=int, default=None, metavar="H",
                    help="the action mask also leaves out the actions that would return the "
                         "robot to one of its last H actuations, so a greedy policy cannot "
                         "loop in a cycle of up to H + 1 moves (not the paper's; small: 16, "
                         "otherwise 0 = off)")
    ap.add_argument("--w-off", type=float, default=None,
                    help="weight of the approach to the path, 1/m: the tip's distance from "
                         "the path before a step less after it, so leaving the path into a "
                         "wrong branch costs at once (small, rl: 100; otherwise 0)")
    ap.add_argument("--w-aim", type=float, default=None,
                    help="weight of the tip's turn towards the path ahead, 1/rad: its "
                         "angle to the path point a few radii ahead before a step less "
                         "after it (small, rl: 1; otherwise 0)")
    ap.add_argument("--sheath-bend-max", type=float, default=None, metavar="RAD",
                    help="the robot's limit on the sheath's total bend, rad (small, rl: 0.65, "
                         "where the look-ahead explorer keeps it; otherwise the robot's 1.57)")
    ap.add_argument("--endo-lead", type=float, default=None, metavar="M",
                    help="before generation 3 the endoscope may lead the sheath by at most "
                         "this, m: the action mask leaves out extending it further (a soft "
                         "convenience prior; small: 0.03; otherwise 0 = off)")
    ap.add_argument("--break-penalty", type=float, default=None,
                    help="r_b, the reward of an exit: force, angle or off the path "
                         "(small, rl: -5; otherwise -20)")
    ap.add_argument("--goal-reward", type=float, default=None,
                    help="r_g, the reward of reaching the target (default 10)")
    ap.add_argument("--prior", action=argparse.BooleanOptionalAction, default=None,
                    help="the convenience prior of the paper's baselines: sheath actions "
                         "before generation 3, endoscope actions after (not the paper's "
                         "agent; default off)")
    ap.add_argument("--w-distance", type=float, default=None,
                    help="weight of the paper's r_d = -|tip - g_k|, 1/m (default 0)")
    ap.add_argument("--recordings", nargs="+", default=None, metavar="NPZ",
                    help="recorded episodes (python -m jaxbroncho.viewer) that come first "
                         "in the stage I dataset")
    ap.add_argument("--max-actions", type=int, default=None, help="episode limit")
    ap.add_argument("--trials", type=int, default=None, help="evaluation trials (default 80)")
    ap.add_argument("--max-updates", type=int, default=None,
                    help="stop after this many PPO updates in this process (resume later)")
    ap.add_argument("--out", default=None, help="video of evaluation trial 0 (.gif or .mp4)")
    ap.add_argument("--json", action="store_true", help="one JSON object on the last line")
    dist = ap.add_argument_group(
        "several hosts", "stage III splits its env batch over every device JAX sees; these "
        "join a multi-host run first (jax.distributed.initialize; README)")
    dist.add_argument("--distributed", action="store_true",
                      help="join, with what JAX reads from the cluster (SLURM, Open MPI)")
    dist.add_argument("--coordinator", default=None, metavar="HOST:PORT",
                      help="process 0's address (implies --distributed)")
    dist.add_argument("--num-processes", type=int, default=None)
    dist.add_argument("--process-id", type=int, default=None)
    ap.add_argument("--no-progress", action="store_true",
                    help="no progress bars (they go to stderr, the JSON to stdout)")
    return ap.parse_args(argv)


def build_config(args):
    """The ``TrainConfig`` the arguments describe; ``ValueError`` naming what is wrong."""
    from jaxbroncho.env import EnvConfig

    # The task given to the preset: the small preset's settings differ per task.
    cfg = preset(args.config, task=args.task)
    enc, ppo, top = {}, {}, {"task": args.task, "case": args.case}
    # Options copied as they are, where given: (field, argument) per config part.
    given = (
        (enc, (("fusion", "fusion"), ("modality", "modality"))),
        (ppo, (("total_env_steps", "steps"), ("num_envs", "envs"), ("lr", "lr"),
               ("c2", "entropy"), ("restart_share", "restart_share"),
               ("restart_source", "restart_source"), ("episode_actions", "episode_actions"),
               ("bc_trials", "bc_warm_start"), ("bc_epochs", "bc_epochs"),
               ("bc_weight", "bc_weight"))),
        (top, tuple((name, name) for name in (
            "seed", "log_every", "max_actions", "w_progress", "w_stall", "w_distance",
            "mask_undo", "mask_revisit", "w_off", "w_aim", "sheath_bend_max", "endo_lead",
            "break_penalty", "goal_reward", "prior")) + (("eval_trials", "trials"),)),
    )
    for part, pairs in given:
        part.update({field: getattr(args, arg) for field, arg in pairs
                     if getattr(args, arg) is not None})
    if args.freeze_encoder:
        ppo["freeze_encoder"] = True
    if args.fine_tune_encoder:
        ppo["freeze_encoder"] = False
    if args.no_action_mask:
        ppo["mask_actions"] = False
    if args.no_head_proprio:
        ppo["head_proprio"] = False
    if args.bc_weight is None and args.bc_warm_start == 0:
        ppo["bc_weight"] = 0.0  # no demonstrations, so no DAPG term (the preset's 1.0)
    pre = {}
    if args.recordings:
        from jaxbroncho.viewer.recording import Recording

        for path in args.recordings:
            Recording.load(path)  # a clear error for a file that is not one
        pre["recordings"] = tuple(args.recordings)
    cfg = cfg.replace(encoder=dataclasses.replace(cfg.encoder, **enc),
                      pretrain=dataclasses.replace(cfg.pretrain, **pre),
                      ppo=dataclasses.replace(cfg.ppo, **ppo), **top)
    # The env's own checks (unknown case or task) before anything is built.
    EnvConfig(**cfg.env_settings())
    return cfg


def main(argv=None) -> None:
    args = parse(argv)
    out = run(args)
    print(json.dumps(out) if args.json else json.dumps(out, indent=1))


def run(args) -> dict:
    """The stages ``args`` ask for; returns the summary dict (``main`` prints it)."""
    t0 = time.perf_counter()
    try:
        cfg = build_config(args)
    except ValueError as err:
        raise SystemExit(f"train: {err}") from None
    if args.max_updates is not None and args.max_updates < 1:
        raise SystemExit(f"train: --max-updates {args.max_updates}: use at least 1")
    if args.out and not args.out.lower().endswith((".gif", ".mp4")):
        raise SystemExit(f"train: --out {args.out!r}: use a .gif or .mp4 file")
    import jax

    from jaxbroncho.agents import sharding

    if args.distributed or args.coordinator or args.num_processes or args.process_id is not None:
        sharding.initialize(args.coordinator, args.num_processes, args.process_id)
    c = cfg.ppo
    try:  # the env batch must split over the devices (several only where JAX sees them)
        sharding.check_batch(c.num_envs, c.minibatch_size, len(jax.devices()))
    except ValueError as err:
        raise SystemExit(f"train: {err}") from None
    logdir = Path(args.logdir or f"runs/{cfg.task.lower().replace(':', '_')}-{cfg.preset}")
    if args.resume:
        from jaxbroncho.agents.checkpoint import saved_config

        try:
            saved, step = saved_config(logdir)
        except ValueError as err:
            raise SystemExit(f"train: --resume: {err}") from None
        if saved != cfg:
            diff = {k: (v, cfg.to_dict()[k]) for k, v in saved.to_dict().items()
                    if cfg.to_dict()[k] != v}
            raise SystemExit(f"train: --resume: {logdir} holds a run of another config "
                             f"(saved vs asked: {diff})")

    from jaxbroncho.agents.evaluation import Evaluator
    from jaxbroncho.agents.pipeline import Run, use_compilation_cache

    use_compilation_cache()
    progress = not args.no_progress
    job = Run(cfg, logdir, progress=progress)
    out: dict = {"task": cfg.task, "case": cfg.case, "config": cfg.preset,
                 "fusion": cfg.encoder.fusion, "modality": cfg.encoder.modality}
    stage = args.stage
    loaded = job.load_encoder() if stage in ("3", "eval") or args.resume else None
    if stage in ("all", "encoder", "1", "2") and not (args.resume and loaded):
        params, norm, losses = job.pretrain(("1", "2") if stage in ("all", "encoder")
                                            else (stage,))
        out["stage_losses"] = {k: v[-1] if isinstance(v, list) and v else v
                               for k, v in losses.items()}
    elif loaded is None:
        raise SystemExit(f"train: --stage {stage} needs the stage I/II encoder in "
                         f"{logdir / 'encoder'}: run stages 1 and 2 first")
    else:
        params, norm = loaded
    env_steps = 0
    if stage in ("all", "3"):
        ts = job.train(params, norm, resume=args.resume, max_updates=args.max_updates)
        params, env_steps = ts.params, int(ts.env_steps)
        if job.start_stats:
            out["explorer_starts"] = job.start_stats
        if job.bc_stats:
            out["bc_warm_start"] = job.bc_stats
        if int(ts.update) < cfg.ppo.updates:
            out.update(stopped_at_update=int(ts.update), updates=cfg.ppo.updates)
        del ts  # the training envs' states, and below the compiled update, before
        job.release()  # the evaluation builds its own (the 12 GB budget)
    elif stage == "eval":
        try:
            params, norm, env_steps = job.load_agent()
        except ValueError as err:
            raise SystemExit(f"train: --stage eval: {err}") from None
    out["env_steps"] = env_steps
    out["checkpoint"] = str((logdir / "checkpoints").absolute())
    if stage in ("all", "3", "eval") and "stopped_at_update" not in out:
        evaluate = Evaluator(job.env, job.agent)  # one compiled step for both policies
        greedy, _, trace = evaluate(params, norm, cfg.eval_trials, True, cfg.seed + 1000,
                                    record=bool(args.out), progress=progress)
        sampled, _, _ = evaluate(params, norm, cfg.eval_trials, False, cfg.seed + 1000,
                                 progress=progress)
        out.update(eval_success_rate=greedy["success_rate"],
                   eval_success_rate_sampled=sampled["success_rate"],
                   na=greedy["mean_actions"], tl=greedy["tl"], f_max=greedy["f_max"],
                   f_mean=greedy["f_mean"], generation_reached=greedy["generation_reached"],
                   exits=greedy["exits"], trials=greedy["trials"],
                   action_share=greedy["action_share"], eval_sampled=sampled)
        if args.out:
            from jaxbroncho.env.video import write_video

            write_video(job.env, trace, args.out)
            out["video"] = args.out
        (logdir / "eval.json").write_text(json.dumps(out, indent=1))
    out["wall_s"] = round(time.perf_counter() - t0, 1)
    return out


if __name__ == "__main__":
    main()
