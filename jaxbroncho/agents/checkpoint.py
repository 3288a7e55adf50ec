"""Checkpoints of a training run: orbax ``CheckpointManager`` under ``LOGDIR/checkpoints``.

Each step holds the whole ``TrainState`` (params, optimiser state,
normaliser, env states, counters, PRNG key) as ``state`` and the run's
``TrainConfig`` as ``config`` (JSON), so ``--resume`` can refuse a folder of
another config before building anything, and a restored run continues with
bit-identical results. Orbax writes each step to a temporary folder and
renames it when complete, so a run killed while saving leaves the previous
checkpoint intact.
"""

from __future__ import annotations

from pathlib import Path

import jax
import orbax.checkpoint as ocp

from jaxbroncho.agents.config import TrainConfig, from_dict


def manager(logdir: str | Path, keep: int = 3) -> ocp.CheckpointManager:
    path = Path(logdir).absolute() / "checkpoints"
    opts = ocp.CheckpointManagerOptions(max_to_keep=keep, create=True)
    return ocp.CheckpointManager(path, options=opts, item_names=("state", "config"))


def save(mgr: ocp.CheckpointManager, step: int, state, config: TrainConfig) -> None:
    mgr.save(step, args=ocp.args.Composite(state=ocp.args.StandardSave(state),
                                           config=ocp.args.JsonSave(config.to_dict())))
    mgr.wait_until_finished()


def saved_config(logdir: str | Path) -> tuple[TrainConfig, int]:
    """(config, latest step) of the checkpoints under ``logdir``; ``ValueError`` if none."""
    path = Path(logdir).absolute() / "checkpoints"
    if not path.is_dir():
        raise ValueError(f"{logdir}: no checkpoints folder (expected {path})")
    mgr = manager(logdir)
    step = mgr.latest_step()
    if step is None:
        raise ValueError(f"{logdir}: the checkpoints folder holds no checkpoint")
    d = mgr.restore(step, args=ocp.args.Composite(config=ocp.args.JsonRestore()))["config"]
    return from_dict(d), step


def restore(mgr: ocp.CheckpointManager, step: int, template):
    """The ``state`` of ``step``, with the structure, shapes and dtypes of ``template``."""
    abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, template)
    out = mgr.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract)))
    return out["state"]


def restore_agent(mgr: ocp.CheckpointManager, step: int, params, norm):
    """(params, normaliser, env steps) of ``step``, given templates of the first two.

    Only these three are read out of the saved ``TrainState``: its other parts
    (env states, optimiser state) may have another structure than today's
    (an env state field added since the run), which does not concern a policy.
    A checkpoint whose parameters do not match ``params``' structure or shapes
    raises ``ValueError``.
    """
    raw = mgr.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore()))["state"]
    want = {"params": params, "norm": {"mean": norm.mean, "std": norm.std}}
    got = {"params": raw["params"], "norm": dict(raw["norm"])}
    if jax.tree.structure(want) != jax.tree.structure(got):
        raise ValueError(f"checkpoint {step}: its parameters do not have this agent's structure")

    def cast(t, x):
        if tuple(t.shape) != tuple(x.shape):
            raise ValueError(f"checkpoint {step}: a parameter of shape {tuple(x.shape)} where "
                             f"this agent has {tuple(t.shape)}")
        return jax.numpy.asarray(x, t.dtype)

    out = jax.tree.map(cast, want, got)
    return out["params"], type(norm)(**out["norm"]), int(raw["env_steps"])

