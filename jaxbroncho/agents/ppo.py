"""Stage III: PPO with a categorical policy, fine-tuning the stage I/II encoder.

PureJaxRL style: ``make_update`` returns one pure function
``update(TrainState) -> (TrainState, metrics)`` holding the vmapped rollout
(``lax.scan`` over ``rollout_steps`` env steps), GAE and ``epochs`` x
``minibatches`` of SGD (``lax.scan``); the trainer jits it once. From Brax's
PPO: GAE that separates termination from truncation (a truncated episode,
the time limit or a numerical failure, bootstraps from V of its last
observation) and one loss function written for one batch.

The loss (paper Eq. 10-12), to be minimised:
  L = -mean(min(rho A, clip(rho, 1 - eps, 1 + eps) A))
      + c1 * 0.5 mean((V - V_target)^2) - c2 * mean(H(pi(.|s)))
with rho = pi(a|s) / pi_old(a|s), A the GAE advantages normalised over the
minibatch and V_target = A_raw + V_old (the lambda-return).

Parameters are grouped for optax: the encoder (its own learning rate, or
frozen: the paper's transfer mode) and the actor-critic heads; the gradient
is clipped by its global norm first.
"""

from __future__ import annotations

from typing import Any

import chex
import jax
import jax.numpy as jnp
import optax
from flax import struct

from jaxbroncho.agents.config import PPOConfig
from jaxbroncho.agents.data import Normaliser
from jaxbroncho.agents.networks import Agent
from jaxbroncho.agents.pretrain import labels


@struct.dataclass
class TrainState:
    """Everything a PPO run carries from one update to the next (checkpointed whole).

    params: the agent's variables; opt_state: optax state; env_state: the
    batched env state (num_envs, ...); norm: the proprio normaliser; key: ()
    PRNG key; update: () int32 updates done; env_steps: () int32;
    ep_return: (num_envs,) float, return of each env's running episode.
    """

    params: Any
    opt_state: Any
    env_state: Any
    norm: Normaliser
    key: jax.Array
    update: jax.Array
    env_steps: jax.Array
    ep_return: jax.Array


def make_optimizer(cfg: PPOConfig, params) -> optax.GradientTransformation:
    """Global-norm clip, then Adam per group ('encoder' at ``encoder_lr`` or frozen)."""
    enc = optax.set_to_zero() if cfg.encoder_frozen else optax.adam(
        cfg.encoder_lr, eps=1e-5)
    groups = optax.multi_transform(
        {"train": optax.adam(cfg.lr, eps=1e-5), "frozen": enc},
        labels(params, lambda names: "encoder" not in names))
    return optax.chain(optax.clip_by_global_norm(cfg.max_grad_norm), groups)


# The logit of a masked action: its probability underflows to exactly 0, and
# 0 * log p stays finite in the entropy (-inf would give NaN).
MASKED_LOGIT = -1e9


def action_mask(agent: Agent, obs: dict):
    """(B, 12) bool of the actions the policy may take, or None for all: the
    observation's ``action_mask`` (actions not spent at a limit) when the
    agent masks (``Agent.mask_actions``) and the env gives one."""
    return obs["action_mask"] if agent.mask_actions and "action_mask" in obs else None


def masked(logits, mask):
    """``logits`` (B, 12) with the actions where ``mask`` (B, 12) is False at
    ``MASKED_LOGIT`` (probability 0); unchanged for ``mask=None``."""
    return logits if mask is None else jnp.where(mask, logits, MASKED_LOGIT)


def policy_apply(agent: Agent, params, norm: Normaliser, obs: dict):
    """(logits (B, 12), value (B,)) of a batched observation dict; the logits
    of masked actions (``action_mask``) at ``MASKED_LOGIT``."""
    logits, value = heads_apply(agent, params, encode_apply(agent, params, norm, obs))
    return masked(logits, action_mask(agent, obs)), value


# Bound on the normalised backbone the heads read: a coordinate that hardly moved
# in the stage I data (std floored at 1e-3) must not blow up their input.
EXTRA_CLIP = 10.0


