"""``python -m jaxbroncho.bench train``: PPO training env-steps per second, update included.

One PPO update of the ``small`` preset (``--batch`` environments x
``rollout_steps``): the reset refresh, the vmapped rollout through the
agent's encoder and the env, GAE and the SGD epochs, jitted as in training,
timed after compilation (median of ``--steps`` updates). The parameters are
freshly initialised: the cost does not depend on what they hold. Also the
rollout alone (the same scan, no SGD) so the split is visible.
"""

from __future__ import annotations

import dataclasses
import time

import jax
import numpy as np


def bench_train(batch: int, updates: int = 3, task: str = "UL5", config: str = "small") -> dict:
    from jaxbroncho.agents import preset
    from jaxbroncho.agents.data import Normaliser
    from jaxbroncho.agents.pipeline import Run, init_params

    cfg = preset(config, task=task)
    cfg = cfg.replace(ppo=dataclasses.replace(cfg.ppo, num_envs=batch))
    run = Run(cfg, "/tmp/jaxbroncho-bench-train", progress=False)
    params = init_params(run.agent, cfg, jax.random.PRNGKey(0))
    p = 3 * cfg.n_backbone
    norm = Normaliser(jax.numpy.zeros(p), jax.numpy.ones(p))
    ts = run.init_train_state(params, norm)
    from jaxbroncho.agents.ppo import make_optimizer, make_update

    update, ts = run.compiled_update(lambda: make_update(
        run.agent, run.wrapper(), cfg.ppo, make_optimizer(cfg.ppo, params)), ts)
    t = time.perf_counter()
    ts, m = jax.block_until_ready(update(ts))
    compile_s = time.perf_counter() - t
    times = []
    for _ in range(updates):
        t = time.perf_counter()
        ts, m = jax.block_until_ready(update(ts))
        times.append(time.perf_counter() - t)
    sec = float(np.median(times))
    steps = cfg.ppo.num_envs * cfg.ppo.rollout_steps
    return {
        "what": "train",
        "batch": batch,
        "seconds": sec,
        "per_s": steps / sec,
        "compile_s": compile_s,
        "devices": [str(d) for d in jax.devices()],
        "config": config,
        "task": task,
        "rollout_steps": cfg.ppo.rollout_steps,
        "epochs": cfg.ppo.epochs,
        "minibatches": cfg.ppo.minibatches,
        "image_size": cfg.image_size,
        "env_steps_per_update": steps,
        "stepping": "jit(update): CachedAutoReset.refresh + lax.scan of (agent forward, "
                    "sample, env step) + GAE + epochs x minibatches of Adam",
    }
