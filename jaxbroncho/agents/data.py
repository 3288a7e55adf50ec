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
    def fit(proprio: np.ndarray) -> Normaliser:
        """From samples (N, 3 n); std floored at 1e-3 (a coordinate that never moves)."""
        p = np.asarray(proprio, np.float64)
        return Normaliser(mean=jnp.asarray(p.mean(0), jnp.float32),
                          std=jnp.asarray(np.maximum(p.std(0), 1e-3), jnp.float32))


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
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp.npz")
        np.savez_compressed(tmp, frames=self.frames, next_frame=self.next_frame,
                            proprio=self.proprio)
        tmp.replace(path)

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


def explorer_starts(env, trials: int, key: jax.Array, progress: bool = True,
                    policy: str = "explorer"):
    """Start states for a restart curriculum: the states along ``trials`` episodes
    of the scripted look-ahead explorer (``env.explorer.lookahead_action``, the
    reference path's privileged information, no replanning; or another
    ``env.rollout.make_policy`` name), run side by side from resets drawn with
    ``key``.

    Every state an episode passes through before it ends is kept, restarted
    (``env.restart``: robot and frames kept, counters fresh, ``restarted`` set);
    only the successful episodes' where any succeeded. Returns (states, a
    batched env ``State`` (N, ...) on the host; stats dict: ``trials``,
    ``successes``, ``states``).
    """
    from tqdm import tqdm

    from jaxbroncho.env.rollout import make_policy, policy_step

    if trials < 1:
        raise ValueError(f"explorer_starts: trials = {trials} must be at least 1")
    k_reset, k_run = jax.random.split(key)
    state = jax.jit(jax.vmap(env.reset))(jax.random.split(k_reset, trials))
    step = policy_step(env, make_policy(env, policy))
    restart = jax.jit(jax.vmap(env.restart))
    kept, rows = [], []
    bar = tqdm(total=env.config.max_actions, desc="explorer starts", disable=not progress,
               leave=False)
    for _ in range(env.config.max_actions):
        live = np.asarray(state.done == 0)
        if not live.any():
            break
        kept.append(jax.device_get(restart(state)))
        rows.append(live)
        k_run, k = jax.random.split(k_run)
        state, _ = step(state, jax.random.split(k, trials))
        bar.update(1)
    bar.close()
    success = np.asarray(state.metrics["episode/success"]) > 0
    use = success if success.any() else np.ones(trials, bool)
    mask = np.stack(rows) & use[None]  # (steps, trials)
    states = jax.tree.map(lambda *xs: np.stack(xs)[mask], *kept)
    return states, {"trials": trials, "successes": int(success.sum()),
                    "states": int(mask.sum())}
