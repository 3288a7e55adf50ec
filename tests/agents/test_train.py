"""The pipeline in the real env (tiny config): stages, checkpoints, exact resume, evaluation,
and the command's checks of bad input."""

import copy
import csv
import dataclasses
import json

import jax
import numpy as np
import pytest

from jaxbroncho import train
from jaxbroncho.agents import checkpoint as ckpt
from jaxbroncho.agents.evaluation import Evaluator
from jaxbroncho.agents.pipeline import make_agent
from jaxbroncho.env import EnvConfig


def test_pretraining_lowers_the_losses(pretrained, tiny_run):
    _, norm, losses = pretrained
    s1_before, s1 = losses["stage1_before"], losses["stage1"][-1]
    assert s1["image_mse"] < s1_before["image_mse"]
    assert sum(s1.values()) < sum(s1_before.values())
    s2_before, s2 = losses["stage2_before"], losses["stage2"][-1]
    assert sum(s2.values()) < sum(s2_before.values())
    assert np.all(np.asarray(norm.std) > 0)
    data = tiny_run.dataset()
    assert data.size == tiny_run.cfg.pretrain.samples
    assert data.frames.shape[1:] == (3, 16, 16, 3) and data.next_frame.shape[1:] == (16, 16, 3)
    # Collected while moving: consecutive frames and backbones differ somewhere.
    assert np.any(data.frames[:, 2] != data.next_frame)
    loaded = tiny_run.load_encoder()
    assert loaded is not None
    same = jax.tree.map(np.array_equal, loaded[0], pretrained[0])
    assert all(jax.tree.leaves(same))
    # A run whose heads read s alone (another input width) takes the same encoder.
    cfg = tiny_run.cfg
    assert cfg.ppo.head_proprio
    narrow = copy.copy(tiny_run)
    narrow.cfg = cfg.replace(ppo=dataclasses.replace(cfg.ppo, head_proprio=False))
    narrow.agent = make_agent(narrow.cfg)
    params, _ = narrow.load_encoder()
    assert params["params"]["actor"]["Dense_0"]["kernel"].shape[0] == cfg.encoder.state_size
    same = jax.tree.map(np.array_equal, params["params"]["encoder"],
                        pretrained[0]["params"]["encoder"])
    assert all(jax.tree.leaves(same))


def test_resumed_run_is_bit_identical(pretrained, tiny_run, tmp_path):
    params, norm, _ = pretrained
    straight = tiny_run.at(tmp_path / "straight").train(params, norm)
    assert int(straight.update) == tiny_run.cfg.ppo.updates == 4
    assert int(straight.env_steps) == 4 * 4 * 8
    part = tiny_run.at(tmp_path / "split")
    first = part.train(params, norm, max_updates=2)
    assert int(first.update) == 2
    resumed = tiny_run.at(tmp_path / "split").train(params, norm, resume=True)
    assert int(resumed.update) == 4
    leaves_a = jax.tree.leaves(straight.params)
    leaves_b = jax.tree.leaves(resumed.params)
    assert all(np.array_equal(a, b) for a, b in zip(leaves_a, leaves_b, strict=True))
    assert not all(np.array_equal(a, b) for a, b in
                   zip(jax.tree.leaves(params), leaves_a, strict=True)), "PPO changed nothing"
    assert np.array_equal(straight.key, resumed.key)
    # One compiled update for the fresh, the split and the resumed runs.
    assert tiny_run._compiled["update"]._cache_size() == 1
    # The checkpoint round trip: config and latest step.
    cfg, step = ckpt.saved_config(tmp_path / "split")
    assert cfg == tiny_run.cfg and step == 4
    # The policy alone (what evaluate loads): the resumed run's parameters.
    p, n, steps = tiny_run.at(tmp_path / "split").load_agent()
    assert all(np.array_equal(a, b) for a, b in
               zip(jax.tree.leaves(p), leaves_b, strict=True)) and steps == 4 * 4 * 8
    assert np.array_equal(n.mean, resumed.norm.mean)
    rows = (tmp_path / "split" / "metrics.csv").read_text().strip().splitlines()
    assert len(rows) == 1 + 4 and rows[0].startswith("update,env_steps")
    logged = list(csv.DictReader(rows))
    ended = [r for r in logged if float(r["train/episodes"]) > 0]
    assert ended, "no episode ended in 4 updates of 8 steps (episodes of at most 20 actions)"
    # The mean path branch reached is a branch index of the LUL:2 path (0..2).
    assert all(0.0 <= float(r["train/branch_reached"]) <= 2.0 for r in ended), ended
    assert (tmp_path / "split" / "learning_curve.png").stat().st_size > 0


