"""Stage I data: frame triples, next frames and backbones collected in the env.

The paper drove its simulator by hand; here the scripted geometric explorer
(``env.explorer.explorer_action``) with a random action at probability
``noise`` drives ``collect_envs`` environments side by side, so the data
covers on- and off-path views, contacts and retreats. Each sample is one
step's observation (I_{t-2}, I_{t-1}, I_t and P_t) with the frame that the
step produced (I_{t+1}). Saved as one ``.npz`` and reused when the same
settings ask again.

Also the proprioception normaliser (mean and standard deviation per
coordinate over the dataset), which the encoder and PPO share, and the
explorer's start states for stage III's restart curriculum
(``explorer_starts``).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from jaxbroncho.env.explorer import ExplorerConfig, explorer_action


@struct.dataclass
class Normaliser:
    """Per-coordinate affine map of the proprio vector: (p - mean) / std.

    mean, std: (3 n,) float32, in the env's proprio units ((B - entry) / 0.1 m).
    """

    mean: jax.Array
    std: jax.Array

    def __call__(self, p):
        return (p - self.mean) / self.std

    @staticmethod
    def fit(proprio: np.ndarray, floor: float) -> Normaliser:
        """From samples (N, 3 n); each std floored at ``floor`` (proprio units; no default).

        The floor keeps a coordinate the dataset hardly moved from turning a
        small excursion into a huge input: ``pipeline`` passes 2 mm
        (``PROPRIO_STD_FLOOR``). With the old 1e-3 (0.1 mm at the default
        proprio_scale), the lateral coordinates of the tracheal points had a
        std of 0.02-0.1 mm in LL5's dataset, and the trained agent's greedy
        rollouts put 18% of its normalised coordinates beyond +-10.
        """
        if not floor > 0:
            raise ValueError(f"Normaliser.fit: floor = {floor}; it must be positive")
        p = np.asarray(proprio, np.float64)
        return Normaliser(mean=jnp.asarray(p.mean(0), jnp.float32),
                          std=jnp.asarray(np.maximum(p.std(0), floor), jnp.float32))


def save_npz(path: str | Path, **arrays) -> None:
    """Write ``arrays`` as a compressed ``.npz`` at ``path`` (folders made), through a
    temporary file, so that an interrupted save never leaves a truncated file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.npz")
    np.savez_compressed(tmp, **arrays)
    tmp.replace(path)


@struct.dataclass
class Dataset:
    """frames (N, 3, H, W, 3) uint8; next_frame (N, H, W, 3) uint8; proprio (N, 3 n) float32."""

    frames: np.ndarray
    next_frame: np.ndarray
    proprio: np.ndarray

    @property
    def size(self) -> int:
        return int(self.frames.shape[0])

    def save(self, path: str | Path) -> None:
        save_npz(path, frames=self.frames, next_frame=self.next_frame, proprio=self.proprio)

    @staticmethod
    def load(path: str | Path) -> Dataset:
        with np.load(path) as z:
            return Dataset(frames=z["frames"], next_frame=z["next_frame"], proprio=z["proprio"])


def _collect_step(env, noise: float):
    """jit(vmap(...)): one explorer step of every env; finished episodes stay as they ended."""
    cfg = ExplorerConfig(noise=noise)

    def one(state, key):
        action = explorer_action(env, state.pipeline_state, key, cfg)
        nxt = env.step(state, action)
        live = state.done == 0
        sample = (state.obs["pixels/frames"], state.obs["proprio"],
                  nxt.obs["pixels/frames"][-1], live)
        keep = jax.tree.map(lambda a, b: jnp.where(live, b, a), state, nxt)
        return keep, sample

    return jax.jit(jax.vmap(one))


def collect(env, samples: int, collect_envs: int, episode_steps: int, noise: float,
            key: jax.Array, progress: bool = True) -> Dataset:
    """Drive ``collect_envs`` noisy explorers until ``samples`` live steps are recorded.

    Episodes restart (all at once, fresh keys) every ``episode_steps`` steps.
    """
    from tqdm import tqdm

    reset = jax.jit(jax.vmap(env.reset))
    step = _collect_step(env, noise)
    frames, nxt, prop = [], [], []
    have = 0
    bar = tqdm(total=samples, desc="stage I data", disable=not progress, unit="sample")
    while have < samples:
        key, k_reset = jax.random.split(key)
        state = reset(jax.random.split(k_reset, collect_envs))
        for _ in range(episode_steps):
            key, k_step = jax.random.split(key)
            state, (f, p, n, live) = step(state, jax.random.split(k_step, collect_envs))
            live = np.asarray(live)
            if not live.any():
                break
            frames.append(np.asarray(f)[live])
            prop.append(np.asarray(p)[live])
            nxt.append(np.asarray(n)[live])
            have += int(live.sum())
            bar.update(int(live.sum()))
            if have >= samples:
                break
    bar.close()
    return Dataset(frames=np.concatenate(frames)[:samples],
                   next_frame=np.concatenate(nxt)[:samples],
                   proprio=np.concatenate(prop)[:samples].astype(np.float32))


def dataset_path(cache: Path, env_config, pretrain, seed: int) -> Path:
    """Where a dataset of these settings is cached (a hash of everything it depends on)."""
    key = json.dumps({"env": repr(env_config), "samples": pretrain.samples,
                      "collect_envs": pretrain.collect_envs,
                      "episode_steps": pretrain.episode_steps, "noise": pretrain.noise,
                      "seed": seed}, sort_keys=True)
    return cache / f"stage1-{hashlib.sha1(key.encode()).hexdigest()[:12]}.npz"


