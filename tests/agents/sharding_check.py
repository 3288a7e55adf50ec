"""Run by tests/agents/test_sharding.py in a fresh process with 2 forced host devices
(``XLA_FLAGS=--xla_force_host_platform_device_count=2``, set before JAX starts): three
PPO updates on the corridor on one device and sharded over both, same seed and global
batch. Prints one JSON line: the largest parameter and metric differences and how the
sharded state was laid out."""

import dataclasses
import json
import sys
from pathlib import Path

import jaxbroncho  # noqa: F401  before jax (hoisted constants)
import jaxbroncho.env  # noqa: F401  before the corridor's brax import (brax's notices)

sys.path.insert(0, str(Path(__file__).parent))
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from corridor import N_BACKBONE, SIZE, Corridor  # noqa: E402

from jaxbroncho.agents import preset, sharding  # noqa: E402
from jaxbroncho.agents.data import Normaliser  # noqa: E402
from jaxbroncho.agents.networks import Agent  # noqa: E402
from jaxbroncho.agents.pipeline import init_params  # noqa: E402
from jaxbroncho.agents.ppo import TrainState, make_optimizer, make_update  # noqa: E402
from jaxbroncho.env.wrappers import CachedAutoReset  # noqa: E402

B, UPDATES = 8, 3
cfg = preset("tiny")
ppo = dataclasses.replace(cfg.ppo, num_envs=B, rollout_steps=8, epochs=2, minibatches=2,
                          lr=1e-3, hidden=32, layers=2, freeze_encoder=True, mask_actions=True)
agent = Agent(cfg.encoder, SIZE, 3 * N_BACKBONE, ppo.hidden, ppo.layers, mask_actions=True)
params = init_params(agent, cfg, jax.random.PRNGKey(0))
wrapper = CachedAutoReset(Corridor())
tx = make_optimizer(ppo, params)
norm = Normaliser(jnp.zeros(3 * N_BACKBONE), jnp.ones(3 * N_BACKBONE))
ts0 = TrainState(params=params, opt_state=tx.init(params),
                 env_state=wrapper.reset(jax.random.split(jax.random.PRNGKey(1), B)),
                 norm=norm, key=jax.random.PRNGKey(2), update=jnp.zeros((), jnp.int32),
                 env_steps=jnp.zeros((), jnp.int32), ep_return=jnp.zeros(B))
update = make_update(agent, wrapper, ppo, tx)


def run(step, ts):
    metrics = []
    for _ in range(UPDATES):
        ts, m = step(ts)
        metrics.append(jax.device_get(m))
    return ts, metrics


one, m_one = run(jax.jit(update), jax.device_put(ts0, jax.devices()[0]))
step, placed = sharding.shard_update(update, ts0, B, sharding.batch_mesh())
two, m_two = run(step, placed)
x = two.env_state.pipeline_state["x"]
leaves = lambda t: [np.asarray(v, np.float64) for v in jax.tree.leaves(t)]  # noqa: E731
print(json.dumps({
    "devices": len(jax.devices()),
    "param_diff": max(float(np.max(np.abs(a - b))) for a, b in
                      zip(leaves(one.params), leaves(two.params), strict=True)),
    "param_scale": max(float(np.max(np.abs(a))) for a in leaves(one.params)),
    "moved": max(float(np.max(np.abs(a - b))) for a, b in
                 zip(leaves(one.params), leaves(ts0.params), strict=True)),
    "metric_diff": max(abs(float(a[k]) - float(b[k])) for a, b in zip(m_one, m_two, strict=True)
                       for k in a),
    "env_equal": all(bool(np.array_equal(a, b)) for a, b in
                     zip(leaves(one.env_state), leaves(two.env_state), strict=True)),
    "env_shards": [list(s.data.shape) for s in x.addressable_shards],
    "env_spec": str(x.sharding.spec),
    "param_replicated": bool(jax.tree.leaves(two.params)[0].sharding.is_fully_replicated),
    "updates": int(two.update),
}))