def test_evaluation_reports_the_paper_metrics(pretrained, tiny_run, tmp_path):
    params, norm, _ = pretrained
    evaluate = Evaluator(tiny_run.env, tiny_run.agent)
    s1, m1, _ = evaluate(params, norm, 4, greedy=True, progress=False)
    s2, m2, trace = evaluate(params, norm, 4, greedy=True, progress=False, record=True)
    assert s1 == s2, "greedy evaluation is deterministic"
    # evaluate --track: trial 0's tip before each of its actions, and its task's path.
    from jaxbroncho.evaluate import save_track

    track = np.load(save_track(tiny_run.env, trace, m2, str(tmp_path / "track.npz")))
    n = int(m2["episode/actions"][0])
    assert track["tips"].shape == (n, 3)
    np.testing.assert_array_equal(track["tips"], np.stack([t[0] for t in trace[:n]]))
    t = tiny_run.env.tasks
    assert track["lines"].shape == (int(t.num[0]),) + t.lines.shape[2:]
    assert bool(track["success"]) == bool(m2["episode/success"][0] > 0)
    assert str(track["exit"]) in s2["exits"] and str(track["task"]) == tiny_run.cfg.task
    s3, m3, _ = evaluate(params, norm, 4, greedy=False, progress=False)
    assert s3["trials"] == 4 and sum(s3["exits"].values()) == 4
    # Greedy and sampled share one compiled step (each compile is minutes at
    # the small size).
    assert evaluate._step._cache_size() == 1
    assert s1["trials"] == 4 and 0.0 <= s1["success_rate"] <= 1.0
    assert {"mean_actions", "tl", "f_max", "f_mean", "exits"} <= set(s1)
    assert np.all(m1["episode/actions"] <= tiny_run.cfg.max_actions)
    assert sum(s1["exits"].values()) == 4 and "running" not in s1["exits"]
    # The action shares count every step taken, so they sum to one over the 12.
    share = s3["action_share"]
    assert len(share) == 12 and sum(share.values()) == pytest.approx(1.0, abs=1e-3)
    assert share["sheath_insert"] >= 0 and max(share.values()) < 1.0  # sampled: mixed
    # By hand: a log of actions 0, 0, 6 and padding.
    from jaxbroncho.agents.evaluation import action_share

    hand = action_share(np.array([[0, 0, -1], [6, -1, -1]]))
    assert hand["sheath_insert"] == pytest.approx(2 / 3, abs=1e-4)
    assert hand["endo_extend"] == pytest.approx(1 / 3, abs=1e-4)
    assert sum(v for k, v in hand.items() if k not in ("sheath_insert", "endo_extend")) == 0


@pytest.mark.parametrize("argv,match", [
    (["--task", "XX9"], "unknown task"),
    (["--case", "nowhere"], "case"),
    (["--envs", "0"], "num_envs"),
    (["--out", "video.avi"], ".gif or .mp4"),
])
def test_bad_arguments_stop_before_building(argv, match):
    with pytest.raises(SystemExit, match=match):
        train.main(argv)


def test_recorded_episodes_come_first_in_the_stage1_dataset(tiny_run, tmp_path):
    """``--recordings``: a recorded episode's steps are the dataset (it holds all
    ``samples`` here, so nothing is collected); the cached dataset is reused while
    the recording is the same and rebuilt when it changes; a file that is not a
    recording stops the command before anything is built."""
    import dataclasses

    from jaxbroncho.viewer.recording import Recording, env_meta

    cfg = tiny_run.cfg
    n, size, p = cfg.pretrain.samples, cfg.image_size, 3 * cfg.n_backbone
    rng = np.random.default_rng(0)

    def record(fill):
        rec = Recording(
            frames=np.full((n, 3, size, size, 3), fill, np.uint8),
            next_frame=np.full((n, size, size, 3), fill, np.uint8),
            proprio=rng.normal(size=(n, p)).astype(np.float32),
            actions=np.zeros(n, np.int32), backbone=np.zeros((n + 1, 4, 3), np.float32),
            reward=np.zeros(n, np.float32), reset_key=np.array([0, 1], np.uint32),
            meta={**env_meta(tiny_run.env), "task": cfg.task})
        return rec.save(tmp_path / "hand.npz")

    path = str(record(7))
    run = tiny_run.at(tmp_path / "run")
    run.cfg = cfg.replace(pretrain=dataclasses.replace(cfg.pretrain, recordings=(path,)))
    data = run.dataset()
    assert data.size == n and data.frames.min() == data.frames.max() == 7
    assert json.loads((tmp_path / "run" / "dataset.json").read_text())["recordings"][0]["path"] \
        == path
    assert run.dataset().frames.max() == 7  # reused
    record(9)
    assert run.dataset().frames.max() == 9  # the recording changed: rebuilt
    # Other collection settings: rebuilt too, and dataset.json says which.
    run.cfg = run.cfg.replace(pretrain=dataclasses.replace(run.cfg.pretrain, episode_steps=9))
    run.dataset()
    made = json.loads((tmp_path / "run" / "dataset.json").read_text())
    assert made["collect"]["episode_steps"] == 9
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"\x00" * 64)
    with pytest.raises(SystemExit, match="recording"):
        train.main(["--recordings", str(junk)])


