"""The agent's networks, fusion variants, stage I/II training and optimiser groups.

Synthetic data only (no env): these compile in seconds. The env-driven
pipeline is tested in test_train.py.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from jaxbroncho.agents import pretrain
from jaxbroncho.agents.config import EncoderConfig, PPOConfig, TrainConfig, preset
from jaxbroncho.agents.data import Dataset, Normaliser
from jaxbroncho.agents.networks import NUM_ACTIONS, Agent
from jaxbroncho.agents.pipeline import init_params
from jaxbroncho.agents.ppo import make_optimizer, ppo_loss

TINY = preset("tiny")
VARIANTS = [("cross_attention", "both"), ("concat", "both"), ("sum", "both"),
            ("cross_attention", "vision"), ("cross_attention", "proprio")]


def tiny(fusion="cross_attention", modality="both"):
    enc = dataclasses.replace(TINY.encoder, fusion=fusion, modality=modality)
    return TINY.replace(encoder=enc)


def make(cfg):
    agent = Agent(cfg.encoder, cfg.image_size, 3 * cfg.n_backbone, cfg.ppo.hidden,
                  cfg.ppo.layers)
    return agent, init_params(agent, cfg, jax.random.PRNGKey(0))


def synthetic(cfg, n=32, seed=0):
    """A learnable dataset: a bright disc that moves with the (low-rank) proprio vector."""
    rng = np.random.default_rng(seed)
    s = cfg.image_size
    z = rng.normal(size=(n, 2))
    proprio = (z @ rng.normal(size=(2, 3 * cfg.n_backbone))).astype(np.float32)
    yy, xx = np.mgrid[0:s, 0:s] / s

    def disc(c):
        img = np.exp(-((xx - c[0]) ** 2 + (yy - c[1]) ** 2) / 0.02)
        return (255 * np.repeat(img[..., None], 3, -1)).astype(np.uint8)

    centre = 0.5 + 0.2 * np.tanh(z)
    frames = np.stack([np.stack([disc(c - 0.05 * (2 - t)) for t in range(3)]) for c in centre])
    nxt = np.stack([disc(c + 0.05) for c in centre])
    return Dataset(frames=frames, next_frame=nxt, proprio=proprio)


@pytest.mark.parametrize("fusion,modality", VARIANTS)
def test_shapes_every_variant(fusion, modality):
    cfg = tiny(fusion, modality)
    agent, params = make(cfg)
    data = synthetic(cfg, n=6)
    logits, value = jax.jit(agent.apply)(params, data.frames, data.proprio)
    assert logits.shape == (6, NUM_ACTIONS) and value.shape == (6,)
    # The fused state's shape (traced, not compiled: its values are the logits' inputs).
    state = jax.eval_shape(lambda q, f, p: agent.apply(
        q, f, p, method=lambda m, f, p: m.encoder(f, p)), params, data.frames, data.proprio)
    assert state.shape == (6, cfg.encoder.state_size)
    # Under vmap over an extra axis (2 groups of 3) the same numbers come out.
    f = jax.jit(jax.vmap(lambda fr, pr: agent.apply(params, fr, pr)[0]))
    grouped = f(data.frames.reshape(2, 3, *data.frames.shape[1:]), data.proprio.reshape(2, 3, -1))
    np.testing.assert_allclose(grouped.reshape(6, -1), logits, rtol=1e-4, atol=1e-5)


def test_state_sizes():
    assert tiny("concat").encoder.state_size == 2 * TINY.encoder.embed
    for fusion, modality in VARIANTS:
        if fusion != "concat":
            assert tiny(fusion, modality).encoder.state_size == TINY.encoder.embed


def test_attention_weights_are_a_distribution():
    cfg = tiny()
    agent, params = make(cfg)
    data = synthetic(cfg, n=5)
    _, _, w = jax.jit(lambda q, f, p: agent.apply(q, f, p, method=Agent.stage2))(
        params, data.frames, data.proprio)
    side = cfg.image_size // 2 ** len(cfg.encoder.channels)
    assert w.shape == (5, cfg.encoder.heads, 3 + side * side)  # 3 LSTM steps + the last map
    assert np.all(np.asarray(w) >= 0)
    np.testing.assert_allclose(np.asarray(w).sum(-1), 1.0, rtol=1e-5)


def test_stage1_and_stage2_losses_decrease_and_stage2_freezes_stage1():
    cfg = tiny()
    agent, params = make(cfg)
    data = synthetic(cfg, n=32)
    norm = Normaliser.fit(data.proprio, 1e-3)
    before = pretrain.evaluate_loss(agent, params, norm, data, pretrain.stage1_loss)
    p1, hist = pretrain.fit(agent, params, norm, data, pretrain.stage1_loss,
                            pretrain.stage1_trained, 15, 8, 3e-3, jax.random.PRNGKey(1),
                            progress=False)
    after = pretrain.evaluate_loss(agent, p1, norm, data, pretrain.stage1_loss)
    for k in ("image_mse", "proprio_mse"):
        assert after[k] < 0.7 * before[k], (k, before, after)
    # Stage I moved the visual model and the autoencoder, not the fusion or the heads.
    enc0, enc1 = params["params"]["encoder"], p1["params"]["encoder"]
    same = jax.tree.map(np.array_equal, enc0["fusion"], enc1["fusion"])
    assert all(jax.tree.leaves(same))
    # Stage II starts its decoders as copies of stage I's: the same reconstruction of
    # a vector as stage I's decoders give.
    p1 = pretrain.seed_stage2(p1)
    enc = p1["params"]["encoder"]
    same = jax.tree.map(np.array_equal, enc["fused_image"], enc["visual"]["decoder"])
    assert all(jax.tree.leaves(same))
    assert set(enc["fused_proprio"]) == {k for k in enc["proprio"] if k.startswith("dec")}
    s2_before = pretrain.evaluate_loss(agent, p1, norm, data, pretrain.stage2_loss)
    p2, _ = pretrain.fit(agent, p1, norm, data, pretrain.stage2_loss, pretrain.stage2_trained,
                         15, 8, 3e-3, jax.random.PRNGKey(2), progress=False)
    moved = jax.tree.map(np.array_equal, enc["fused_image"],
                         p2["params"]["encoder"]["fused_image"])
    assert not all(jax.tree.leaves(moved)), "stage II did not train its image decoder"
    s2_after = pretrain.evaluate_loss(agent, p2, norm, data, pretrain.stage2_loss)
    assert sum(s2_after.values()) < sum(s2_before.values())
    for part in ("visual", "proprio"):
        frozen = jax.tree.map(np.array_equal, p1["params"]["encoder"][part],
                              p2["params"]["encoder"][part])
        assert all(jax.tree.leaves(frozen)), f"stage II changed stage I's {part}"
    assert len(hist) == 15


def _batch(cfg, data, seed=0):
    rng = np.random.default_rng(seed)
    n = data.size
    return {"obs": {"pixels/frames": jnp.asarray(data.frames),
                    "proprio": jnp.asarray(data.proprio)},
            "action": jnp.asarray(rng.integers(0, NUM_ACTIONS, n)),
            "logp": jnp.asarray(np.log(rng.uniform(0.05, 0.15, n)), jnp.float32),
            "adv": jnp.asarray(rng.normal(size=n), jnp.float32),
            "target": jnp.asarray(rng.normal(size=n), jnp.float32)}


@pytest.mark.parametrize("fusion,modality", VARIANTS)
def test_every_variant_takes_a_ppo_step(fusion, modality):
    cfg = tiny(fusion, modality)
    agent, params = make(cfg)
    data = synthetic(cfg, n=8)
    norm = Normaliser.fit(data.proprio, 1e-3)
    batch = _batch(cfg, data)
    tx = make_optimizer(cfg.ppo, params)
    opt = tx.init(params)

    @jax.jit
    def step(params, opt):
        (loss, _), g = jax.value_and_grad(
            lambda p: ppo_loss(agent, p, norm, batch, cfg.ppo), has_aux=True)(params)
        upd, opt = tx.update(g, opt, params)
        return optax.apply_updates(params, upd), loss

    new, loss = step(params, opt)
    assert np.isfinite(float(loss))
    moved = jax.tree.map(lambda a, b: not np.array_equal(a, b), params, new)
    assert any(jax.tree.leaves(moved["params"]["actor"]))
    assert any(jax.tree.leaves(moved["params"]["encoder"]))  # the RL gradient fine-tunes it


def test_frozen_encoder_stays():
    cfg = tiny().replace(ppo=dataclasses.replace(TINY.ppo, freeze_encoder=True))
    agent, params = make(cfg)
    data = synthetic(cfg, n=8)
    norm = Normaliser.fit(data.proprio, 1e-3)
    batch = _batch(cfg, data)
    tx = make_optimizer(cfg.ppo, params)
    @jax.jit
    def step(params):
        g = jax.grad(lambda p: ppo_loss(agent, p, norm, batch, cfg.ppo)[0])(params)
        upd, _ = tx.update(g, tx.init(params), params)
        return optax.apply_updates(params, upd)

    new = step(params)
    same = jax.tree.map(np.array_equal, params["params"]["encoder"], new["params"]["encoder"])
    assert all(jax.tree.leaves(same))
    assert not all(jax.tree.leaves(
        jax.tree.map(np.array_equal, params["params"]["critic"], new["params"]["critic"])))


@pytest.mark.parametrize("bad,match", [
    (lambda: dict(encoder=EncoderConfig(fusion="max")), "fusion"),
    (lambda: dict(encoder=EncoderConfig(modality="touch")), "modality"),
    (lambda: dict(image_size=36), "divisible"),
    (lambda: dict(ppo=PPOConfig(num_envs=3, rollout_steps=5, minibatches=2)), "divisible"),
    (lambda: dict(ppo=PPOConfig(bc_trials=-1)), "bc_trials"),
    (lambda: dict(ppo=PPOConfig(bc_epochs=0)), "bc_epochs"),
    (lambda: dict(ppo=PPOConfig(bc_weight=1.0)), "needs bc_trials"),
    (lambda: dict(ppo=PPOConfig(bc_weight=1.0, bc_trials=4)), "frozen encoder"),
    (lambda: dict(preset="huge"), "preset"),
    (lambda: dict(eval_trials=0), "eval_trials"),
])
def test_config_errors(bad, match):
    with pytest.raises(ValueError, match=match):
        TrainConfig(**bad())


def test_normaliser_floors_the_std():
    """A coordinate the dataset hardly moved gets the floor, not its own tiny std."""
    p = np.zeros((10, 6), np.float32)
    p[:, 0] = np.arange(10)
    p[:, 1] = 1e-4 * np.arange(10)
    norm = Normaliser.fit(p, floor=0.02)
    np.testing.assert_allclose(np.asarray(norm.std), [np.arange(10).std(), 0.02, 0.02, 0.02, 0.02,
                                                     0.02], rtol=1e-6)
    with pytest.raises(ValueError, match="floor"):
        Normaliser.fit(p, floor=0.0)


@pytest.mark.parametrize("name", ["small", "paper"])
def test_the_stage1_collection_holds_whole_episodes(name):
    """Each collecting env runs long enough to reach a 5th-generation target (the
    noisy explorer takes 150-300 actions), so the dataset sees the deep airways."""
    p = preset(name).pretrain
    assert p.episode_steps >= 300 and p.samples // p.collect_envs >= p.episode_steps


def test_unknown_preset():
    with pytest.raises(ValueError, match="unknown preset"):
        preset("huge")
