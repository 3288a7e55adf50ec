"""The whole training pipeline: stage I data and pretraining, stage II fusion, stage III PPO.

``Run`` builds the env and the agent from one ``TrainConfig`` and runs the
stages; ``jaxbroncho.train`` is its command line. Artefacts under ``logdir``:

  dataset.npz           the stage I dataset (reused when present)
  encoder/              orbax: the agent's params and the normaliser after stage II
  checkpoints/          orbax ``CheckpointManager``: the PPO ``TrainState``
  metrics.csv, events.* the scalars per logged update (CSV and TensorBoard)
  learning_curve.png    success rate and return against env steps
  stages.json           the stage I and II losses per epoch

It never writes a checkpoint with non-finite parameters: a PPO update that
produces one stops the run with an error instead.
"""

from __future__ import annotations

import copy
import csv
import json
import math
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxbroncho.agents import checkpoint as ckpt
from jaxbroncho.agents import pretrain, sharding
from jaxbroncho.agents.config import TrainConfig
from jaxbroncho.agents.data import Dataset, Normaliser, collect
from jaxbroncho.agents.networks import Agent
from jaxbroncho.agents.ppo import TrainState, make_optimizer, make_update
from jaxbroncho.checks import all_finite

STAGES = ("all", "1", "2", "3", "eval")
# Smallest std the proprio normaliser gives a backbone coordinate [m] (``Normaliser.fit``).
PROPRIO_STD_FLOOR = 0.002


def use_compilation_cache() -> None:
    """Keep XLA's compiled programs in ``$JAXBRONCHO_CACHE/jax`` (unless a cache is set).

    Compiling the env step and the PPO update takes minutes on two cores; a
    second run of the same config then loads them in seconds.
    """
    import os

    if jax.config.jax_compilation_cache_dir:
        return
    root = os.environ.get("JAXBRONCHO_CACHE", str(Path.home() / ".cache" / "jaxbroncho"))
    jax.config.update("jax_compilation_cache_dir", str(Path(root) / "jax"))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 2.0)


def make_env(cfg: TrainConfig, airway=None, progress: bool = True):
    """The ``BronchoEnv`` of a config (the camera at ``cfg.image_size``); ``progress``:
    bars while its airway and fields bake."""
    from jaxbroncho import physics
    from jaxbroncho.env import BronchoEnv, EnvConfig

    robot = physics.RobotConfig(**cfg.robot_settings())
    return BronchoEnv(EnvConfig(**cfg.env_settings()), airway=airway, robot=robot,
                      progress=progress)


def head_extras(cfg: TrainConfig) -> int:
    """Width of what the actor and critic read beside s (``PPOConfig.head_proprio``:
    the backbone and the actuation, 3 n + 6; none for the w/o P ablation)."""
    seen = cfg.ppo.head_proprio and cfg.encoder.modality != "vision"
    return 3 * cfg.n_backbone + 6 if seen else 0


def make_agent(cfg: TrainConfig) -> Agent:
    return Agent(cfg.encoder, cfg.image_size, 3 * cfg.n_backbone, hidden=cfg.ppo.hidden,
                 layers=cfg.ppo.layers, mask_actions=cfg.ppo.mask_actions,
                 head_extras=head_extras(cfg))


def init_params(agent: Agent, cfg: TrainConfig, key):
    frames = jnp.zeros((1, 3, cfg.image_size, cfg.image_size, 3), jnp.uint8)
    proprio = jnp.zeros((1, 3 * cfg.n_backbone), jnp.float32)
    # Jitted: run eagerly, flax's initialisers compile one small program per
    # parameter (about a minute for the small agent on a busy machine).
    return jax.jit(lambda k: agent.init(k, frames, proprio, method=Agent.initialise))(key)


def recordings_tag(paths) -> list[dict]:
    """[{path, sha1}] of recorded episodes, so that a cached dataset is rebuilt
    when the recordings it was made from change."""
    import hashlib

    return [{"path": str(q), "sha1": hashlib.sha1(Path(q).read_bytes()).hexdigest()}
            for q in paths]


def _committed(ts: TrainState) -> TrainState:
    """``ts`` committed to the device, as the PPO update's own outputs are. Leaves that
    are not (``jnp.zeros``, an optimiser's init, a restore) differ from them in
    sharding, and made the second update compile the whole program again (tiny
    preset: 199 s, then 164 s); every caller of the update (training, the bench)
    starts from ``init_train_state``."""
    return jax.device_put(ts, jax.local_devices()[0])