def test_unknown_preset_is_refused():
    with pytest.raises(SystemExit):
        train.main(["--config", "huge"])


def test_resume_needs_a_checkpoint_of_the_same_config(tmp_path, pretrained, tiny_run):
    with pytest.raises(SystemExit, match="no checkpoints"):
        train.main(["--resume", "--logdir", str(tmp_path / "empty")])
    (tmp_path / "empty2" / "checkpoints").mkdir(parents=True)
    with pytest.raises(SystemExit, match="holds no checkpoint"):
        train.main(["--resume", "--logdir", str(tmp_path / "empty2")])
    params, norm, _ = pretrained
    run = tiny_run.at(tmp_path / "other")
    run.train(params, norm, max_updates=1)
    with pytest.raises(SystemExit, match="another config"):
        train.main(["--config", "tiny", "--task", "LUL:3", "--resume",
                    "--logdir", str(tmp_path / "other")])
    assert json.loads(json.dumps(ckpt.saved_config(tmp_path / "other")[0].to_dict()))


def test_restarts_from_policy_episodes(tiny_run):
    """``data.explorer_starts`` keeps every state the episodes passed through,
    restarted (counters fresh), and ``restart_spread`` with them as sources puts
    copies of them in the stored first-state slots. Random episodes here: the
    look-ahead explorer's compilation is the training run's to pay."""
    from jaxbroncho.agents.data import explorer_starts
    from jaxbroncho.env.wrappers import FIRST_PIPELINE_STATE, CachedAutoReset

    env = tiny_run.env
    # Four trials: the batched reset is the evaluation's and stage I's (the tiny
    # preset's eval_trials and collect_envs), loaded from the persistent cache.
    states, stats = explorer_starts(env, 4, jax.random.PRNGKey(0), progress=False,
                                    policy="random")
    n = stats["states"]
    assert stats["trials"] == 4 and n == states.done.shape[0]
    # Each episode adds its states until it ends (at most max_actions each).
    assert 4 <= n <= 4 * env.config.max_actions
    assert np.all(np.asarray(states.pipeline_state.steps) == 0)
    assert np.all(np.asarray(states.pipeline_state.restarted))
    nodes = np.asarray(states.pipeline_state.robot.nodes)
    assert len({a.tobytes() for a in nodes}) > 4  # the robot moved along the way
    wrapped = CachedAutoReset(env)
    # Jitted: the training run's reset of its 4 envs (the same program, from the
    # persistent cache); op by op, the reset's loops took 40 s to dispatch.
    batch = jax.jit(wrapped.reset)(jax.random.split(jax.random.PRNGKey(1), 4))
    # Jitted, as in the PPO update, with the host (numpy) states as constants.
    out = jax.jit(lambda b, k: wrapped.restart_spread(b, k, 4, states))(
        batch, jax.random.PRNGKey(2))
    first = np.asarray(out.info[FIRST_PIPELINE_STATE].robot.nodes)
    for row in first:
        assert any(np.array_equal(row, b) for b in nodes)
    bad = states.replace(info={"other": states.info["truncation"]})
    with pytest.raises(ValueError, match="info keys"):
        wrapped.restart_spread(batch, jax.random.PRNGKey(2), 4, bad)


