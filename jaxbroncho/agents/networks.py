"""The BronchoCopilot networks (paper section III-C, III-D), in Flax linen.

* ``VisualModel`` (stage I): a ResNet-style CNN f_xi per frame, an LSTM over
  the embeddings of I_{t-2}, I_{t-1}, I_t giving r_image (the LSTM's last
  output), and a decoder g_xi' predicting I_{t+1} from it.
* ``ProprioAE`` (stage I): an MLP autoencoder of the backbone, r_proprio.
* ``Fusion`` (stage II): cross attention (Eq. 8), concat or sum.
* ``Encoder``: the three together, mapping an observation to the state
  vector s_t (64-d; 128-d for concat), and both decoders of a state.
* ``ActorCritic`` (stage III): separate actor and critic MLPs (5 x 256,
  Tanh, Kaiming-initialised) on s_t; a categorical policy over 12 actions.

Cross-attention tokens: the query is r_proprio (one token); keys and values
are image tokens: the LSTM's three outputs (one per frame, so the query can
weigh the motion history) and the cells of the last frame's final CNN
feature map (so it can weigh where in the view to look), each projected to
d. ``heads`` heads of width d / heads; the attended value is projected back
to d and added to r_proprio (a residual path: Eq. 8 alone would pass the
proprioception on only through the attention weights, yet the fused vector
must still reconstruct it; stage II trains exactly that).

Images enter as uint8 (..., H, W, 3) and are scaled to [0, 1] here; the
proprio vector enters normalised (``Normaliser`` in ``agents.data``).
Everything is written for a batch with a leading axis (B, ...).
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from jaxbroncho.agents.config import EncoderConfig

NUM_ACTIONS = 12
kaiming = nn.initializers.kaiming_normal()


def frames_to_float(frames: jax.Array) -> jax.Array:
    """uint8 (..., H, W, 3) -> float32 in [0, 1]."""
    return frames.astype(jnp.float32) / 255.0


class BasicBlock(nn.Module):
    """ResNet basic block (two 3x3 convs, identity or 1x1 projection shortcut).

    GroupNorm rather than BatchNorm: no batch statistics to carry through PPO.
    """

    features: int
    stride: int = 1

    @nn.compact
    def __call__(self, x):
        groups = min(8, self.features)
        y = nn.Conv(self.features, (3, 3), self.stride, kernel_init=kaiming)(x)
        y = nn.relu(nn.GroupNorm(groups)(y))
        y = nn.Conv(self.features, (3, 3), kernel_init=kaiming)(y)
        y = nn.GroupNorm(groups)(y)
        if self.stride != 1 or x.shape[-1] != self.features:
            x = nn.Conv(self.features, (1, 1), self.stride, kernel_init=kaiming)(x)
        return nn.relu(x + y)


class FrameEncoder(nn.Module):
    """f_xi: one frame (B, H, W, 3) float -> (embedding (B, d), feature map (B, h, w, C))."""

    cfg: EncoderConfig

    @nn.compact
    def __call__(self, x):
        for c, n in zip(self.cfg.channels, self.cfg.blocks, strict=True):
            x = BasicBlock(c, stride=2)(x)
            for _ in range(n - 1):
                x = BasicBlock(c)(x)
        emb = nn.Dense(self.cfg.embed, kernel_init=kaiming)(jnp.mean(x, axis=(1, 2)))
        return emb, x


class FrameDecoder(nn.Module):
    """g_xi': a vector (B, d) -> a frame (B, H, W, 3) in [0, 1]."""

    cfg: EncoderConfig
    image_size: int

    @nn.compact
    def __call__(self, z):
        stages = len(self.cfg.channels)
        s = self.image_size // 2**stages
        c0 = self.cfg.channels[-1]
        x = nn.relu(nn.Dense(s * s * c0, kernel_init=kaiming)(z)).reshape(-1, s, s, c0)
        for c in reversed((3,) + tuple(self.cfg.channels[:-1])):
            x = nn.ConvTranspose(max(c, 8), (4, 4), (2, 2), kernel_init=kaiming)(x)
            x = nn.relu(x)
        return nn.sigmoid(nn.Conv(3, (3, 3))(x))