def explorer_episodes(env, trials: int, key: jax.Array, keep, progress: bool = True,
                      policy: str = "explorer", desc: str = "explorer episodes"):
    """Run ``trials`` episodes of a scripted policy side by side and keep something
    of every step.

    The episodes start from resets drawn with ``key`` and run the
    ``env.rollout.make_policy`` named ``policy`` (default the look-ahead
    explorer, ``env.explorer.lookahead_action``: the reference path's
    privileged information, no replanning) until they end or
    ``max_actions``. ``keep(state, action, next_state)`` of one env (vmapped
    and jitted here) is taken at every step, on the host.

    Returns (kept: a list over steps of host pytrees (trials, ...); live:
    (steps, trials) bool, the episode was running at that step; success:
    (trials,) bool).
    """
    from tqdm import tqdm

    from jaxbroncho.env.rollout import make_policy, policy_step

    if trials < 1:
        raise ValueError(f"explorer episodes: trials = {trials} must be at least 1")
    k_reset, k_run = jax.random.split(key)
    state = jax.jit(jax.vmap(env.reset))(jax.random.split(k_reset, trials))
    step = policy_step(env, make_policy(env, policy))
    take = jax.jit(jax.vmap(keep))
    kept, rows = [], []
    bar = tqdm(total=env.config.max_actions, desc=desc, disable=not progress, leave=False)
    for _ in range(env.config.max_actions):
        live = np.asarray(state.done == 0)
        if not live.any():
            break
        k_run, k = jax.random.split(k_run)
        nxt, action = step(state, jax.random.split(k, trials))
        kept.append(jax.device_get(take(state, action, nxt)))
        rows.append(live)
        state = nxt
        bar.update(1)
    bar.close()
    success = np.asarray(state.metrics["episode/success"]) > 0
    return kept, np.stack(rows), success


def explorer_starts(env, trials: int, key: jax.Array, progress: bool = True,
                    policy: str = "explorer"):
    """Start states for a restart curriculum: the states along ``trials`` episodes
    of the scripted look-ahead explorer (``explorer_episodes``).

    Every state an episode passes through before it ends is kept, restarted
    (``env.restart``: robot and frames kept, counters fresh, ``restarted`` set);
    only the successful episodes' where any succeeded. Returns (states, a
    batched env ``State`` (N, ...) on the host; stats dict: ``trials``,
    ``successes``, ``states``).
    """
    kept, live, success = explorer_episodes(
        env, trials, key, lambda s, a, n: env.restart(s), progress, policy, "explorer starts")
    use = success if success.any() else np.ones(trials, bool)
    mask = live & use[None]  # (steps, trials)
    states = jax.tree.map(lambda *xs: np.stack(xs)[mask], *kept)
    return states, {"trials": trials, "successes": int(success.sum()),
                    "states": int(mask.sum())}


def returns_to_go(reward: np.ndarray, live: np.ndarray, gamma: float) -> np.ndarray:
    """(steps, n) float64: sum_k gamma^k r_{t+k} over the rest of each episode.

    reward, live: (steps, n); an episode runs while ``live`` and its rewards
    after that are ignored.
    """
    reward = np.where(live, reward, 0.0)
    ret = np.zeros(reward.shape, np.float64)
    acc = np.zeros(reward.shape[1:])
    for t in range(reward.shape[0] - 1, -1, -1):
        acc = reward[t] + gamma * acc * live[t]
        ret[t] = acc
    return ret


@struct.dataclass
class Demos:
    """Steps of successful scripted episodes, for the behaviour-cloning warm start.

    obs: the env's observation dict, each (N, ...); action: (N,) int32, the
    action the explorer took there; ret: (N,) float32, the discounted return
    from that step to the episode's end (the critic's target).
    """

    obs: dict
    action: np.ndarray
    ret: np.ndarray

    @property
    def size(self) -> int:
        return int(self.action.shape[0])

    def save(self, path: str | Path) -> None:
        save_npz(path, action=self.action, ret=self.ret,
                 **{"obs." + k.replace("/", "|"): v for k, v in self.obs.items()})

    @staticmethod
    def load(path: str | Path) -> Demos:
        with np.load(path) as z:
            obs = {k[4:].replace("|", "/"): z[k] for k in z.files if k.startswith("obs.")}
            return Demos(obs=obs, action=z["action"], ret=z["ret"])


def explorer_demos(env, trials: int, key: jax.Array, gamma: float, progress: bool = True,
                   policy: str = "explorer"):
    """``Demos`` of the successful ones of ``trials`` look-ahead explorer episodes
    (``explorer_episodes``): every step's observation and action, and the
    discounted (``gamma``) return to the episode's end. Returns (demos, stats
    dict: ``trials``, ``successes``, ``samples``); no samples where none succeeded.
    """
    kept, live, success = explorer_episodes(
        env, trials, key, lambda s, a, n: (s.obs, a, n.reward), progress, policy,
        "explorer demonstrations")
    obs, action, reward = jax.tree.map(lambda *xs: np.stack(xs), *kept)  # (steps, trials, ...)
    ret = returns_to_go(reward, live, gamma)
    mask = live & success[None]
    demos = Demos(obs={k: v[mask] for k, v in obs.items()},
                  action=action[mask].astype(np.int32), ret=ret[mask].astype(np.float32))
    return demos, {"trials": trials, "successes": int(success.sum()), "samples": demos.size}
