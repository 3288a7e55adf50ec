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