class VisualModel(nn.Module):
    """Stage I vision: r_image = LSTM(f(I_{t-2}), f(I_{t-1}), f(I_t)); I^_{t+1} = g(r_image)."""

    cfg: EncoderConfig
    image_size: int

    def setup(self):
        self.frame = FrameEncoder(self.cfg)
        self.lstm = nn.OptimizedLSTMCell(self.cfg.embed)
        self.decoder = FrameDecoder(self.cfg, self.image_size)

    def encode(self, frames):
        """frames: (B, 3, H, W, 3) uint8 -> (r_image (B, d), tokens (B, 3 + h w, C or d))."""
        b = frames.shape[0]
        x = frames_to_float(frames)
        emb, fmap = self.frame(x.reshape((-1,) + x.shape[2:]))
        emb = emb.reshape(b, 3, -1)
        carry = self.lstm.initialize_carry(jax.random.PRNGKey(0), emb[:, 0].shape)
        outs = []
        for t in range(3):  # I_{t-2}, I_{t-1}, I_t
            carry, h = self.lstm(carry, emb[:, t])
            outs.append(h)
        last_map = fmap.reshape((b, 3) + fmap.shape[1:])[:, -1]
        spatial = last_map.reshape(b, -1, last_map.shape[-1])
        return outs[-1], (jnp.stack(outs, axis=1), spatial)

    def decode(self, z):
        return self.decoder(z)

    def __call__(self, frames):
        r, _ = self.encode(frames)
        return self.decode(r)


class ProprioAE(nn.Module):
    """Stage I proprioception: r_proprio = f_psi(P_t); P^_t = g_psi'(r_proprio)."""

    cfg: EncoderConfig
    size: int  # 3 n_backbone

    def setup(self):
        h = self.cfg.proprio_hidden
        self.enc = [nn.Dense(w, kernel_init=kaiming) for w in h] + [
            nn.Dense(self.cfg.embed, kernel_init=kaiming)]
        # The reconstruction layer keeps the default (LeCun) scale: Kaiming's
        # doubled variance starts the autoencoder at an MSE above the data's.
        self.dec = [nn.Dense(w, kernel_init=kaiming) for w in reversed(h)] + [
            nn.Dense(self.size)]

    @staticmethod
    def _mlp(layers, x):
        for layer in layers[:-1]:
            x = nn.relu(layer(x))
        return layers[-1](x)

    def encode(self, p):
        """p: (B, 3 n) normalised -> (B, d)."""
        return self._mlp(self.enc, p)

    def decode(self, z):
        return self._mlp(self.dec, z)

    def __call__(self, p):
        return self.decode(self.encode(p))


class CrossAttention(nn.Module):
    """Eq. 8: softmax((W_Q r_p)(W_K T)^T / sqrt(d_h)) W_V T per head, T the image tokens.

    Returns (fused (B, d), attention weights (B, heads, tokens), a distribution
    over the tokens for each head).
    """

    cfg: EncoderConfig

    @nn.compact
    def __call__(self, r_proprio, r_temporal, spatial):
        d, nh = self.cfg.embed, self.cfg.heads
        dh = d // nh
        tokens = jnp.concatenate(
            [r_temporal, nn.Dense(d, kernel_init=kaiming, name="spatial_proj")(spatial)], axis=1)
        b, n = tokens.shape[:2]
        q = nn.Dense(d, use_bias=False, name="W_Q")(r_proprio).reshape(b, nh, dh)
        k = nn.Dense(d, use_bias=False, name="W_K")(tokens).reshape(b, n, nh, dh)
        v = nn.Dense(d, use_bias=False, name="W_V")(tokens).reshape(b, n, nh, dh)
        logits = jnp.einsum("bhe,bnhe->bhn", q, k) / jnp.sqrt(jnp.asarray(dh, q.dtype))
        weights = jax.nn.softmax(logits, axis=-1)
        att = jnp.einsum("bhn,bnhe->bhe", weights, v).reshape(b, d)
        return r_proprio + nn.Dense(d, name="W_O")(att), weights


