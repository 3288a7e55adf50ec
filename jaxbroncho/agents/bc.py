"""An optional behaviour-cloning warm start of the actor and critic (not the paper's).

The paper's agent learns from the reward alone, and so does the default
pipeline. This option (``PPOConfig.bc_trials > 0``, ``--bc-warm-start N``)
first runs N episodes of the scripted look-ahead explorer
(``data.explorer_demos``: the reference path's privileged information) and
fits the heads to the steps of the successful ones, before PPO starts:

  L = CE(pi(.|s), a_explorer) + c1 * 0.5 (V(s) - G)^2

with the action mask applied to the logits as in PPO, and G the discounted
return from the step to the episode's end, so that the critic starts near the
values of a good policy and its first advantages do not tear the cloned
policy apart. The encoder is not trained here: its states s are computed
once. With ``PPOConfig.bc_weight`` (``--bc-weight``) the imitation goes on
during PPO, as in DAPG (Rajeswaran et al. 2018): the demonstrations'
cross-entropy, at a weight that decays per update, joins the PPO loss
(``ppo.make_update(demos=...)``, from the same ``demo_arrays``). Results of
runs with either are reported apart from the default's.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax

from jaxbroncho.agents.data import Demos, Normaliser
from jaxbroncho.agents.networks import Agent
from jaxbroncho.agents.ppo import (
    action_mask,
    encode_apply,
    heads_apply,
    masked,
    masked_cross_entropy,
)
from jaxbroncho.agents.pretrain import labels


def head_states(agent: Agent, params, norm: Normaliser, obs: dict, chunk: int = 256):
    """(N, state_size + head_extras) float32: the heads' inputs of N observations
    (host arrays), computed ``chunk`` at a time (one compiled size; the last
    chunk is padded)."""
    enc = jax.jit(lambda p, n, o: encode_apply(agent, p, n, o))
    n = next(iter(obs.values())).shape[0]
    out = []
    for i in range(0, n, chunk):
        part = {k: v[i:i + chunk] for k, v in obs.items()}
        m = next(iter(part.values())).shape[0]
        if m < chunk:
            part = {k: np.concatenate([v, np.repeat(v[-1:], chunk - m, 0)]) for k, v in
                    part.items()}
        out.append(np.asarray(enc(params, norm, part))[:m])
    return np.concatenate(out)


def demo_arrays(agent: Agent, params, norm: Normaliser, demos: Demos) -> dict:
    """The demonstrations as the fit (``fit_heads``) and PPO's demonstration term
    (``ppo.make_update(demos=...)``) read them: device arrays ``state`` (M, D)
    head inputs, ``action`` (M,), ``ret`` (M,) and, if the agent masks, ``mask``
    (M, 12), over the M steps whose demonstrated action the mask allows (a
    clipped or blocked no-op the policy could not take is left out), and
    ``dropped``, how many were left out. The encoder is not trained on them, so
    the states are computed once."""
    if demos.size == 0:
        raise ValueError("behaviour cloning: no demonstrations (no explorer episode "
                         "succeeded); use more --bc-warm-start trials")
    data = {"state": head_states(agent, params, norm, demos.obs),
            "action": demos.action, "ret": demos.ret}
    mask = action_mask(agent, demos.obs)
    ok = np.ones(demos.size, bool)
    if mask is not None:
        mask = np.asarray(mask, bool)
        ok = mask[np.arange(demos.size), demos.action]
        data = {k: v[ok] for k, v in data.items()}
        data["mask"] = mask[ok]
    if data["action"].shape[0] == 0:
        raise ValueError("behaviour cloning: every demonstrated action is masked")
    return {**{k: jnp.asarray(v) for k, v in data.items()}, "dropped": int((~ok).sum())}


def bc_loss(agent: Agent, params, batch: dict, c1: float):
    """(() loss, parts) of one minibatch: ``state`` (M, D), ``mask`` (M, 12) bool or
    absent, ``action`` (M,) int, ``ret`` (M,) float."""
    logits, value = heads_apply(agent, params, batch["state"])
    logits = masked(logits, batch.get("mask"))
    ce = masked_cross_entropy(logits, None, batch["action"])
    vloss = 0.5 * jnp.mean((value - batch["ret"]) ** 2)
    acc = jnp.mean((jnp.argmax(logits, -1) == batch["action"]).astype(jnp.float32))
    return ce + c1 * vloss, {"ce": ce, "value_loss": vloss, "accuracy": acc}


def fit_heads(agent: Agent, params, demos: dict, epochs: int, batch: int, lr: float,
              c1: float, key: jax.Array, progress: bool = True):
    """Behaviour cloning of the demonstrations ``demos`` (``demo_arrays``) into the
    actor (and the critic onto their returns); the encoder's weights are left as
    they are.

    Returns (params, stats: ``samples``, ``dropped``, and ``ce``, ``accuracy``
    and ``value_loss`` over all the samples before (``*_before``) and after the
    fit).
    """
    from tqdm import tqdm

    data = {k: v for k, v in demos.items() if k != "dropped"}
    n = data["action"].shape[0]
    mb = min(batch, n)
    steps = n // mb
    tx = optax.multi_transform({"train": optax.adam(lr, eps=1e-5), "frozen": optax.set_to_zero()},
                               labels(params, lambda names: "encoder" not in names))
    opt = tx.init(params)

    @jax.jit
    def evaluate(params, data):
        return bc_loss(agent, params, data, c1)[1]

    @jax.jit
    def epoch(params, opt, data, k):
        perm = jax.random.permutation(k, n)[: steps * mb]
        mbs = jax.tree.map(lambda x: x[perm].reshape((steps, mb) + x.shape[1:]), data)

        def step(carry, b):
            params, opt = carry
            g = jax.grad(lambda p: bc_loss(agent, p, b, c1)[0])(params)
            upd, opt = tx.update(g, opt, params)
            return (optax.apply_updates(params, upd), opt), None

        (params, opt), _ = jax.lax.scan(step, (params, opt), mbs)
        return params, opt

    before = {f"{k}_before": float(v) for k, v in evaluate(params, data).items()}
    for k in tqdm(jax.random.split(key, epochs), desc="behaviour cloning",
                  disable=not progress, leave=False):
        params, opt = epoch(params, opt, data, k)
    after = {k: float(v) for k, v in evaluate(params, data).items()}
    return params, {"samples": int(n), "dropped": demos["dropped"], **before, **after}