class Logger:
    """Scalars to ``metrics.csv`` and TensorBoard event files under ``logdir``
    (by process 0 alone in a multi-host run: the others' metrics are the same)."""

    def __init__(self, logdir: Path, resume: bool):
        from tensorboardX import SummaryWriter

        self.path = logdir / "metrics.csv"
        self.active = jax.process_index() == 0
        self.writer = SummaryWriter(str(logdir)) if self.active else None
        self.fields: list[str] | None = None
        if resume and self.path.exists():
            with self.path.open() as f:
                self.fields = next(csv.reader(f), None)

    def log(self, row: dict) -> None:
        if not self.active:
            return
        step = int(row["env_steps"])
        for k, v in row.items():
            if k not in ("update", "env_steps") and v is not None and math.isfinite(v):
                self.writer.add_scalar(k, v, step)
        if self.fields is None:
            self.fields = list(row)
            with self.path.open("w", newline="") as f:
                csv.writer(f).writerow(self.fields)
        with self.path.open("a", newline="") as f:
            csv.writer(f).writerow(["" if row.get(k) is None else row.get(k)
                                    for k in self.fields])

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()


def read_metrics(csv_path: Path) -> dict[str, np.ndarray]:
    """A run's ``metrics.csv`` (``Logger``) as {column: (T,) float array}, one entry
    per logged update, NaN where a value is empty (no episode ended in the window);
    {} for a file without rows."""
    with Path(csv_path).open() as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return {}
    return {k: np.array([float(r[k]) if r.get(k) not in ("", None) else np.nan for r in rows])
            for k in rows[0]}