class Encoder(nn.Module):
    """Observation -> state vector s_t, with the stage I decoders of a state.

    Submodules: ``visual`` and ``proprio`` (stage I), ``fusion`` (stage II,
    cross attention only). ``modality`` 'vision' or 'proprio' drops the other
    branch and the fusion (the paper's ablations).
    """

    cfg: EncoderConfig
    image_size: int
    proprio_size: int

    def setup(self):
        m = self.cfg.modality
        if m in ("both", "vision"):
            self.visual = VisualModel(self.cfg, self.image_size)
        if m in ("both", "proprio"):
            self.proprio = ProprioAE(self.cfg, self.proprio_size)
        if m == "both" and self.cfg.fusion == "cross_attention":
            self.fusion = CrossAttention(self.cfg)
            # Stage II's own decoders of the fused state, started as copies of
            # stage I's (``pretrain.seed_stage2``). Stage I's frozen decoders
            # read two different latent spaces (r_image's and r_proprio's), so
            # one fused vector cannot satisfy both: measured on LL5's data, the
            # frozen image decoder reconstructed the fused state at an MSE of
            # 0.053, worse than the mean image (0.034): the state held no view.
            self.fused_image = FrameDecoder(self.cfg, self.image_size)
            self.fused_proprio = ProprioAE(self.cfg, self.proprio_size)

    def features(self, frames, proprio):
        """(r_image (B, d) or None, image tokens or None, r_proprio (B, d) or None)."""
        m = self.cfg.modality
        r_i = toks = r_p = None
        if m in ("both", "vision"):
            r_i, toks = self.visual.encode(frames)
        if m in ("both", "proprio"):
            r_p = self.proprio.encode(proprio)
        return r_i, toks, r_p

    def fuse(self, r_i, toks, r_p):
        """(state (B, state_size), attention weights (B, heads, tokens) or None)."""
        m, f = self.cfg.modality, self.cfg.fusion
        if m == "vision":
            return r_i, None
        if m == "proprio":
            return r_p, None
        if f == "cross_attention":
            return self.fusion(r_p, *toks)
        if f == "concat":
            return jnp.concatenate([r_i, r_p], axis=-1), None
        return r_i + r_p, None

    def __call__(self, frames, proprio):
        """frames (B, 3, H, W, 3) uint8, proprio (B, 3 n) normalised -> (B, state_size)."""
        return self.fuse(*self.features(frames, proprio))[0]

    def stage1(self, frames, proprio):
        """Stage I predictions (I^_{t+1} (B, H, W, 3) or None, P^_t (B, 3 n) or None)."""
        r_i, _, r_p = self.features(frames, proprio)
        img = self.visual.decode(r_i) if r_i is not None else None
        prop = self.proprio.decode(r_p) if r_p is not None else None
        return img, prop

    def stage2(self, frames, proprio):
        """Both reconstructions from the fused state by stage II's decoders (cross
        attention only), and the attention weights."""
        s, w = self.fuse(*self.features(frames, proprio))
        return self.fused_image(s), self.fused_proprio.decode(s), w


class MLP(nn.Module):
    """``layers`` Dense + Tanh of width ``hidden`` (Kaiming init), then a linear head."""

    hidden: int
    layers: int
    out: int
    head_scale: float = 1.0

    @nn.compact
    def __call__(self, x):
        for _ in range(self.layers):
            x = nn.tanh(nn.Dense(self.hidden, kernel_init=kaiming)(x))
        init = nn.initializers.variance_scaling(self.head_scale**2, "fan_in", "normal")
        return nn.Dense(self.out, kernel_init=init)(x)


class Agent(nn.Module):
    """The whole agent: ``encoder`` then separate ``actor`` and ``critic`` MLPs.

    __call__(frames (B, 3, H, W, 3) uint8, proprio (B, 3 n)) -> (logits (B, 12), value (B,)).
    """

    cfg: EncoderConfig
    image_size: int
    proprio_size: int
    hidden: int = 256
    layers: int = 5
    # Leave out the actions the observation's ``action_mask`` marks as spent
    # (``ppo.policy_apply``); read by the PPO functions, not by ``heads``.
    mask_actions: bool = False
    # Width of the inputs the actor and critic read beside s (``ppo.head_inputs``:
    # the normalised backbone and the actuation, 3 n + 6; 0 = s alone).
    head_extras: int = 0

    def setup(self):
        self.encoder = Encoder(self.cfg, self.image_size, self.proprio_size)
        self.actor = MLP(self.hidden, self.layers, NUM_ACTIONS, head_scale=0.01)
        self.critic = MLP(self.hidden, self.layers, 1)

    def __call__(self, frames, proprio):
        s = self.encode(frames, proprio)
        if self.head_extras:  # shapes only: ``ppo.head_inputs`` gives the real ones
            s = jnp.concatenate([s, jnp.zeros(s.shape[:-1] + (self.head_extras,), s.dtype)], -1)
        return self.heads(s)

    def encode(self, frames, proprio):
        """The state s (B, state_size) the actor and critic see."""
        return self.encoder(frames, proprio)

    def heads(self, s):
        """(logits (B, 12), value (B,)) of head inputs s (B, state_size + head_extras)."""
        return self.actor(s), self.critic(s)[..., 0]

    def stage1(self, frames, proprio):
        return self.encoder.stage1(frames, proprio)

    def initialise(self, frames, proprio):
        """Touches every submodule (decoders and fusion too), for ``init``."""
        out = self(frames, proprio), self.stage1(frames, proprio)
        c = self.cfg
        if c.modality == "both" and c.fusion == "cross_attention":
            out = out + (self.stage2(frames, proprio),)
        return out

    def stage2(self, frames, proprio):
        return self.encoder.stage2(frames, proprio)