def head_inputs(agent: Agent, norm: Normaliser, obs: dict, s):
    """What the actor and critic read: s (B, state_size), with ``agent.head_extras``
    the normalised backbone (B, 3 n; clipped to +-``EXTRA_CLIP``) and the scaled
    actuation (B, 6; obs ``actuation``) after it."""
    if not agent.head_extras:
        return s
    extra = [jnp.clip(norm(obs["proprio"]), -EXTRA_CLIP, EXTRA_CLIP), obs["actuation"]]
    out = jnp.concatenate([s, *extra], axis=-1)
    chex.assert_shape(out, (s.shape[0], s.shape[1] + agent.head_extras))
    return out


def encode_apply(agent: Agent, params, norm: Normaliser, obs: dict):
    """The actor's and critic's inputs (B, state_size + head_extras) of a batched
    observation dict: the encoder's states s, then ``head_inputs``' extras."""
    frames, proprio = obs["pixels/frames"], obs["proprio"]
    size = agent.image_size
    chex.assert_shape(frames, (None, 3, size, size, 3))
    chex.assert_shape(proprio, (frames.shape[0], agent.proprio_size))
    s = agent.apply(params, obs["pixels/frames"], norm(obs["proprio"]), method=Agent.encode)
    return head_inputs(agent, norm, obs, s)


def heads_apply(agent: Agent, params, s):
    """(logits (B, 12), value (B,)) of head inputs s (B, state_size + head_extras)."""
    return agent.apply(params, s, method=Agent.heads)


def gae(reward, value, done, truncation, v_final, last_value, gamma, lam):
    """Generalised advantage estimation over a rollout (time-major).

    Args:
      reward, value, done, truncation, v_final: (T, B); ``done`` ends an
        episode after step t; where ``truncation`` also holds it was cut, not
        terminated, and bootstraps from ``v_final`` = V(its last observation).
      last_value: (B,) V of the observation after the rollout.
    Returns:
      (advantages (T, B), value targets (T, B)).
    """
    next_value = jnp.concatenate([value[1:], last_value[None]], axis=0)
    boot = jnp.where(done > 0, truncation * v_final, next_value)
    delta = reward + gamma * boot - value

    def back(acc, x):
        d, dn = x
        acc = d + gamma * lam * (1.0 - dn) * acc
        return acc, acc

    _, adv = jax.lax.scan(back, jnp.zeros_like(last_value), (delta, done), reverse=True)
    return adv, adv + value


def ppo_loss(agent: Agent, params, norm: Normaliser, batch: dict, cfg: PPOConfig):
    """The PPO loss of one minibatch; (() loss, parts dict).

    batch: obs (dict of (M, ...)) or, for a frozen encoder, state (M, state_size +
    head_extras) (the rollout's head inputs) and, if the agent masks, mask (M, 12) bool;
    action (M,) int, logp (M,) old log-probs, adv (M,) raw advantages, target
    (M,) value targets.
    """
    if "state" in batch:  # a frozen encoder's states, stored by the rollout
        logits, value = heads_apply(agent, params, batch["state"])
        logits = masked(logits, batch.get("mask"))
    else:
        logits, value = policy_apply(agent, params, norm, batch["obs"])
    logp_all = jax.nn.log_softmax(logits)
    logp = jnp.take_along_axis(logp_all, batch["action"][:, None], axis=1)[:, 0]
    adv = batch["adv"]
    adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    ratio = jnp.exp(logp - batch["logp"])
    clipped = jnp.clip(ratio, 1.0 - cfg.clip, 1.0 + cfg.clip)
    policy = -jnp.mean(jnp.minimum(ratio * adv, clipped * adv))
    value_loss = 0.5 * jnp.mean((value - batch["target"]) ** 2)
    entropy = jnp.mean(-jnp.sum(jnp.exp(logp_all) * logp_all, axis=-1))
    total = policy + cfg.c1 * value_loss - cfg.c2 * entropy
    approx_kl = jnp.mean(batch["logp"] - logp)
    clip_frac = jnp.mean((jnp.abs(ratio - 1.0) > cfg.clip).astype(jnp.float32))
    return total, {"loss/policy": policy, "loss/value": value_loss, "loss/entropy": entropy,
                   "loss/approx_kl": approx_kl, "loss/clip_frac": clip_frac}