def plot_curves(csv_path: Path, out: Path, title: str) -> None:
    """Success rate, mean episode return and the path branch reached (its
    generation) of the training episodes against env steps."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    m = read_metrics(csv_path)
    if not m:
        return
    x = m["env_steps"]

    def col(name):
        return m.get(name, np.full(len(x), np.nan))

    branch = col("train/branch_reached")  # absent from runs logged before it
    panels = 3 if np.isfinite(branch).any() else 2
    fig, axes = plt.subplots(1, panels, figsize=(4.4 * panels, 3.4))
    axes[0].plot(x, col("train/success_rate"), ".-")
    axes[0].set_ylabel("success rate (training episodes)")
    axes[0].set_ylim(-0.02, 1.02)
    axes[1].plot(x, col("train/return"), ".-")
    axes[1].set_ylabel("mean episode return")
    if panels == 3:
        axes[2].plot(x, branch, ".-")
        axes[2].set_ylabel("path branch reached at the end")
    steps = matplotlib.ticker.FuncFormatter(lambda v, _: f"{v / 1e3:g}k" if v else "0")
    for ax in axes:
        ax.set_xlabel("env steps")
        ax.xaxis.set_major_formatter(steps)  # 100k, not a run of six-digit labels
        ax.grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


class Run:
    """One training run of ``cfg`` under ``logdir`` (see the module docstring)."""

    def __init__(self, cfg: TrainConfig, logdir: str | Path, progress: bool = True,
                 airway=None):
        self.cfg, self.logdir, self.progress = cfg, Path(logdir), progress
        c = cfg.ppo
        # Stage III's env batch is split over every device (``sharding``): checked
        # before anything is built.
        self.devices = len(jax.devices())
        sharding.check_batch(c.num_envs, c.minibatch_size, self.devices)
        self.logdir.mkdir(parents=True, exist_ok=True)
        self.env = make_env(cfg, airway, progress)
        self.agent = make_agent(cfg)
        self.key = jax.random.PRNGKey(cfg.seed)
        # The jitted reset and update, and the explorer's start states, shared by
        # ``at`` copies (``release`` drops them).
        self._compiled: dict = {}
        self.start_stats: dict | None = None  # ``restart_sources``' explorer episodes
        self.bc_stats: dict | None = None  # ``bc_warm_start``'s demonstrations and fit

    def at(self, logdir: str | Path) -> Run:
        """The same run (env, agent, compiled functions) writing under another folder."""
        other = copy.copy(self)
        other.logdir = Path(logdir)
        other.logdir.mkdir(parents=True, exist_ok=True)
        return other

    def release(self) -> None:
        """Drop the compiled programs (the PPO update, the resets) and jax's caches,
        so that their buffers and constants are freed before an evaluation."""
        self._compiled.clear()
        jax.clear_caches()

    def _jit(self, name: str, make):
        if name not in self._compiled:
            self._compiled[name] = jax.jit(make())
        return self._compiled[name]

    def compiled_update(self, make, ts: TrainState):
        """``(update, ts)``: the PPO update ``make()`` (``ppo.make_update``) jitted
        once per run, and ``ts`` placed for it: on one device as it is; on several,
        the env batch split over them (``sharding.shard_update``)."""
        if self.devices == 1:
            return self._jit("update", make), ts
        n = self.cfg.ppo.num_envs
        if "update" not in self._compiled:
            self._compiled["update"], ts = sharding.shard_update(make(), ts, n)
            return self._compiled["update"], ts
        return self._compiled["update"], sharding.place(ts, n)

    # -- stages I and II -------------------------------------------------------
    def dataset(self) -> Dataset:
        """The stage I dataset: the recorded episodes (``pretrain.recordings``, all
        their steps in order, up to ``samples``), topped up by the noisy explorer;
        ``LOGDIR/dataset.npz`` is reused while its size, recordings and collection
        settings (``collect_envs``, ``episode_steps``, ``noise``) match."""
        p = self.cfg.pretrain
        path, made = self.logdir / "dataset.npz", self.logdir / "dataset.json"
        tag = recordings_tag(p.recordings)
        how = {"collect_envs": p.collect_envs, "episode_steps": p.episode_steps,
               "noise": p.noise}
        if path.exists():
            data = Dataset.load(path)
            saved = json.loads(made.read_text()) if made.exists() else {}
            if (data.size == p.samples and saved.get("recordings", []) == tag
                    and saved.get("collect") == how):
                return data

        def explore(count: int) -> Dataset:
            return collect(self.env, count, p.collect_envs, p.episode_steps, p.noise,
                           jax.random.fold_in(self.key, 1), self.progress)

        if p.recordings:
            from jaxbroncho.viewer.recording import load_recordings, stage1_dataset

            data = stage1_dataset(load_recordings(p.recordings, self.env), p.samples, explore)
        else:
            data = explore(p.samples)
        data.save(path)
        made.write_text(json.dumps({"recordings": tag, "collect": how}, indent=1))
        return data

    def pretrain(self, stages=("1", "2")) -> tuple[dict, Normaliser, dict]:
        """Stages I and II; returns (params, normaliser, losses per stage and epoch)."""
        p = self.cfg.pretrain
        data = self.dataset()
        norm = Normaliser.fit(data.proprio, PROPRIO_STD_FLOOR / self.env.config.proprio_scale)
        params = init_params(self.agent, self.cfg, jax.random.fold_in(self.key, 2))
        losses = {}
        if "1" in stages:
            losses["stage1_before"] = pretrain.evaluate_loss(
                self.agent, params, norm, data, pretrain.stage1_loss)
            params, losses["stage1"] = pretrain.fit(
                self.agent, params, norm, data, pretrain.stage1_loss, pretrain.stage1_trained,
                p.epochs_stage1, p.batch, p.lr, jax.random.fold_in(self.key, 3), "stage I",
                self.progress)
        if "2" in stages and pretrain.has_stage2(self.agent):
            params = pretrain.seed_stage2(params)
            losses["stage2_before"] = pretrain.evaluate_loss(
                self.agent, params, norm, data, pretrain.stage2_loss)
            params, losses["stage2"] = pretrain.fit(
                self.agent, params, norm, data, pretrain.stage2_loss, pretrain.stage2_trained,
                p.epochs_stage2, p.batch, p.lr, jax.random.fold_in(self.key, 4), "stage II",
                self.progress)
        self.save_encoder(params, norm)
        (self.logdir / "stages.json").write_text(json.dumps(losses, indent=1))
        return params, norm, losses

    def save_encoder(self, params, norm: Normaliser) -> None:
        import orbax.checkpoint as ocp

        path = (self.logdir / "encoder").absolute()
        with ocp.StandardCheckpointer() as c:
            c.save(path, {"params": params, "norm": norm}, force=True)

    def load_encoder(self):
        import orbax.checkpoint as ocp

        path = (self.logdir / "encoder").absolute()
        if not path.exists():
            return None
        # The encoder's weights come from the folder; the actor and critic are
        # initialised as ``pretrain`` initialises them (same key: stages I and II
        # do not train them), so a folder saved with heads of another input
        # width (``PPOConfig.head_proprio``) serves too.
        fresh = init_params(self.agent, self.cfg, jax.random.fold_in(self.key, 2))
        with ocp.StandardCheckpointer() as c:
            out = c.restore(path)  # as saved; checked against this config below
        enc, saved = fresh["params"]["encoder"], out["params"]["params"]["encoder"]
        if jax.tree.structure(enc) != jax.tree.structure(saved) or any(
                jax.tree.leaves(jax.tree.map(lambda a, b: a.shape != b.shape, enc, saved))):
            raise ValueError(f"{path} holds an encoder of another configuration")
        params = {**fresh, "params": {**fresh["params"], "encoder": jax.tree.map(
            lambda a, b: jnp.asarray(b, a.dtype), enc, saved)}}
        norm = Normaliser(**{k: jnp.asarray(v, jnp.float32) for k, v in out["norm"].items()})
        return params, norm

    # -- stage III -------------------------------------------------------------
    def wrapper(self):
        from jaxbroncho.env.wrappers import CachedAutoReset

        n = self.cfg.ppo.episode_actions
        return CachedAutoReset(self.env.with_max_actions(n) if n else self.env)

    def restart_sources(self):
        """The states restarts copy: None (the running episodes) or, for
        ``restart_source='explorer'``, ``data.explorer_starts`` of the env (drawn
        once per run from the run's key, so a resumed run draws the same; its
        counts in ``self.start_stats``)."""
        c = self.cfg.ppo
        if not c.restart_share or c.restart_source != "explorer":
            return None
        if "starts" not in self._compiled:
            from jaxbroncho.agents.data import explorer_starts

            self._compiled["starts"] = explorer_starts(
                self.env, c.explorer_trials, jax.random.fold_in(self.key, 6), self.progress)
        states, self.start_stats = self._compiled["starts"]
        return states

    def demonstrations(self):
        """(``Demos``, stats) of ``cfg.ppo.bc_trials`` look-ahead explorer episodes
        (``data.explorer_demos``), kept as ``LOGDIR/demos.npz`` and reused while the
        settings they came from match."""
        from jaxbroncho.agents.data import Demos, explorer_demos

        c = self.cfg.ppo
        path, made = self.logdir / "demos.npz", self.logdir / "demos.json"
        tag = {"trials": c.bc_trials, "gamma": c.gamma, "seed": self.cfg.seed,
               "env": repr(self.env.config)}
        saved = json.loads(made.read_text()) if made.exists() else {}
        if path.exists() and saved.get("tag") == tag:
            return Demos.load(path), saved["stats"]
        demos, stats = explorer_demos(self.env, c.bc_trials, jax.random.fold_in(self.key, 7),
                                      c.gamma, self.progress)
        demos.save(path)
        made.write_text(json.dumps({"tag": tag, "stats": stats}, indent=1))
        return demos, stats

    def demo_arrays(self, params, norm, demos, stats) -> dict:
        """The demonstrations' head inputs (``agents.bc.demo_arrays``), computed once
        for the warm start's fit and the DAPG term; an error names how many
        explorer episodes succeeded."""
        from jaxbroncho.agents.bc import demo_arrays

        try:
            return demo_arrays(self.agent, params, norm, demos)
        except ValueError as err:
            raise ValueError(f"{err} ({stats['successes']} of {stats['trials']} "
                             "explorer episodes succeeded)") from None

    def bc_warm_start(self, params, data, stats):
        """The heads fitted to the demonstrations ``data`` (``demo_arrays``;
        ``agents.bc.fit_heads``); the counts and losses in ``self.bc_stats``."""
        from jaxbroncho.agents.bc import fit_heads

        c = self.cfg.ppo
        params, fit = fit_heads(self.agent, params, data, c.bc_epochs, 256, c.bc_lr, c.c1,
                                jax.random.fold_in(self.key, 8), self.progress)
        self.bc_stats = {**stats, **fit}
        return params

    def init_train_state(self, params, norm) -> TrainState:
        c = self.cfg.ppo
        tx = make_optimizer(c, params)
        k_env, k_run = jax.random.split(jax.random.fold_in(self.key, 5))
        reset = self._jit("reset", lambda: self.wrapper().reset)
        env_state = reset(jax.random.split(k_env, c.num_envs))
        ts = TrainState(params=params, opt_state=tx.init(params), env_state=env_state,
                        norm=norm, key=k_run, update=jnp.zeros((), jnp.int32),
                        env_steps=jnp.zeros((), jnp.int32),
                        ep_return=jnp.zeros(c.num_envs, jnp.float32))
        return _committed(ts)

    def load_agent(self, step: int | None = None):
        """(params, normaliser, env steps) of checkpoint ``step`` (default the latest)."""
        mgr = ckpt.manager(self.logdir)
        step = mgr.latest_step() if step is None else step
        if step is None:
            raise ValueError(f"{self.logdir}: no checkpoint")
        p = 3 * self.cfg.n_backbone
        params = jax.eval_shape(lambda: init_params(self.agent, self.cfg, jax.random.PRNGKey(0)))
        norm = Normaliser(jax.ShapeDtypeStruct((p,), jnp.float32),
                          jax.ShapeDtypeStruct((p,), jnp.float32))
        return ckpt.restore_agent(mgr, step, params, norm)

    def train(self, params, norm, resume: bool = False, max_updates: int | None = None):
        """Stage III; returns the final ``TrainState`` (checkpointed every ``log_every``)."""
        from tqdm import tqdm

        c = self.cfg.ppo
        mgr = ckpt.manager(self.logdir)
        resuming = resume and mgr.latest_step() is not None
        demo_data = None
        if c.bc_trials:
            demos, stats = self.demonstrations()
            # The heads' inputs depend on the encoder alone, which neither the
            # fit nor (frozen) the DAPG term trains: computed once for both.
            data = self.demo_arrays(params, norm, demos, stats)
            del demos
            if not resuming:  # a resumed run's checkpoint holds the cloned heads
                params = self.bc_warm_start(params, data, stats)
            if c.bc_weight:
                demo_data = {k: v for k, v in data.items() if k not in ("ret", "dropped")}
            del data
        ts = self.init_train_state(params, norm)
        if resuming:
            ts = _committed(ckpt.restore(mgr, mgr.latest_step(), ts))
        update, ts = self.compiled_update(lambda: make_update(
            self.agent, self.wrapper(), c, make_optimizer(c, params), self.restart_sources(),
            demo_data), ts)
        logger = Logger(self.logdir, resume)
        total = c.updates
        start = int(ts.update)
        stop = total if max_updates is None else min(total, start + max_updates)
        bar = tqdm(total=total, initial=start, desc="stage III PPO", disable=not self.progress,
                   unit="update")
        window = {"episodes": 0.0, "success": 0.0, "return_sum": 0.0, "length_sum": 0.0,
                  "generation_sum": 0.0, "restart_episodes": 0.0, "restart_success": 0.0}
        t0 = time.perf_counter()
        for u in range(start, stop):
            ts, m = update(ts)
            m = jax.device_get(m)
            for k in window:
                window[k] += float(m[k])
            bar.update(1)
            n = window["episodes"]
            if n:
                bar.set_postfix(sr=f"{window['success'] / n:.2f}",
                                ret=f"{window['return_sum'] / n:.1f}",
                                branch=f"{window['generation_sum'] / n:.1f}", eps=int(n))
            if (u + 1) % self.cfg.log_every == 0 or u + 1 == stop:
                if not all_finite(ts.params):
                    raise FloatingPointError(
                        f"update {u + 1}: the PPO update produced non-finite parameters; "
                        "the last checkpoint is left as it was")
                row = {"update": u + 1, "env_steps": int(ts.env_steps),
                       "wall_s": time.perf_counter() - t0,
                       "train/episodes": n,
                       "train/success_rate": window["success"] / n if n else None,
                       "train/return": window["return_sum"] / n if n else None,
                       "train/episode_length": window["length_sum"] / n if n else None,
                       "train/branch_reached": window["generation_sum"] / n if n else None,
                       "train/restart_episodes": window["restart_episodes"],
                       "train/restart_success_rate":
                           window["restart_success"] / window["restart_episodes"]
                           if window["restart_episodes"] else None,
                       "rollout/reward": float(m["rollout/reward"]),
                       **{k: float(v) for k, v in m.items() if k.startswith("loss/")},
                       "grad_norm": float(m["grad_norm"])}
                logger.log(row)
                ckpt.save(mgr, u + 1, ts, self.cfg)
                window = dict.fromkeys(window, 0.0)
        bar.close()
        logger.close()
        if (self.logdir / "metrics.csv").exists():
            plot_curves(self.logdir / "metrics.csv", self.logdir / "learning_curve.png",
                        f"BronchoCopilot PPO, {self.cfg.task} ({self.cfg.preset})")
        return ts
