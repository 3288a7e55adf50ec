"""Env-steps per second of the full environment (``python -m jaxbroncho.bench env``).

A full step is the physics solve, one new 64x64 frame and the reward, under
uniformly random actions, for ``batch`` environments in one ``jit(vmap(step))``
call, timed after compilation.
"""

from __future__ import annotations

import os
import time

import jax
import jax.numpy as jnp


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