def masked_cross_entropy(logits, mask, action):
    """() mean cross-entropy of ``action`` (M,) int under ``logits`` (M, 12), the
    actions where ``mask`` (M, 12) bool (or None) is False left out."""
    logp = jax.nn.log_softmax(masked(logits, mask))
    return -jnp.mean(jnp.take_along_axis(logp, action[:, None], axis=1))


def demo_loss(agent: Agent, params, demos: dict, idx):
    """() mean cross-entropy of the policy on the demonstrations ``idx`` (M,) of
    ``demos`` (``state`` (N, D) head inputs, ``action`` (N,), ``mask`` (N, 12))."""
    logits, _ = heads_apply(agent, params, demos["state"][idx])
    return masked_cross_entropy(logits, demos["mask"][idx] if "mask" in demos else None,
                                demos["action"][idx])


def make_update(agent: Agent, wrapper, cfg: PPOConfig, tx: optax.GradientTransformation,
                sources=None, demos=None):
    """The pure update function: refresh the resets, roll out, GAE, SGD.

    ``wrapper`` is the batched auto-reset env (``env.wrappers.CachedAutoReset``:
    ``step(state, action (B,))``, ``refresh(state, key)`` and, with
    ``cfg.restart_share``, ``restart_spread(state, key, count, sources)``);
    ``sources``: the batched states restarts copy (``data.explorer_starts``),
    or None for the running episodes. ``demos``: for ``cfg.bc_weight``, the
    demonstrations' head inputs (dict of ``state``, ``action``, ``mask``).
    Returns ``update(ts) -> (ts, metrics)`` with per-update scalars: the
    mean loss parts, ``rollout/reward`` (mean per step), and over the episodes
    from a reset that ended in this rollout ``episodes``, ``success`` (count),
    ``return_sum``, ``length_sum`` and ``generation_sum`` (the path branch
    reached; so that means can be pooled); over the restarted ones
    ``restart_episodes`` and ``restart_success``.
    """
    T, B = cfg.rollout_steps, cfg.num_envs
    n_mb = cfg.minibatches
    # A frozen encoder gives the same states in every epoch: the rollout keeps
    # them (B x state_size floats a step, not the frames) and the SGD runs
    # the actor and critic alone, with no CNN forward or backward.
    frozen = cfg.encoder_frozen
    restarts = round(cfg.restart_share * B)

    def rollout_step(carry, _):
        params, norm, es, key, ep_ret = carry
        key, k_act = jax.random.split(key)
        s = encode_apply(agent, params, norm, es.obs)
        logits, value = heads_apply(agent, params, s)
        mask = action_mask(agent, es.obs)
        logits = masked(logits, mask)
        action = jax.random.categorical(k_act, logits)
        logp = jnp.take_along_axis(jax.nn.log_softmax(logits), action[:, None], axis=1)[:, 0]
        nxt = wrapper.step(es, action)
        done, trunc = nxt.done, nxt.info["truncation"]
        cut = done * trunc
        v_final = jax.lax.cond(
            jnp.any(cut > 0),
            lambda: policy_apply(agent, params, norm, nxt.info["final_obs"])[1],
            lambda: jnp.zeros_like(value))
        ep_ret = ep_ret + nxt.reward
        fm = nxt.info["final_metrics"]
        # Episodes from a reset; those restarted deep in the airway by the
        # curriculum (``restart_share``) are counted apart, as they had a head start.
        restarted = done * fm.get("episode/restarted", jnp.zeros_like(done))
        fresh = done - restarted
        stats = {
            "episodes": jnp.sum(fresh),
            "success": jnp.sum(fresh * fm["episode/success"]),
            "return_sum": jnp.sum(fresh * ep_ret),
            "length_sum": jnp.sum(fresh * fm["episode/actions"]),
            # The deepest path branch reached (0 where an env has no such metric).
            "generation_sum": jnp.sum(fresh * fm.get("episode/generation", jnp.zeros_like(done))),
            "restart_episodes": jnp.sum(restarted),
            "restart_success": jnp.sum(restarted * fm["episode/success"]),
            "reward": jnp.mean(nxt.reward),
        }
        ep_ret = jnp.where(done > 0, 0.0, ep_ret)
        tr = {"state": s} if frozen else {"obs": es.obs}
        if frozen and mask is not None:
            tr["mask"] = mask
        tr.update({"action": action, "logp": logp, "value": value,
                   "reward": nxt.reward, "done": done, "trunc": trunc, "v_final": v_final})
        return (params, norm, nxt, key, ep_ret), (tr, stats)

    use_demos = demos is not None and cfg.bc_weight > 0

    def sgd(params, opt_state, norm, data, key, bc_weight):
        flat = jax.tree.map(lambda x: x.reshape((T * B,) + x.shape[2:]), data)

        def loss(p, mb, k):
            total, parts = ppo_loss(agent, p, norm, mb, cfg)
            if use_demos:  # DAPG's term: the demonstrations' cross-entropy
                n = demos["action"].shape[0]
                bc = demo_loss(agent, p, demos, jax.random.randint(
                    k, (mb["action"].shape[0],), 0, n))
                parts["loss/demo_ce"] = bc
                total = total + bc_weight * bc
            return total, parts

        unroll = not frozen  # why: at the epochs' scan below

        def epoch(carry, k):
            params, opt_state = carry
            if use_demos:
                k, k_demo = jax.random.split(k)
            perm = jax.random.permutation(k, T * B)
            mbs = jax.tree.map(lambda x: x[perm].reshape((n_mb, -1) + x.shape[1:]), flat)
            # Only with demonstrations are keys drawn for them, so the default
            # run's random stream stays as it was.
            keys = jax.random.split(k_demo, n_mb) if use_demos else jnp.zeros((n_mb, 2),
                                                                                jnp.uint32)

            def step(carry, xs):
                mb, kd = xs
                params, opt_state = carry
                (_, parts), g = jax.value_and_grad(
                    lambda p: loss(p, mb, kd), has_aux=True)(params)
                upd, opt_state = tx.update(g, opt_state, params)
                parts["grad_norm"] = optax.global_norm(g)
                return (optax.apply_updates(params, upd), opt_state), parts

            return jax.lax.scan(step, (params, opt_state), (mbs, keys), unroll=unroll)

        # Both loops unrolled where the CNN trains: XLA:CPU runs its gradient
        # convolutions inside a while loop's body ~14x slower than the same
        # ops outside one (jax-ml/jax#12868; measured here: 13.3 s against
        # 0.9 s per minibatch of 256), so the 'epochs x minibatches' steps are
        # laid out flat in the one program at the cost of compiling each. A
        # frozen encoder's SGD has no convolution (the heads on stored
        # states): its loops stay rolled, one compiled step.
        (params, opt_state), parts = jax.lax.scan(
            epoch, (params, opt_state), jax.random.split(key, cfg.epochs), unroll=unroll)
        return params, opt_state, jax.tree.map(jnp.mean, parts)

    def update(ts: TrainState):
        key, k_refresh, k_roll, k_sgd = jax.random.split(ts.key, 4)
        es = wrapper.refresh(ts.env_state, k_refresh)
        if restarts:
            es = wrapper.restart_spread(es, jax.random.fold_in(k_refresh, 1), restarts, sources)
        carry = (ts.params, ts.norm, es, k_roll, ts.ep_return)
        (_, _, es, _, ep_ret), (tr, stats) = jax.lax.scan(rollout_step, carry, None, length=T)
        last_value = policy_apply(agent, ts.params, ts.norm, es.obs)[1]
        adv, target = gae(tr["reward"], tr["value"], tr["done"], tr["trunc"], tr["v_final"],
                          last_value, cfg.gamma, cfg.gae_lambda)
        data = {"action": tr["action"], "logp": tr["logp"], "adv": adv, "target": target}
        data.update({k: tr[k] for k in ("state", "mask", "obs") if k in tr})
        bc_weight = cfg.bc_weight * cfg.bc_decay ** ts.update.astype(jnp.float32)
        params, opt_state, parts = sgd(ts.params, ts.opt_state, ts.norm, data, k_sgd, bc_weight)
        if use_demos:
            parts["loss/demo_weight"] = bc_weight
        metrics = {k: jnp.sum(v) for k, v in stats.items() if k != "reward"}
        metrics["rollout/reward"] = jnp.mean(stats["reward"])
        metrics.update(parts)
        ts = ts.replace(params=params, opt_state=opt_state, env_state=es, key=key,
                        update=ts.update + 1, env_steps=ts.env_steps + T * B, ep_return=ep_ret)
        return ts, metrics

    return update
