"""PPO's loss and GAE against hand computations (numpy loops)."""

import jax
import jax.numpy as jnp
import numpy as np

from jaxbroncho.agents.config import PPOConfig, preset
from jaxbroncho.agents.data import Normaliser
from jaxbroncho.agents.networks import NUM_ACTIONS, Agent
from jaxbroncho.agents.pipeline import init_params
from jaxbroncho.agents.ppo import EXTRA_CLIP, encode_apply, gae, policy_apply, ppo_loss


def gae_loop(r, v, done, trunc, v_final, last, gamma, lam):
    """GAE written as the textbook loop, one env at a time."""
    t_len, b = r.shape
    adv = np.zeros_like(r)
    for j in range(b):
        acc = 0.0
        for t in reversed(range(t_len)):
            if done[t, j]:
                nxt = v_final[t, j] if trunc[t, j] else 0.0
                acc = 0.0
            else:
                nxt = v[t + 1, j] if t + 1 < t_len else last[j]
            delta = r[t, j] + gamma * nxt - v[t, j]
            acc = delta + gamma * lam * acc
            adv[t, j] = acc
    return adv


def test_gae_matches_the_loop_with_terminations_and_truncations():
    rng = np.random.default_rng(0)
    t_len, b = 9, 4
    r = rng.normal(size=(t_len, b)).astype(np.float32)
    v = rng.normal(size=(t_len, b)).astype(np.float32)
    done = np.zeros((t_len, b), np.float32)
    trunc = np.zeros((t_len, b), np.float32)
    done[3, 0] = 1  # terminated
    done[5, 1] = trunc[5, 1] = 1  # truncated: bootstraps from v_final
    done[8, 2] = 1  # terminated on the last step
    v_final = rng.normal(size=(t_len, b)).astype(np.float32)
    last = rng.normal(size=b).astype(np.float32)
    adv, target = gae(*map(jnp.asarray, (r, v, done, trunc, v_final, last)), 0.97, 0.9)
    ref = gae_loop(r, v, done, trunc, v_final, last, 0.97, 0.9)
    np.testing.assert_allclose(np.asarray(adv), ref, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(target), ref + v, rtol=1e-5, atol=1e-5)


