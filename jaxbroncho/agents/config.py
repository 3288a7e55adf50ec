"""Typed configuration of the BronchoCopilot agent and its three training stages.

Frozen dataclasses validated once at construction (``ValueError`` naming the
field). Presets: ``small`` (the 2-core CPU default, learning from the reward
with start states along scripted explorer episodes), ``rl`` (the same without
them), ``bc`` (the small sizes with an imitation warm start and DAPG),
``paper`` (the paper's sizes: ResNet34-sized encoder, 5 x 256 actor and
critic, ~30,000 images) and ``tiny`` (tests). Knows nothing of the
environment's internals: the env part is only the settings ``train`` passes to
``EnvConfig``.
"""

from __future__ import annotations

import dataclasses

from jaxbroncho.checks import check_number

FUSIONS = ("cross_attention", "concat", "sum")
MODALITIES = ("both", "vision", "proprio")  # "vision": w/o P; "proprio": w/o V
PRESETS = ("small", "rl", "bc", "paper", "tiny")
RESTART_SOURCES = ("running", "explorer")


@dataclasses.dataclass(frozen=True)
class EncoderConfig:
    """The state-representation model (paper Fig. 3, stages I and II).

    channels: output channels of the CNN's stages; each stage halves the
      resolution with a strided ResNet basic block [-].
    blocks: ResNet basic blocks per stage (the first one strided); the
      ``paper`` preset's (3, 4, 6, 3) over four stages is ResNet34's layout.
    embed: d, the width of r_image, r_proprio and the fused state [-].
    proprio_hidden: hidden widths of the proprioceptive autoencoder's MLP.
    heads: attention heads of the cross-attention fusion (embed % heads == 0).
    fusion: 'cross_attention' (Eq. 8, default), 'concat' (2 d) or 'sum'.
    modality: 'both'; 'vision' (the w/o P ablation) or 'proprio' (w/o V).
    """

    channels: tuple[int, ...] = (16, 32, 32)
    blocks: tuple[int, ...] = (1, 1, 1)
    embed: int = 64
    proprio_hidden: tuple[int, ...] = (128,)
    heads: int = 4
    fusion: str = "cross_attention"
    modality: str = "both"

    def __post_init__(self):
        c = "EncoderConfig"
        if not self.channels or len(self.channels) != len(self.blocks):
            raise ValueError(f"{c}.channels and .blocks must be non-empty and of one length, "
                             f"got {self.channels!r} and {self.blocks!r}")
        for v in (*self.channels, *self.proprio_hidden):
            check_number(c, "channels/proprio_hidden", v, 1, 4096, integer=True)
        for v in self.blocks:
            check_number(c, "blocks", v, 1, 64, integer=True)
        check_number(c, "embed", self.embed, 2, 4096, integer=True)
        check_number(c, "heads", self.heads, 1, 64, integer=True)
        if self.embed % self.heads:
            raise ValueError(f"{c}.embed = {self.embed} is not divisible by heads = {self.heads}")
        if self.fusion not in FUSIONS:
            raise ValueError(f"{c}.fusion {self.fusion!r} unknown; use one of {FUSIONS}")
        if self.modality not in MODALITIES:
            raise ValueError(f"{c}.modality {self.modality!r} unknown; use one of {MODALITIES}")

    @property
    def state_size(self) -> int:
        """Width of the state vector the actor and critic read."""
        both = self.modality == "both"
        return 2 * self.embed if both and self.fusion == "concat" else self.embed


