"""Data parallelism for stage III: the env batch sharded over ``jax.devices()``.

JAX's own machinery, nothing home-made: a one-axis ``Mesh`` (``AXIS``) over the
devices, the train state placed with ``NamedSharding`` (the environments'
states and episode returns split along their batch axis, everything else:
parameters, optimiser state, normaliser, PRNG key and counters, replicated),
and the one PPO update jitted with those shardings as its outputs. XLA's SPMD
partitioner then runs each device's environments on that device, and the
means of the loss over a minibatch (drawn by a permutation of the whole
rollout, so across devices) become cross-device reductions: the gradients
are averaged over all devices, and the parameters stay replicated. With
``jax_threefry_partitionable`` (JAX's default) random draws do not depend on
the sharding, so a run on D devices follows the one-device run with the same
seed and global batch up to floating-point reassociation
(tests/agents/test_sharding.py, on 2 forced host devices).

Several hosts: call ``initialize`` (``jax.distributed.initialize``) before
anything else touches JAX; ``jax.devices()`` then spans every host's devices
and the same code runs on each process (every process computes the same
initial state from the same seed and keeps its own devices' shards). The
launch commands are in the README. Multi-host runs are not tested here
(one machine).
"""

from __future__ import annotations

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

AXIS = "batch"


def batch_mesh(devices=None) -> Mesh:
    """A one-axis mesh (``AXIS``) over ``devices`` (default: all, every host's)."""
    devices = list(jax.devices() if devices is None else devices)
    if not devices:
        raise ValueError("batch_mesh: no devices")
    return Mesh(np.asarray(devices), (AXIS,))


def check_batch(num_envs: int, minibatch: int, devices: int) -> None:
    """``ValueError`` unless the env batch and the minibatch split evenly over
    ``devices`` (an uneven split would leave devices idle or pad the batch)."""
    if devices < 1:
        raise ValueError(f"devices = {devices} must be >= 1")
    for name, n in (("num_envs", num_envs), ("the minibatch (rollout_steps x num_envs / "
                                             "minibatches)", minibatch)):
        if n % devices:
            raise ValueError(f"PPOConfig {name} = {n} does not split over {devices} devices: "
                             f"use a multiple of {devices}")


def train_state_shardings(ts, mesh: Mesh, num_envs: int):
    """The ``NamedSharding`` of each leaf of a ``TrainState``: the leaves of
    ``env_state`` and ``ep_return`` whose first axis is the env batch
    (``num_envs``) split over ``AXIS``, all others replicated."""
    split = NamedSharding(mesh, PartitionSpec(AXIS))
    whole = NamedSharding(mesh, PartitionSpec())

    def batched(x):
        return split if getattr(x, "ndim", 0) >= 1 and x.shape[0] == num_envs else whole

    out = jax.tree.map(lambda _: whole, ts)
    return out.replace(env_state=jax.tree.map(batched, ts.env_state),
                       ep_return=jax.tree.map(batched, ts.ep_return))


def place(ts, num_envs: int, mesh: Mesh | None = None):
    """``ts`` on the mesh (default: all devices) with ``train_state_shardings``."""
    mesh = batch_mesh() if mesh is None else mesh
    return jax.device_put(ts, train_state_shardings(ts, mesh, num_envs))


def shard_update(update, ts, num_envs: int, mesh: Mesh | None = None):
    """``(jitted update, ts placed on the mesh)``: ``update(ts) -> (ts, metrics)``
    (``ppo.make_update``) jitted so that its train state keeps the shardings
    of ``train_state_shardings`` from call to call (no recompilation) and its
    metrics come back replicated."""
    mesh = batch_mesh() if mesh is None else mesh
    shardings = train_state_shardings(ts, mesh, num_envs)
    whole = NamedSharding(mesh, PartitionSpec())
    jitted = jax.jit(update, out_shardings=(shardings, whole))
    return jitted, jax.device_put(ts, shardings)


def initialize(coordinator: str | None = None, num_processes: int | None = None,
               process_id: int | None = None) -> None:
    """Join a multi-host run: ``jax.distributed.initialize`` with the given
    coordinator (``host:port``), process count and this process's id, or,
    with none given, what JAX reads from the cluster (SLURM, Open MPI,
    Kubernetes, Cloud TPU environment variables). Call it before any other
    JAX call."""
    kw = {k: v for k, v in (("coordinator_address", coordinator),
                            ("num_processes", num_processes), ("process_id", process_id))
          if v is not None}
    jax.distributed.initialize(**kw)