def test_ppo_loss_matches_a_hand_computation():
    cfg = preset("tiny")
    ppo = PPOConfig(clip=0.2, c1=0.5, c2=0.01, num_envs=4, rollout_steps=2, minibatches=1)
    agent = Agent(cfg.encoder, cfg.image_size, 3 * cfg.n_backbone, 16, 2)
    params = init_params(agent, cfg, jax.random.PRNGKey(3))
    rng = np.random.default_rng(1)
    n = 8
    obs = {"pixels/frames": jnp.asarray(rng.integers(0, 255, (n, 3, 16, 16, 3)), jnp.uint8),
           "proprio": jnp.asarray(rng.normal(size=(n, 3 * cfg.n_backbone)), jnp.float32)}
    norm = Normaliser(jnp.zeros(3 * cfg.n_backbone), jnp.ones(3 * cfg.n_backbone))
    logits, value = policy_apply(agent, params, norm, obs)
    logits, value = np.asarray(logits, np.float64), np.asarray(value, np.float64)
    action = rng.integers(0, NUM_ACTIONS, n)
    # Old log-probs off by up to +-0.5 so that some ratios are clipped.
    lp_all = logits - np.log(np.exp(logits).sum(-1, keepdims=True))
    lp = lp_all[np.arange(n), action]
    old = lp + rng.uniform(-0.5, 0.5, n)
    adv_raw = rng.normal(size=n)
    target = rng.normal(size=n)
    batch = {"obs": obs, "action": jnp.asarray(action), "logp": jnp.asarray(old, jnp.float32),
             "adv": jnp.asarray(adv_raw, jnp.float32), "target": jnp.asarray(target, jnp.float32)}
    loss, parts = jax.jit(lambda p: ppo_loss(agent, p, norm, batch, ppo))(params)

    adv = (adv_raw - adv_raw.mean()) / (adv_raw.std() + 1e-8)
    ratio = np.exp(lp - old)
    surrogate = np.minimum(ratio * adv, np.clip(ratio, 0.8, 1.2) * adv)
    policy = -np.mean(surrogate)
    value_loss = 0.5 * np.mean((value - target) ** 2)
    probs = np.exp(lp_all)
    entropy = np.mean(-(probs * lp_all).sum(-1))
    assert np.any(np.abs(ratio - 1) > 0.2), "the batch should exercise the clip"
    np.testing.assert_allclose(float(parts["loss/policy"]), policy, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(float(parts["loss/value"]), value_loss, rtol=1e-4)
    np.testing.assert_allclose(float(parts["loss/entropy"]), entropy, rtol=1e-4)
    np.testing.assert_allclose(float(loss), policy + 0.5 * value_loss - 0.01 * entropy,
                               rtol=1e-4, atol=1e-6)


def test_masked_policy_and_loss_by_hand():
    """With ``mask_actions`` the observation's ``action_mask`` takes the masked
    actions out of the policy: probability 0, the others renormalised, and the
    loss (the stored-state path of a frozen encoder too) is the hand computation
    on the renormalised distribution. Without the flag the mask is ignored."""
    cfg = preset("tiny")
    ppo = PPOConfig(clip=0.2, c1=0.5, c2=0.01, num_envs=4, rollout_steps=2, minibatches=1)
    agent = Agent(cfg.encoder, cfg.image_size, 3 * cfg.n_backbone, 16, 2, mask_actions=True)
    params = init_params(agent, cfg, jax.random.PRNGKey(3))
    rng = np.random.default_rng(2)
    n = 8
    mask = rng.random((n, NUM_ACTIONS)) < 0.6
    mask[:, 0] = True  # at least one action each
    obs = {"pixels/frames": jnp.asarray(rng.integers(0, 255, (n, 3, 16, 16, 3)), jnp.uint8),
           "proprio": jnp.asarray(rng.normal(size=(n, 3 * cfg.n_backbone)), jnp.float32),
           "action_mask": jnp.asarray(mask)}
    norm = Normaliser(jnp.zeros(3 * cfg.n_backbone), jnp.ones(3 * cfg.n_backbone))
    logits, _ = policy_apply(agent, params, norm, obs)
    raw, _ = policy_apply(agent.clone(mask_actions=False), params, norm, obs)
    raw = np.asarray(raw, np.float64)
    np.testing.assert_array_equal(np.asarray(logits)[mask], np.asarray(raw)[mask])
    probs = np.asarray(jax.nn.softmax(logits), np.float64)
    assert np.all(probs[~mask] == 0.0)
    sampled = jax.vmap(jax.random.categorical)(jax.random.split(jax.random.PRNGKey(0), n),
                                                jnp.repeat(logits[:1], n, 0))
    assert mask[0, np.asarray(sampled)].all()

    # Hand: the log-softmax over the allowed actions only.
    z = np.where(mask, raw, -np.inf)
    lp_all = z - np.log(np.exp(z).sum(-1, keepdims=True))
    action = np.array([rng.choice(np.flatnonzero(m)) for m in mask])
    lp = lp_all[np.arange(n), action]
    old = lp + rng.uniform(-0.5, 0.5, n)
    adv_raw, target = rng.normal(size=n), rng.normal(size=n)
    p = np.exp(lp_all)
    entropy = np.mean(-np.where(mask, p * lp_all, 0.0).sum(-1))
    adv = (adv_raw - adv_raw.mean()) / (adv_raw.std() + 1e-8)
    ratio = np.exp(lp - old)
    policy = -np.mean(np.minimum(ratio * adv, np.clip(ratio, 0.8, 1.2) * adv))
    common = {"action": jnp.asarray(action), "logp": jnp.asarray(old, jnp.float32),
              "adv": jnp.asarray(adv_raw, jnp.float32), "target": jnp.asarray(target, jnp.float32)}
    states = agent.apply(params, obs["pixels/frames"], norm(obs["proprio"]), method=Agent.encode)
    for batch in ({"obs": obs, **common}, {"state": states, "mask": obs["action_mask"], **common}):
        _, parts = jax.jit(lambda p, b: ppo_loss(agent, p, norm, b, ppo))(params, batch)
        np.testing.assert_allclose(float(parts["loss/policy"]), policy, rtol=1e-4, atol=1e-6)
        np.testing.assert_allclose(float(parts["loss/entropy"]), entropy, rtol=1e-4)
        assert np.isfinite(float(parts["loss/entropy"]))


def test_heads_read_the_backbone_and_the_actuation():
    """With ``head_extras`` the actor and critic read s, then the normalised
    backbone (clipped) and the actuation, in that order: the heads' input is that
    concatenation exactly, and the policy moves with the actuation alone."""
    cfg = preset("tiny")
    p = 3 * cfg.n_backbone
    agent = Agent(cfg.encoder, cfg.image_size, p, 16, 2, head_extras=p + 6)
    params = init_params(agent, cfg, jax.random.PRNGKey(4))
    assert params["params"]["actor"]["Dense_0"]["kernel"].shape[0] == (
        cfg.encoder.state_size + p + 6)
    rng = np.random.default_rng(3)
    n = 4
    proprio = rng.normal(size=(n, p)).astype(np.float32)
    proprio[0, 0] = 50.0  # beyond the clip after normalising
    obs = {"pixels/frames": jnp.asarray(rng.integers(0, 255, (n, 3, 16, 16, 3)), jnp.uint8),
           "proprio": jnp.asarray(proprio),
           "actuation": jnp.asarray(rng.uniform(-1, 1, (n, 6)), jnp.float32)}
    norm = Normaliser(jnp.full(p, 0.5), jnp.full(p, 2.0))
    x = np.asarray(encode_apply(agent, params, norm, obs))
    s = np.asarray(agent.apply(params, obs["pixels/frames"], norm(obs["proprio"]),
                               method=Agent.encode))
    want = np.concatenate([s, np.clip((proprio - 0.5) / 2.0, -EXTRA_CLIP, EXTRA_CLIP),
                           np.asarray(obs["actuation"])], -1)
    np.testing.assert_allclose(x, want, rtol=1e-6)
    assert x[0, s.shape[1]] == EXTRA_CLIP
    logits, _ = policy_apply(agent, params, norm, obs)
    moved, _ = policy_apply(agent, params, norm, {**obs, "actuation": -obs["actuation"]})
    assert not np.allclose(np.asarray(logits), np.asarray(moved))
