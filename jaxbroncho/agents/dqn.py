"""The paper's DQNN baseline: a deep Q-network on the camera images (section IV-A).

``python -m jaxbroncho.agents.dqn --task UL5 --steps 100000 --logdir runs/ul5-dqnn``
trains it and saves ``dqnn.msgpack`` and ``dqnn.json`` (config, env steps, the
learning curve); ``python -m jaxbroncho.evaluate runs/ul5-dqnn --method dqnn``
evaluates it.

As the paper sets it up: the image alone (the three latest frames, stacked
along the channels as in the original DQN), a plain CNN (the paper blames
its "overly simplistic network design" for its failure: three strided
convolutions and one hidden layer here), and the action space reduced to
one tube's six actions (insert, retreat and the four bends), the tube chosen
by the convenience prior (the sheath before generation 3, the endoscope
after; the env's ``prior=True``). The learning is standard DQN: a replay
buffer of transitions, epsilon-greedy exploration decaying linearly, a target
network copied every ``target_every`` updates, the Huber TD loss with
double-DQN targets, Adam. It trains on the same reward as the agent
(``TrainConfig``'s weights).

One ``iteration`` (jitted) steps every environment once, stores the
transitions and takes one gradient step; the Python loop around it refreshes
the auto-reset's stored first states every ``refresh_every`` iterations.
Everything is one pure function of a ``DQNState`` pytree.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import serialization, struct

from jaxbroncho.agents.networks import frames_to_float, kaiming
from jaxbroncho.checks import all_finite, check_number

DQN_ACTIONS = 6  # one tube's actions; the env's prior maps them to the allowed tube


@dataclasses.dataclass(frozen=True)
class DQNConfig:
    """DQNN's settings (units in brackets).

    num_envs: environments stepped side by side.
    total_env_steps: training budget [env steps, all envs together].
    buffer: replay capacity [transitions]; batch: minibatch size.
    learn_start: transitions stored before the first gradient step.
    lr: Adam learning rate; gamma: discount; max_grad_norm: gradient clip.
    eps_start, eps_end: epsilon-greedy's range; eps_steps: env steps of its
      linear decay.
    target_every: gradient steps between target-network copies.
    refresh_every: iterations between refreshes of the auto-reset's stored
      first states.
    channels, hidden: the CNN's strided convolutions and its hidden layer.
    """

    num_envs: int = 16
    total_env_steps: int = 100_000
    buffer: int = 20_000
    batch: int = 64
    learn_start: int = 1_000
    lr: float = 2.5e-4
    gamma: float = 0.99
    max_grad_norm: float = 10.0
    eps_start: float = 1.0
    eps_end: float = 0.05
    eps_steps: int = 50_000
    target_every: int = 500
    refresh_every: int = 32
    channels: tuple[int, ...] = (16, 32, 32)
    hidden: int = 256

    def __post_init__(self):
        c = "DQNConfig"
        check_number(c, "num_envs", self.num_envs, 1, 65_536, integer=True)
        check_number(c, "total_env_steps", self.total_env_steps, 1, 10**12, integer=True)
        check_number(c, "buffer", self.buffer, self.num_envs, 10**8, integer=True)
        check_number(c, "batch", self.batch, 1, self.buffer, integer=True)
        check_number(c, "learn_start", self.learn_start, 0, self.buffer, integer=True)
        check_number(c, "lr", self.lr, 0.0, 1.0, lo_open=True)
        check_number(c, "gamma", self.gamma, 0.0, 1.0)
        check_number(c, "max_grad_norm", self.max_grad_norm, 0.0, 1e6, lo_open=True)
        check_number(c, "eps_start", self.eps_start, 0.0, 1.0)
        check_number(c, "eps_end", self.eps_end, 0.0, self.eps_start)
        check_number(c, "eps_steps", self.eps_steps, 1, 10**12, integer=True)
        check_number(c, "target_every", self.target_every, 1, 10**9, integer=True)
        check_number(c, "refresh_every", self.refresh_every, 1, 10**9, integer=True)
        check_number(c, "hidden", self.hidden, 1, 65_536, integer=True)
        if not self.channels:
            raise ValueError("DQNConfig.channels must name at least one convolution")
        for i, ch in enumerate(self.channels):
            check_number(c, f"channels[{i}]", ch, 1, 4096, integer=True)

    @property
    def iterations(self) -> int:
        """Iterations (one step of every env each) the budget buys (at least one)."""
        return max(1, self.total_env_steps // self.num_envs)


class QNetwork(nn.Module):
    """Q(frames) for the six actions: frames (B, 3, H, W, 3) uint8 -> (B, 6)."""

    channels: tuple[int, ...]
    hidden: int

    @nn.compact
    def __call__(self, frames):
        x = frames_to_float(frames)  # (B, 3, H, W, 3)
        b, t, h, w, c = x.shape
        x = jnp.moveaxis(x, 1, 3).reshape(b, h, w, t * c)  # frames stacked on channels
        for i, ch in enumerate(self.channels):
            x = nn.relu(nn.Conv(ch, (5, 5) if i == 0 else (3, 3), 2, kernel_init=kaiming)(x))
        x = nn.relu(nn.Dense(self.hidden, kernel_init=kaiming)(x.reshape(b, -1)))
        return nn.Dense(DQN_ACTIONS)(x)


@struct.dataclass
class Replay:
    """A ring buffer of transitions (capacity N).

    frames, next_frames: (N, 3, H, W, 3) uint8; action: (N,) int32;
    reward: (N,) float32; terminal: (N,) float32 (1 where the episode ended
    without a truncation: no bootstrap); ptr, size: () int32.
    """

    frames: jax.Array
    next_frames: jax.Array
    action: jax.Array
    reward: jax.Array
    terminal: jax.Array
    ptr: jax.Array
    size: jax.Array

    @classmethod
    def empty(cls, capacity: int, frame_shape) -> Replay:
        f = jnp.zeros((capacity,) + tuple(frame_shape), jnp.uint8)
        z = jnp.zeros(capacity, jnp.float32)
        return cls(f, f, jnp.zeros(capacity, jnp.int32), z, z, jnp.zeros((), jnp.int32),
                   jnp.zeros((), jnp.int32))

    def add(self, frames, next_frames, action, reward, terminal) -> Replay:
        """Store B transitions (leading axis B), overwriting the oldest."""
        cap = self.action.shape[0]
        idx = (self.ptr + jnp.arange(action.shape[0])) % cap
        return self.replace(
            frames=self.frames.at[idx].set(frames),
            next_frames=self.next_frames.at[idx].set(next_frames),
            action=self.action.at[idx].set(action.astype(jnp.int32)),
            reward=self.reward.at[idx].set(reward.astype(jnp.float32)),
            terminal=self.terminal.at[idx].set(terminal.astype(jnp.float32)),
            ptr=((self.ptr + action.shape[0]) % cap).astype(jnp.int32),
            size=jnp.minimum(self.size + action.shape[0], cap).astype(jnp.int32),
        )


@struct.dataclass
class DQNState:
    """Everything that changes while DQNN trains."""

    params: dict
    target: dict
    opt_state: optax.OptState
    replay: Replay
    env_state: object
    key: jax.Array
    env_steps: jax.Array
    updates: jax.Array


def epsilon(cfg: DQNConfig, env_steps: jax.Array) -> jax.Array:
    """() float: the exploration rate after ``env_steps``, linear from eps_start to eps_end."""
    frac = jnp.clip(env_steps / cfg.eps_steps, 0.0, 1.0)
    return cfg.eps_start + frac * (cfg.eps_end - cfg.eps_start)


def td_loss(net: QNetwork, params, target, batch: dict, gamma: float) -> jax.Array:
    """Huber loss of Q(s, a) against the double-DQN target
    y = r + gamma (1 - terminal) Q_target(s', argmax_a Q(s', a)); batch of B
    transitions (``Replay``'s fields)."""
    q = net.apply(params, batch["frames"])
    q_a = jnp.take_along_axis(q, batch["action"][:, None], 1)[:, 0]
    a_next = jnp.argmax(net.apply(params, batch["next_frames"]), axis=-1)
    q_next = jnp.take_along_axis(net.apply(target, batch["next_frames"]), a_next[:, None], 1)[:, 0]
    # No gradient reaches y: the target network and the argmax are not differentiated.
    y = batch["reward"] + gamma * (1.0 - batch["terminal"]) * q_next
    return jnp.mean(optax.huber_loss(q_a, y))


def make_dqn(env, cfg: DQNConfig):
    """(net, optimiser, init(key) -> DQNState, iteration(DQNState) -> (DQNState, metrics),
    refresh(DQNState) -> DQNState) for a batched env with ``CachedAutoReset``'s interface
    (``reset(keys)``, ``step(state, actions)``, ``refresh(state, key)``)."""
    net = QNetwork(cfg.channels, cfg.hidden)
    opt = optax.chain(optax.clip_by_global_norm(cfg.max_grad_norm), optax.adam(cfg.lr))

    def init(key):
        k_net, k_env, k_run = jax.random.split(key, 3)
        env_state = env.reset(jax.random.split(k_env, cfg.num_envs))
        frames = env_state.obs["pixels/frames"]
        params = net.init(k_net, frames[:1])
        return DQNState(params=params, target=params, opt_state=opt.init(params),
                        replay=Replay.empty(cfg.buffer, frames.shape[1:]), env_state=env_state,
                        key=k_run, env_steps=jnp.zeros((), jnp.int32),
                        updates=jnp.zeros((), jnp.int32))

    def iteration(ts: DQNState):
        key, k_eps, k_rand, k_batch = jax.random.split(ts.key, 4)
        s = ts.env_state
        frames = s.obs["pixels/frames"]
        greedy = jnp.argmax(net.apply(ts.params, frames), axis=-1)
        explore = jax.random.uniform(k_eps, greedy.shape) < epsilon(cfg, ts.env_steps)
        action = jnp.where(explore, jax.random.randint(k_rand, greedy.shape, 0, DQN_ACTIONS),
                           greedy).astype(jnp.int32)
        nxt = env.step(s, action)
        terminal = nxt.done * (1.0 - nxt.info["truncation"])
        replay = ts.replay.add(frames, nxt.info["final_obs"]["pixels/frames"], action,
                               nxt.reward, terminal)
        idx = jax.random.randint(k_batch, (cfg.batch,), 0, jnp.maximum(replay.size, 1))
        batch = {"frames": replay.frames[idx], "next_frames": replay.next_frames[idx],
                 "action": replay.action[idx], "reward": replay.reward[idx],
                 "terminal": replay.terminal[idx]}
        loss, grads = jax.value_and_grad(td_loss, argnums=1)(net, ts.params, ts.target, batch,
                                                             cfg.gamma)
        learn = replay.size >= max(cfg.learn_start, cfg.batch)
        updates, opt_state = opt.update(grads, ts.opt_state, ts.params)
        params = optax.apply_updates(ts.params, updates)
        keep = lambda new, old: jax.tree.map(lambda a, b: jnp.where(learn, a, b), new, old)  # noqa: E731
        params, opt_state = keep(params, ts.params), keep(opt_state, ts.opt_state)
        n_updates = ts.updates + learn.astype(jnp.int32)
        copy = learn & (n_updates % cfg.target_every == 0)
        target = jax.tree.map(lambda p, t: jnp.where(copy, p, t), params, ts.target)
        fm = nxt.info["final_metrics"]
        done = nxt.done
        metrics = {"loss": jnp.where(learn, loss, jnp.nan), "episodes": jnp.sum(done),
                   "successes": jnp.sum(done * fm["episode/success"]),
                   "return_step": jnp.mean(nxt.reward), "epsilon": epsilon(cfg, ts.env_steps)}
        out = DQNState(params=params, target=target, opt_state=opt_state, replay=replay,
                       env_state=nxt, key=key, env_steps=ts.env_steps + cfg.num_envs,
                       updates=n_updates)
        return out, metrics

    def refresh(ts: DQNState) -> DQNState:
        key, k = jax.random.split(ts.key)
        return ts.replace(env_state=env.refresh(ts.env_state, k), key=key)

    return net, opt, init, iteration, refresh


def train_dqn(env, cfg: DQNConfig, seed: int = 0, progress: bool = True, log=None):
    """Train DQNN on a batched env (``CachedAutoReset`` over the env); returns
    (params, curve): curve rows of env steps, success rate and mean loss per
    ``refresh_every`` iterations. ``log(row)``, if given, gets each row."""
    from tqdm import tqdm

    net, _, init, iteration, refresh = make_dqn(env, cfg)
    ts = jax.jit(init)(jax.random.PRNGKey(seed))
    iteration, refresh = jax.jit(iteration), jax.jit(refresh)
    curve, window = [], []
    bar = tqdm(total=cfg.iterations, desc="DQNN", unit="it", disable=not progress)
    for i in range(cfg.iterations):
        if i and i % cfg.refresh_every == 0:
            ts = refresh(ts)
            curve.append(_row(ts, window))
            if log:
                log(curve[-1])
            bar.set_postfix(success=curve[-1]["success_rate"], loss=curve[-1]["loss"])
            window = []
        ts, m = iteration(ts)
        window.append(m)
        bar.update(1)
    bar.close()
    if window:
        curve.append(_row(ts, window))
    if not all_finite(ts.params):
        raise FloatingPointError("DQNN: the Q-network's parameters are not finite")
    return ts.params, curve


def _row(ts: DQNState, window: list[dict]) -> dict:
    m = jax.tree.map(lambda *x: np.asarray(jnp.stack(x)), *window)
    episodes = float(m["episodes"].sum())
    losses = m["loss"][np.isfinite(m["loss"])]
    return {"env_steps": int(ts.env_steps), "episodes": episodes,
            "success_rate": float(m["successes"].sum() / episodes) if episodes else None,
            "loss": float(losses.mean()) if losses.size else None,
            "epsilon": float(m["epsilon"][-1])}


def greedy_policy(net: QNetwork, params):
    """A ``policy(obs) -> action`` of the trained network for a batched observation."""
    return lambda obs: jnp.argmax(net.apply(params, obs["pixels/frames"]), axis=-1)


def save(logdir: Path, params, cfg: DQNConfig, meta: dict) -> None:
    logdir.mkdir(parents=True, exist_ok=True)
    (logdir / "dqnn.msgpack").write_bytes(serialization.to_bytes(params))
    (logdir / "dqnn.json").write_text(json.dumps({"config": dataclasses.asdict(cfg), **meta},
                                                 indent=1))


def read_meta(logdir: Path) -> dict:
    """``dqnn.json`` of a saved DQNN run (config, task, case, ...); ``ValueError``
    naming what is missing."""
    logdir = Path(logdir)
    if not (logdir / "dqnn.json").exists() or not (logdir / "dqnn.msgpack").exists():
        raise ValueError(f"{logdir} holds no DQNN run (dqnn.json and dqnn.msgpack)")
    return json.loads((logdir / "dqnn.json").read_text())


def load(logdir: Path, frame_shape):
    """(net, params, cfg, meta) of a saved DQNN run; ``ValueError`` naming what is missing.

    ``frame_shape``: (3, H, W, 3), the observation's frames."""
    logdir = Path(logdir)
    meta = read_meta(logdir)
    c = dict(meta.pop("config"))
    c["channels"] = tuple(c["channels"])
    cfg = DQNConfig(**c)
    net = QNetwork(cfg.channels, cfg.hidden)
    like = net.init(jax.random.PRNGKey(0), jnp.zeros((1,) + tuple(frame_shape), jnp.uint8))
    params = serialization.from_bytes(like, (logdir / "dqnn.msgpack").read_bytes())
    return net, params, cfg, meta


def make_env(case: str, task: str, image_size: int, max_actions: int, progress: bool = True):
    """The env DQNN trains and is evaluated in: the convenience prior on, the
    agent's camera size and reward weights (``TrainConfig``'s defaults)."""
    from jaxbroncho.agents.config import TrainConfig
    from jaxbroncho.env import BronchoEnv, EnvConfig

    settings = TrainConfig(case=case, task=task, image_size=image_size,
                           max_actions=max_actions, prior=True).env_settings()
    return BronchoEnv(EnvConfig(**settings), progress=progress)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description="train the DQNN baseline")
    ap.add_argument("--task", default="UL5")
    ap.add_argument("--case", default="default")
    ap.add_argument("--steps", type=int, default=DQNConfig.total_env_steps)
    ap.add_argument("--envs", type=int, default=DQNConfig.num_envs)
    ap.add_argument("--image-size", type=int, default=32)
    ap.add_argument("--max-actions", type=int, default=500)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--logdir", default=None, help="default runs/<task>-dqnn")
    ap.add_argument("--json", action="store_true", help="one JSON object on the last line")
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    try:
        cfg = DQNConfig(total_env_steps=args.steps, num_envs=args.envs)
        env = make_env(args.case, args.task, args.image_size, args.max_actions,
                       progress=not args.no_progress)
    except ValueError as err:
        raise SystemExit(f"dqn: {err}") from None
    from jaxbroncho.agents.pipeline import use_compilation_cache
    from jaxbroncho.env.wrappers import CachedAutoReset

    use_compilation_cache()
    logdir = Path(args.logdir or f"runs/{args.task.lower().replace(':', '_')}-dqnn")
    params, curve = train_dqn(CachedAutoReset(env), cfg, args.seed,
                              progress=not args.no_progress)
    meta = {"task": args.task, "case": args.case, "image_size": args.image_size,
            "max_actions": args.max_actions, "seed": args.seed,
            "env_steps": curve[-1]["env_steps"], "curve": curve,
            "wall_s": round(time.perf_counter() - t0, 1)}
    save(logdir, params, cfg, meta)
    out = {"method": "dqnn", "logdir": str(logdir), "task": args.task,
           "env_steps": meta["env_steps"], "final": curve[-1], "wall_s": meta["wall_s"]}
    print(json.dumps(out) if args.json else json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