def test_the_options_reach_the_config():
    cfg = train.build_config(train.parse(
        ["--envs", "8", "--lr", "1e-4", "--entropy", "0", "--bc-warm-start", "16",
         "--bc-epochs", "5", "--episode-actions", "100", "--restart-share", "0.25"]))
    p = cfg.ppo
    assert (p.num_envs, p.lr, p.c2, p.bc_trials, p.bc_epochs, p.episode_actions,
            p.restart_share) == (8, 1e-4, 0.0, 16, 5, 100, 0.25)
    with pytest.raises(ValueError, match="bc_trials"):
        train.build_config(train.parse(["--bc-warm-start", "-2"]))
    # The small preset learns from the reward: no imitation, the shaped reward, the
    # robot's and the mask's limits, start states along explorer episodes.
    small = train.build_config(train.parse([]))
    assert (small.preset, small.ppo.bc_trials, small.ppo.bc_weight, small.mask_undo,
            small.mask_revisit, small.w_stall, small.ppo.c2, small.w_off, small.w_aim,
            small.break_penalty, small.endo_lead, small.ppo.episode_actions,
            small.ppo.total_env_steps, small.ppo.restart_share, small.ppo.restart_source) == (
        "small", 0, 0.0, True, 16, 0.05, 0.001, 100.0, 1.0, -5.0, 0.03, 200, 600_000, 0.25,
        "explorer")
    assert small.robot_settings() == {"sheath_bend_max": 0.65}
    # ... with the endoscope's lead and the explorer's start states per task (UL5's
    # for any task it does not name), a flag still above them.
    def lead_and_starts(*argv):
        c = train.build_config(train.parse(list(argv)))
        return c.task, c.endo_lead, c.ppo.restart_share
    assert lead_and_starts("--task", "UR5") == ("UR5", 0.025, 0.25)
    assert lead_and_starts("--task", "LL5") == ("LL5", 0.0, 0.0)
    assert lead_and_starts("--task", "LUL:3") == ("LUL:3", 0.03, 0.25)
    assert lead_and_starts("--task", "LL5", "--endo-lead", "0.01", "--restart-share",
                           "0.5") == ("LL5", 0.01, 0.5)
    assert lead_and_starts("--task", "UR5", "--config", "rl") == ("UR5", 0.0, 0.0)
    # LL5's small preset is the rl preset (run I's recipe, 100% there).
    ll5 = train.build_config(train.parse(["--task", "LL5"]))
    assert ll5 == train.build_config(train.parse(["--task", "LL5", "--config", "rl"])).replace(
        preset="small")
    # The bc preset: the same sizes with the imitation recipe, and the way back to the
    # paper's form.
    bc = train.build_config(train.parse(["--config", "bc"]))
    assert (bc.preset, bc.ppo.bc_trials, bc.ppo.bc_weight, bc.mask_undo, bc.mask_revisit,
            bc.w_stall, bc.ppo.c2, bc.w_off, bc.ppo.restart_share, bc.image_size) == (
        "bc", 64, 1.0, True, 16, 0.05, 0.001, 0.0, 0.0, small.image_size)
    assert bc.robot_settings() == {} and not bc.env_settings()["prior"]
    plain = train.build_config(train.parse(
        ["--config", "bc", "--bc-warm-start", "0", "--no-mask-undo", "--mask-revisit", "0",
         "--w-stall", "0"]))
    assert (plain.ppo.bc_trials, plain.ppo.bc_weight, plain.mask_undo, plain.mask_revisit,
            plain.w_stall) == (0, 0.0, False, 0, 0.0)
    with pytest.raises(ValueError, match="mask_revisit"):
        train.build_config(train.parse(["--mask-revisit", "-1"]))
    # The reward's shaping terms, its exit and goal values, the prior and the sheath's
    # bend limit reach the env's and the robot's settings.
    shaped = train.build_config(train.parse(
        ["--w-off", "100", "--w-aim", "1", "--break-penalty", "-5", "--goal-reward", "30",
         "--prior", "--sheath-bend-max", "0.65"]))
    env = shaped.env_settings()
    assert (env["w_off"], env["w_aim"], env["break_penalty"], env["goal_reward"],
            env["prior"]) == (100.0, 1.0, -5.0, 30.0, True)
    assert shaped.robot_settings() == {"sheath_bend_max": 0.65}
    # The rl preset: the small preset without the explorer's start states.
    rl = train.build_config(train.parse(["--config", "rl"]))
    assert rl.replace(preset="small", endo_lead=0.03, ppo=dataclasses.replace(
        rl.ppo, restart_share=0.25, restart_source="explorer")) == small
    assert (rl.ppo.restart_share, rl.endo_lead) == (0.0, 0.0)
    with pytest.raises(ValueError, match="sheath_bend_max"):
        train.build_config(train.parse(["--sheath-bend-max", "-1"]))
    with pytest.raises(ValueError, match="break_penalty"):
        EnvConfig(**train.build_config(train.parse(["--break-penalty", "5"])).env_settings())
    with pytest.raises(ValueError, match="--bc-weight 0"):
        train.build_config(train.parse(["--config", "bc", "--fine-tune-encoder"]))
