"""Stages I and II: the reconstruction training of the state-representation model.

Stage I (Eq. 6, 7): the visual model predicts I_{t+1} from I_{t-2..t} and the
proprioceptive autoencoder reconstructs P_t, both on mean squared error.
Stage II: with stage I frozen, the cross-attention fusion is trained so that
the fused state still reconstructs both. It reads them with stage II's own
two decoders, started as copies of stage I's (``seed_stage2``) and trained
with the fusion: stage I's decoders, frozen, read r_image's and r_proprio's
latent spaces, which one fused vector cannot both be (their fused image
reconstruction was worse than the mean image). Concat and sum have no
parameters, and the single-modality ablations no fusion, so their stage II
is empty.

``fit`` is one Adam loop over a ``Dataset`` with the parameters outside the
trained group frozen (``optax.multi_transform``); one jitted step per run.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
import optax

from jaxbroncho.agents.data import Dataset, Normaliser
from jaxbroncho.agents.networks import Agent, frames_to_float


def labels(params, trained: Callable[[tuple[str, ...]], bool]):
    """'train' / 'frozen' per leaf, by its path of dict keys."""
    def label(path, _):
        names = tuple(getattr(p, "key", str(p)) for p in path)
        return "train" if trained(names) else "frozen"

    return jax.tree_util.tree_map_with_path(label, params)


def stage1_trained(names) -> bool:
    return "encoder" in names and ("visual" in names or "proprio" in names)


STAGE2_MODULES = ("fusion", "fused_image", "fused_proprio")


def stage2_trained(names) -> bool:
    return "encoder" in names and any(m in names for m in STAGE2_MODULES)


def seed_stage2(params):
    """``params`` with stage II's decoders set to copies of stage I's (the image
    decoder, and the proprioceptive autoencoder's decoder layers)."""
    enc = dict(params["params"]["encoder"])
    enc["fused_image"] = enc["visual"]["decoder"]
    enc["fused_proprio"] = {k: v for k, v in enc["proprio"].items() if k.startswith("dec")}
    return {**params, "params": {**params["params"], "encoder": enc}}


def has_stage2(agent: Agent) -> bool:
    c = agent.cfg
    return c.modality == "both" and c.fusion == "cross_attention"


def _mse(a, b):
    return jnp.mean((a - b) ** 2)


def stage1_loss(agent: Agent, params, norm: Normaliser, batch) -> tuple[jax.Array, dict]:
    """Eq. 6 + Eq. 7 on a batch (frames, next_frame, proprio); () float and the parts."""
    frames, nxt, prop = batch
    p = norm(prop)
    img, rec = agent.apply(params, frames, p, method=Agent.stage1)
    parts = {}
    if img is not None:
        parts["image_mse"] = _mse(img, frames_to_float(nxt))
    if rec is not None:
        parts["proprio_mse"] = _mse(rec, p)
    return sum(parts.values()), parts


def stage2_loss(agent: Agent, params, norm: Normaliser, batch) -> tuple[jax.Array, dict]:
    """Both reconstructions from the fused state."""
    frames, nxt, prop = batch
    p = norm(prop)
    img, rec, _ = agent.apply(params, frames, p, method=Agent.stage2)
    parts = {"image_mse": _mse(img, frames_to_float(nxt)), "proprio_mse": _mse(rec, p)}
    return parts["image_mse"] + parts["proprio_mse"], parts


def fit(agent: Agent, params, norm: Normaliser, data: Dataset, loss_fn, trained, epochs: int,
        batch: int, lr: float, key: jax.Array, desc: str = "stage",
        progress: bool = True) -> tuple[dict, list[dict]]:
    """Adam on ``loss_fn`` over ``epochs`` shuffled passes; only ``trained`` leaves move.

    Returns (params, one dict of mean losses per epoch).
    """
    from tqdm import tqdm

    tx = optax.multi_transform({"train": optax.adam(lr), "frozen": optax.set_to_zero()},
                               labels(params, trained))
    opt = tx.init(params)

    @jax.jit
    def step(params, opt, mb):
        (loss, parts), g = jax.value_and_grad(
            lambda q: loss_fn(agent, q, norm, mb), has_aux=True)(params)
        upd, opt = tx.update(g, opt, params)
        return optax.apply_updates(params, upd), opt, parts

    n = data.size
    per_epoch = max(1, n // batch)
    history = []
    bar = tqdm(total=epochs * per_epoch, desc=desc, disable=not progress, leave=False)
    for _ in range(epochs):
        key, k = jax.random.split(key)
        order = np.asarray(jax.random.permutation(k, n))
        sums: dict[str, float] = {}
        for i in range(per_epoch):
            idx = order[i * batch:(i + 1) * batch]
            mb = (data.frames[idx], data.next_frame[idx], data.proprio[idx])
            params, opt, parts = step(params, opt, mb)
            for name, v in parts.items():
                sums[name] = sums.get(name, 0.0) + float(v)
            bar.update(1)
            bar.set_postfix({k: f"{v / (i + 1):.4f}" for k, v in sums.items()})
        history.append({k: v / per_epoch for k, v in sums.items()})
    bar.close()
    return params, history


def evaluate_loss(agent: Agent, params, norm: Normaliser, data: Dataset, loss_fn,
                  batch: int = 256) -> dict:
    """Mean loss parts over ``data`` (no update)."""
    f = jax.jit(lambda q, mb: loss_fn(agent, q, norm, mb)[1])
    sums: dict[str, float] = {}
    count = 0
    for i in range(0, data.size, batch):
        mb = (data.frames[i:i + batch], data.next_frame[i:i + batch], data.proprio[i:i + batch])
        m = mb[0].shape[0]
        for k, v in f(params, mb).items():
            sums[k] = sums.get(k, 0.0) + float(v) * m
        count += m
    return {k: v / count for k, v in sums.items()}
