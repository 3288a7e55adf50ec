"""Env-steps per second of the full environment (``python -m jaxbroncho.bench env``).

A full step is the physics solve, one new 64x64 frame and the reward, under
uniformly random actions, for ``batch`` environments in one ``jit(vmap(step))``
call, timed after compilation. ``bench_autoreset`` (``bench env
--autoreset``) times what the training auto-reset adds to that step.
"""

from __future__ import annotations

import os
import time

import jax
import jax.numpy as jnp
import numpy as np


def bench_env(batch: int, steps: int = 5, case: str = "default", task: str = "UL5") -> dict:
    from jaxbroncho.env import BronchoEnv, EnvConfig

    env = BronchoEnv(EnvConfig(case=case, task=task))
    reset = jax.jit(jax.vmap(env.reset))
    step = jax.jit(jax.vmap(env.step))
    key = jax.random.PRNGKey(0)
    state = jax.block_until_ready(reset(jax.random.split(key, batch)))
    acts = jax.random.randint(jax.random.PRNGKey(1), (steps + 1, batch), 0, env.action_size)
    t = time.perf_counter()
    state = jax.block_until_ready(step(state, acts[0]))
    compile_s = time.perf_counter() - t
    t = time.perf_counter()
    for i in range(1, steps + 1):
        state = step(state, acts[i])
    jax.block_until_ready(state)
    seconds = time.perf_counter() - t
    return {
        "what": "env",
        "batch": batch,
        "seconds": seconds,
        "per_s": batch * steps / seconds,
        "compile_s": compile_s,
        "devices": [str(d) for d in jax.devices()],
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "steps": steps,
        "image": [env.camera.height, env.camera.width],
        "converged_fraction": float(jnp.mean(state.metrics["step/converged"])),
        "stepping": "jit(vmap(env.step)): physics solve + one frame + reward per env step",
    }


def _timed(fn, *args) -> float:
    t = time.perf_counter()
    jax.block_until_ready(fn(*args))
    return time.perf_counter() - t


def bench_autoreset(batch: int, steps: int = 5, rollout: int = 32, case: str = "default",
                    task: str = "UL5") -> dict:
    """Per-step cost of the auto-reset wrappers against the plain batched step.

    Times, after compiling each: ``jit(vmap(env.step))`` (plain),
    ``CachedAutoReset.step`` and ``CachedAutoReset.refresh`` (one batched reset
    of all ``batch`` environments), and ``ResampleAutoReset.step``, each called
    ``steps`` times, interleaved so that the shared machine's drift hits them
    alike, and reports the median call of each. The cached wrapper's
    overhead per step, for a ``rollout``-step rollout with one refresh, is
    ``(cached_step - plain_step + refresh / rollout) / plain_step``.

    ``seconds`` and ``per_s`` are the cached wrapper's: ``steps`` steps plus
    ``steps / rollout`` refreshes, and env steps per second at that rate.
    """
    from jaxbroncho.env import BronchoEnv, EnvConfig
    from jaxbroncho.env.wrappers import CACHED_INFO_KEYS, CachedAutoReset, ResampleAutoReset

    if rollout < 1:
        raise ValueError(f"rollout must be >= 1, got {rollout}")
    env = BronchoEnv(EnvConfig(case=case, task=task))
    cached_env, resample_env = CachedAutoReset(env), ResampleAutoReset(env)
    plain = jax.jit(jax.vmap(env.step))
    cached = jax.jit(cached_env.step)
    refresh = jax.jit(cached_env.refresh)
    resample = jax.jit(resample_env.step)
    k_reset, k_acts, k_refresh = jax.random.split(jax.random.PRNGKey(0), 3)
    t = time.perf_counter()
    state = jax.block_until_ready(jax.jit(cached_env.reset)(jax.random.split(k_reset, batch)))
    reset_compile_s = time.perf_counter() - t
    # The plain step gets the same episodes without the wrapper's entries, and
    # ResampleAutoReset its own key per environment.
    bare = state.replace(info={k: v for k, v in state.info.items() if k not in CACHED_INFO_KEYS})
    resampled = bare.replace(info={**bare.info, "reset_rng": jax.random.split(k_reset, batch),
                                   "final_obs": bare.obs, "final_metrics": bare.metrics})
    acts = jax.random.randint(k_acts, (steps + 1, batch), 0, env.action_size)
    refresh_keys = jax.random.split(k_refresh, steps + 1)
    compile_s = {}
    for name, fn, args in (("plain", plain, (bare, acts[0])), ("cached", cached, (state, acts[0])),
                           ("refresh", refresh, (state, refresh_keys[0])),
                           ("resample", resample, (resampled, acts[0]))):
        compile_s[name] = _timed(fn, *args)
    times = {"plain": [], "cached": [], "refresh": [], "resample": []}
    for i in range(1, steps + 1):
        # Each carries its own episodes on; refresh re-draws the cached
        # state's stored first states, as the trainer would before a rollout.
        t = time.perf_counter()
        bare = jax.block_until_ready(plain(bare, acts[i]))
        times["plain"].append(time.perf_counter() - t)
        t = time.perf_counter()
        state = jax.block_until_ready(cached(state, acts[i]))
        times["cached"].append(time.perf_counter() - t)
        t = time.perf_counter()
        state = jax.block_until_ready(refresh(state, refresh_keys[i]))
        times["refresh"].append(time.perf_counter() - t)
        t = time.perf_counter()
        resampled = jax.block_until_ready(resample(resampled, acts[i]))
        times["resample"].append(time.perf_counter() - t)
    med = {k: float(np.median(v)) for k, v in times.items()}
    per_step = med["cached"] + med["refresh"] / rollout
    return {
        "what": "env",
        "batch": batch,
        "seconds": steps * per_step,
        "per_s": batch / per_step,
        "compile_s": sum(compile_s.values()) + reset_compile_s,
        "devices": [str(d) for d in jax.devices()],
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "steps": steps,
        "image": [env.camera.height, env.camera.width],
        "autoreset": "CachedAutoReset",
        "rollout": rollout,
        "plain_step_s": med["plain"],
        "cached_step_s": med["cached"],
        "refresh_s": med["refresh"],
        "resample_step_s": med["resample"],
        "refresh_in_steps": med["refresh"] / med["plain"],
        "cached_step_overhead_pct": 100.0 * (med["cached"] / med["plain"] - 1.0),
        "overhead_per_step_pct": 100.0 * (per_step / med["plain"] - 1.0),
        "resample_overhead_per_step_pct": 100.0 * (med["resample"] / med["plain"] - 1.0),
        "compile_s_each": {**compile_s, "reset": reset_compile_s},
        "stepping": "median call of each, interleaved: jit(vmap(env.step)); "
                    "jit(CachedAutoReset.step), + jit(CachedAutoReset.refresh) / rollout; "
                    "jit(ResampleAutoReset.step)",
    }