@dataclasses.dataclass(frozen=True)
class PretrainConfig:
    """Stage I data and the stage I and II reconstruction training.

    samples: frame triples in the stage I dataset (the paper: ~30,000).
    collect_envs: environments stepped side by side while collecting.
    episode_steps: steps per collected episode before all are reset [actions].
      ``samples / collect_envs`` must leave room for whole episodes: the noisy
      explorer needs 150-300 actions to a 5th-generation target, and a
      dataset cut at 64 steps an episode (64 envs, 4,096 samples, before
      2026-12-25) held only the first 11-14 cm of the path, so the policy met
      the deep airways' views and backbones only in stage III.
    noise: probability of a random action in the collecting explorer [-].
    epochs_stage1, epochs_stage2: passes over the dataset (the paper: 50).
    batch: minibatch size; lr: Adam learning rate.
    recordings: recorded episodes (``python -m jaxbroncho.viewer`` or
      ``viewer.record``; ``.npz``) whose steps come first in the dataset, all of
      them up to ``samples``; the explorer collects the rest (the paper's
      stage I data were driven by hand).
    """

    samples: int = 4096
    collect_envs: int = 8
    episode_steps: int = 400
    noise: float = 0.35
    epochs_stage1: int = 8
    epochs_stage2: int = 4
    batch: int = 64
    lr: float = 1e-3
    recordings: tuple[str, ...] = ()

    def __post_init__(self):
        c = "PretrainConfig"
        if not isinstance(self.recordings, tuple) or not all(
                isinstance(r, str) and r.endswith(".npz") for r in self.recordings):
            raise ValueError(f"{c}.recordings must be a tuple of .npz paths, "
                             f"got {self.recordings!r}")
        check_number(c, "samples", self.samples, 16, 10_000_000, integer=True)
        check_number(c, "collect_envs", self.collect_envs, 1, 65_536, integer=True)
        check_number(c, "episode_steps", self.episode_steps, 2, 100_000, integer=True)
        check_number(c, "noise", self.noise, 0.0, 1.0)
        check_number(c, "epochs_stage1", self.epochs_stage1, 0, 10_000, integer=True)
        check_number(c, "epochs_stage2", self.epochs_stage2, 0, 10_000, integer=True)
        check_number(c, "batch", self.batch, 1, self.samples, integer=True)
        check_number(c, "lr", self.lr, 1e-8, 1.0)


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    """Stage III: PPO (clipped objective, value loss c1, entropy bonus c2, GAE).

    num_envs: environments in the vmapped rollout.
    rollout_steps: T, steps per env per update (the batch is num_envs x T).
    total_env_steps: training budget [env steps, all envs together].
    epochs, minibatches: SGD passes over a rollout and its split.
    gamma, gae_lambda: discount and GAE's lambda.
    clip: epsilon of the clipped ratio; c1, c2: value and entropy weights.
    lr: actor-critic Adam learning rate; encoder_lr: the stage I/II
      encoder's, fine-tuned by the RL gradients (the paper's stage III).
    freeze_encoder: train the actor and critic only (the paper's transfer mode).
    max_grad_norm: global gradient-norm clip.
    hidden, layers: actor and critic MLPs (the paper: 5 x 256, Tanh, Kaiming).
    mask_actions: the policy leaves out the actions the observation marks as
      spent at a limit (probability 0; ``env`` obs ``action_mask``), a
      deviation from the paper, which does not say. Without it the LL5 policy
      spent 98% of its greedy steps on two saturated actions, clipped no-ops
      (docs/agents.md).
    head_proprio: the actor and critic read, beside the encoder's state s, the
      normalised backbone (3 n) and the actuation scaled onto its limits (6;
      env obs ``actuation``), a deviation from the paper, whose heads read s
      alone. Never for the w/o P ablation (``modality='vision'``), which sees
      no proprioception. The frozen encoder's 64-d state reconstructs the
      backbone to an RMS of about 0.08 of its spread (stage II), millimetres
      where a fifth-generation branch is 2-4 mm wide.
    restart_share: the share of the environments whose next episode, after
      each refresh, starts from a restarted copy of a running episode's state
      instead of a reset, the sources spread evenly over the path branches the
      running episodes are in (``CachedAutoReset.restart_spread``; a
      curriculum, a deviation from the paper; 0 = off). No running episode is
      cut. Evaluation always starts from resets, and the training success rate
      counts episodes from resets only. (The first form, at 0.125 on UL5,
      cut random episodes and restarted them from the deepest: the restarted
      episodes then reached the target 85-99% of the time, those from resets
      generation 1, docs/log/agents.md.)
    restart_source: what restarts copy: 'running' (the running episodes) or
      'explorer' (the states along ``explorer_trials`` episodes of the scripted
      look-ahead explorer, drawn once before stage III: a reverse curriculum
      that starts episodes along a path the explorer found, as Backplay does
      from a demonstration; the agent still learns from the reward alone, but
      its start states use the reference path's privileged information, so
      its results are reported apart).
    explorer_trials: explorer episodes for ``restart_source='explorer'``.
    episode_actions: training episodes are truncated (bootstrapped from V, not
      terminated) after this many actions; 0 = the env's ``max_actions`` (500).
      Shorter episodes end more often, so more of them start from restarts;
      evaluation keeps ``max_actions``.
    bc_trials: a behaviour-cloning warm start, not the paper's (0 = off, the
      default: the agent learns from the reward alone): before PPO, the
      actor is fitted to the actions of the successful ones of this many
      look-ahead explorer episodes, and the critic to their discounted returns
      (``agents.bc``; the encoder is not trained by it). Reported apart.
    bc_epochs, bc_lr: its passes over the demonstrations and Adam learning rate.
    bc_weight, bc_decay: keep imitating during PPO (as DAPG does, Rajeswaran et
      al. 2018): every SGD step adds ``bc_weight * bc_decay ** update`` times
      the cross-entropy of the policy on a minibatch of the warm start's
      demonstrations to the PPO loss, so the first updates, driven by a
      critic that does not know the policy yet, cannot unlearn what was
      cloned (0 = off; needs ``bc_trials`` and a frozen encoder).
    """

    num_envs: int = 256
    rollout_steps: int = 32
    total_env_steps: int = 1_000_000
    epochs: int = 4
    minibatches: int = 4
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip: float = 0.2
    c1: float = 0.5
    c2: float = 0.01
    lr: float = 3e-4
    encoder_lr: float = 1e-4
    freeze_encoder: bool = False
    max_grad_norm: float = 0.5
    hidden: int = 256
    layers: int = 5
    mask_actions: bool = True
    head_proprio: bool = True
    restart_share: float = 0.0
    restart_source: str = "running"
    explorer_trials: int = 8
    episode_actions: int = 0
    bc_trials: int = 0
    bc_epochs: int = 200
    bc_lr: float = 1e-3
    bc_weight: float = 0.0
    bc_decay: float = 0.99

    def __post_init__(self):
        c = "PPOConfig"
        check_number(c, "num_envs", self.num_envs, 1, 1_000_000, integer=True)
        check_number(c, "rollout_steps", self.rollout_steps, 1, 100_000, integer=True)
        check_number(c, "total_env_steps", self.total_env_steps, 1, 10**12, integer=True)
        check_number(c, "epochs", self.epochs, 1, 1000, integer=True)
        check_number(c, "minibatches", self.minibatches, 1, 100_000, integer=True)
        if (self.num_envs * self.rollout_steps) % self.minibatches:
            raise ValueError(f"{c}: num_envs x rollout_steps = "
                             f"{self.num_envs * self.rollout_steps} is not divisible by "
                             f"minibatches = {self.minibatches}")
        check_number(c, "gamma", self.gamma, 0.0, 1.0)
        check_number(c, "gae_lambda", self.gae_lambda, 0.0, 1.0)
        check_number(c, "clip", self.clip, 1e-4, 1.0)
        check_number(c, "c1", self.c1, 0.0, 100.0)
        check_number(c, "c2", self.c2, 0.0, 100.0)
        check_number(c, "lr", self.lr, 1e-8, 1.0)
        check_number(c, "encoder_lr", self.encoder_lr, 0.0, 1.0)
        for name in ("freeze_encoder", "mask_actions", "head_proprio"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{c}.{name} must be a bool, got {getattr(self, name)!r}")
        check_number(c, "max_grad_norm", self.max_grad_norm, 1e-6, 1e6)
        check_number(c, "restart_share", self.restart_share, 0.0, 1.0)
        if self.restart_source not in RESTART_SOURCES:
            raise ValueError(f"{c}.restart_source {self.restart_source!r} unknown; use one of "
                             f"{RESTART_SOURCES}")
        check_number(c, "explorer_trials", self.explorer_trials, 1, 4096, integer=True)
        check_number(c, "episode_actions", self.episode_actions, 0, 100_000, integer=True)
        check_number(c, "bc_trials", self.bc_trials, 0, 4096, integer=True)
        check_number(c, "bc_epochs", self.bc_epochs, 1, 10_000, integer=True)
        check_number(c, "bc_lr", self.bc_lr, 1e-8, 1.0)
        check_number(c, "bc_weight", self.bc_weight, 0.0, 1e3)
        check_number(c, "bc_decay", self.bc_decay, 0.0, 1.0)
        if self.bc_weight and not self.bc_trials:
            raise ValueError(f"{c}.bc_weight needs bc_trials > 0 (the demonstrations)")
        if self.bc_weight and not self.encoder_frozen:
            raise ValueError(f"{c}.bc_weight needs a frozen encoder (the demonstrations' "
                             "states are computed once); set it to 0 (--bc-weight 0) to "
                             "fine-tune the encoder")
        if self.restart_source == "explorer" and not self.restart_share:
            raise ValueError(f"{c}.restart_source 'explorer' needs restart_share > 0 "
                             "(the share of episodes that start from the explorer's states)")
        check_number(c, "hidden", self.hidden, 1, 65_536, integer=True)
        check_number(c, "layers", self.layers, 1, 64, integer=True)

    @property
    def encoder_frozen(self) -> bool:
        """No RL gradient reaches the encoder (``freeze_encoder`` or ``encoder_lr == 0``)."""
        return self.freeze_encoder or self.encoder_lr == 0

    @property
    def minibatch_size(self) -> int:
        """Transitions in one SGD minibatch: num_envs x rollout_steps / minibatches."""
        return self.num_envs * self.rollout_steps // self.minibatches

    @property
    def updates(self) -> int:
        """PPO updates the budget buys (at least one)."""
        return max(1, self.total_env_steps // (self.num_envs * self.rollout_steps))


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """A whole training run: environment settings, the three stages, evaluation.

    case, task: the airway case and the task (``EnvConfig``).
    image_size: camera resolution [px]; n_backbone: backbone points B_1..B_n.
    max_actions: episode limit [actions] (the paper: 500 in evaluation).
    eval_trials: evaluation episodes (the paper: 80).
    w_distance, w_angle, w_progress: the reward's weights (``EnvConfig``;
      the paper gives none). Training defaults to the progress term
      (w_progress = 100 / m: +1 per centimetre gained along the path) and no
      r_d. The paper's r_d = -||tip - g_k|| is a penalty every step whose
      goal g_k jumps to the next branch's far end when the tip enters it, so
      entering a branch costs reward and waiting above a carina is what PPO
      learned (0% on UL5 after 235k steps, docs/agents.md); at the env's
      10 / m it also makes an early exit (-20 once) cheaper than staying.
      ``w_progress=0, w_distance=1`` is the paper's form. w_stall (0.3: one
      insertion step's progress) charges a step whose actuators stalled on the
      wall: they stall at 2 N, under the 3 N force exit, so the paper's force
      threshold never ends a push, and the greedy LL5 policy pushed into a
      wall until the action limit (docs/agents.md); 0 is the paper's form.
    w_off: the env's ``w_off`` (r_o, the approach to the path, 1/m; a
      potential difference beside r_p; 0 = off, the paper's reward).
    w_aim: the env's ``w_aim`` (r_m, the tip's turn towards the path ahead,
      1/rad; a potential difference; 0 = off, the paper's reward).
    endo_lead: the env's ``endo_lead`` (the most the endoscope may lead the
      sheath before generation 3, m; 0 = off, the paper's agent).
    sheath_bend_max: the robot's limit on the sheath's total bend [rad]
      (``RobotConfig.sheath_bend_max``; 0 = the robot's default, 1.57). A
      bend past it is a clipped no-op, which the action mask leaves out. The
      look-ahead explorer caps its own at 0.65: a sheath bent 0.8 rad at the
      hand-over sends the endoscope into the wall two junctions on in UL5.
    break_penalty, goal_reward: r_b on an exit (force, angle, off the path)
      and r_g on success (``EnvConfig``: -20 and +10; the paper gives none).
    mask_undo: the env's ``mask_undo`` (the action mask leaves out the
      inverse of the last moving action; not the paper's).
    mask_revisit: the env's ``mask_revisit`` (H: the action mask leaves out
      the actions that would return to one of the last H actuations; 0 = off,
      not the paper's).
    prior: the env's ``prior``: the convenience prior of the paper's
      baselines (sheath actions before generation 3, endoscope actions
      after; an action of the other tube is mapped to the same action of
      the allowed one). Off by default: the paper's agent drives both tubes.
    seed: the run's seed (data, parameters, environments, evaluation).
    log_every: updates between logged scalars and checkpoints.
    """

    preset: str = "small"
    case: str = "default"
    task: str = "UL5"
    image_size: int = 32
    n_backbone: int = 16
    max_actions: int = 500
    eval_trials: int = 80
    w_distance: float = 0.0
    w_angle: float = 0.1
    w_progress: float = 100.0
    w_stall: float = 0.3
    w_off: float = 0.0
    w_aim: float = 0.0
    sheath_bend_max: float = 0.0
    endo_lead: float = 0.0
    break_penalty: float = -20.0
    goal_reward: float = 10.0
    mask_undo: bool = False
    mask_revisit: int = 0
    prior: bool = False
    seed: int = 0
    log_every: int = 5
    encoder: EncoderConfig = EncoderConfig()
    pretrain: PretrainConfig = PretrainConfig()
    ppo: PPOConfig = PPOConfig()

    def __post_init__(self):
        c = "TrainConfig"
        if self.preset not in PRESETS:
            raise ValueError(f"{c}.preset {self.preset!r} unknown; use one of {PRESETS}")
        check_number(c, "image_size", self.image_size, 8, 1024, integer=True)
        scale = 2 ** len(self.encoder.channels)
        if self.image_size % scale:
            raise ValueError(f"{c}.image_size = {self.image_size} must be divisible by "
                             f"2^{len(self.encoder.channels)} = {scale} (one halving per "
                             "CNN stage)")
        check_number(c, "n_backbone", self.n_backbone, 3, 256, integer=True)
        check_number(c, "max_actions", self.max_actions, 1, 100_000, integer=True)
        check_number(c, "eval_trials", self.eval_trials, 1, 100_000, integer=True)
        check_number(c, "seed", self.seed, 0, 2**31 - 1, integer=True)
        check_number(c, "log_every", self.log_every, 1, 10**9, integer=True)
        check_number(c, "sheath_bend_max", self.sheath_bend_max, 0.0, 3.0)

    def replace(self, **changes) -> TrainConfig:
        return dataclasses.replace(self, **changes)

    def env_settings(self) -> dict:
        """The ``EnvConfig`` fields this run sets (``EnvConfig(**settings)``)."""
        return dict(case=self.case, task=self.task, image_size=self.image_size,
                    n_backbone=self.n_backbone, max_actions=self.max_actions,
                    w_distance=self.w_distance, w_angle=self.w_angle,
                    w_progress=self.w_progress, w_stall=self.w_stall, w_off=self.w_off,
                    w_aim=self.w_aim, break_penalty=self.break_penalty,
                    goal_reward=self.goal_reward,
                    mask_undo=self.mask_undo, mask_revisit=self.mask_revisit,
                    prior=self.prior, endo_lead=self.endo_lead)

    def robot_settings(self) -> dict:
        """The ``physics.RobotConfig`` fields this run sets."""
        return {"sheath_bend_max": self.sheath_bend_max} if self.sheath_bend_max else {}

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


# The small preset's settings per task of the paper, where they differ from its
# UL5 settings (endoscope lead 30 mm, a quarter of the episodes started along
# explorer episodes), each the best measured on the default airway
# (docs/log/agents.md, 2026-12-24): UR5 98.75% greedy at a 25 mm lead (0% at
# 30 mm: its sheath stops short of the turn); LL5 100% without the lead and
# without the explorer's start states (the rl preset; 72.5% with UL5's).
# Top-level fields, and PPO fields under "ppo".
SMALL_TASK_SETTINGS = {
    "UR5": {"endo_lead": 0.025},
    "LL5": {"endo_lead": 0.0, "ppo": {"restart_share": 0.0, "restart_source": "running"}},
}


def small_for_task(cfg: TrainConfig, task: str) -> TrainConfig:
    """``cfg`` (the small preset) with ``SMALL_TASK_SETTINGS[task]`` applied; other
    tasks keep UL5's settings."""
    s = dict(SMALL_TASK_SETTINGS.get(task, {}))
    ppo = s.pop("ppo", {})
    return dataclasses.replace(cfg, ppo=dataclasses.replace(cfg.ppo, **ppo), **s)


def preset(name: str, **changes) -> TrainConfig:
    """The named preset with ``changes`` applied (``ValueError`` for an unknown name)."""
    if name in ("small", "rl"):
        # Learning from the reward alone (no action imitated), sized for two
        # cores: the encoder frozen in stage III (fine-tuning it through the CNN
        # made an update 2.5x slower, docs/agents.md); the progress reward shaped
        # by the tip's approach to the path (w_off) and its turn towards it
        # (w_aim); a -5 exit; the sheath bend capped at 0.65 rad; the stall
        # cost, the undo and revisit masks; training episodes cut at 200
        # actions; 600k steps. Each answers a failure diagnosed in a reward-only
        # run (docs/log/agents.md, 2026-12-24). ``small`` also caps the
        # endoscope's lead on the sheath at 30 mm before generation 3 and starts
        # a quarter of the training episodes from states along 8 scripted
        # explorer episodes (a reverse curriculum: their states, none of their
        # actions), which took UL5 from 0% to 93.75%; ``rl`` does without both
        # (LL5 100%, the upper lobes 0%). The lead is the one setting the tasks
        # disagree on: UR5 reaches 98.75% at --endo-lead 0.025 (93.75% at 0.02;
        # 0% at 0.03, where its sheath stops short of the turn), UL5 93.75% at
        # 0.03 (80% at 0.025; at 0.02 it does not reach path branch 3), so ``small``
        # sets it per task (``SMALL_TASK_SETTINGS``, applied below).
        cfg = TrainConfig(
            preset="rl", w_stall=0.05, mask_undo=True, mask_revisit=16, w_off=100.0,
            w_aim=1.0, break_penalty=-5.0, sheath_bend_max=0.65,
            ppo=PPOConfig(freeze_encoder=True, num_envs=64, total_env_steps=600_000,
                          c2=0.001, episode_actions=200))
        if name == "small":
            cfg = dataclasses.replace(cfg, preset="small", endo_lead=0.03, ppo=dataclasses.replace(
                cfg.ppo, restart_share=0.25, restart_source="explorer"))
            cfg = small_for_task(cfg, changes.get("task", cfg.task))
    elif name == "bc":
        # The imitation recipe, reported apart: the actor warm-started on 64
        # scripted explorer episodes, which it keeps imitating (DAPG), with the
        # stall cost at 0.05, c2 0.001 and the undo and revisit masks (UL5
        # 98.75%, UR5 87.5%, LL5 75% greedy; docs/agents.md).
        cfg = TrainConfig(
            preset="bc", w_stall=0.05, mask_undo=True, mask_revisit=16,
            ppo=PPOConfig(freeze_encoder=True, num_envs=64, total_env_steps=400_000,
                          c2=0.001, bc_trials=64, bc_weight=1.0))
    elif name == "paper":
        cfg = TrainConfig(
            preset="paper", image_size=128, eval_trials=80,
            encoder=EncoderConfig(channels=(64, 128, 256, 512), blocks=(3, 4, 6, 3)),
            pretrain=PretrainConfig(samples=30_000, collect_envs=64, epochs_stage1=50,
                                    epochs_stage2=50),
            ppo=PPOConfig(num_envs=256, rollout_steps=64, total_env_steps=500_000,
                          minibatches=8),
        )
    elif name == "tiny":
        cfg = TrainConfig(
            preset="tiny", image_size=16, n_backbone=8, max_actions=20, eval_trials=4,
            log_every=1,
            encoder=EncoderConfig(channels=(8, 8), blocks=(1, 1), embed=16,
                                  proprio_hidden=(32,), heads=2),
            # collect_envs = eval_trials: the stage I collection's batched reset is
            # the evaluation's program (compiled once, then the persistent cache's).
            pretrain=PretrainConfig(samples=64, collect_envs=4, episode_steps=8,
                                    epochs_stage1=2, epochs_stage2=2, batch=16),
            ppo=PPOConfig(num_envs=4, rollout_steps=8, total_env_steps=64, epochs=2,
                          minibatches=2, hidden=32, layers=2),
        )
    else:
        raise ValueError(f"unknown preset {name!r}; use one of {', '.join(PRESETS)}")
    return dataclasses.replace(cfg, **changes) if changes else cfg


def from_dict(d: dict) -> TrainConfig:
    """Inverse of ``TrainConfig.to_dict`` (tuples restored)."""
    def tup(x):
        return {k: tuple(v) if isinstance(v, list) else v for k, v in x.items()}

    d = dict(d)
    # Runs saved before the progress term trained on the paper's reward alone.
    d.setdefault("w_progress", 0.0)
    d.setdefault("w_stall", 0.0)  # and before the stall cost without it
    # ... and before the action mask, the restarts and the heads' proprioception
    # without them.
    d["ppo"] = {"mask_actions": False, "restart_share": 0.0, "head_proprio": False, **d["ppo"]}
    return TrainConfig(
        **{k: v for k, v in d.items() if k not in ("encoder", "pretrain", "ppo")},
        encoder=EncoderConfig(**tup(d["encoder"])),
        pretrain=PretrainConfig(**tup(d["pretrain"])),
        ppo=PPOConfig(**tup(d["ppo"])),
    )
