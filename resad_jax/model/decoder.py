"""The ResAD diffusion decoder: DiffusionDrive's decoder layer, written for ONE mode and vmapped over K.

Per mode k (one sample), the decoder sees the noisy residual z_k (metres, after clipping and
PRNorm-denormalization), the diffusion timestep t_k and the inertial reference tau_ref,k (metres), plus
the scene context shared by all modes (BEV map, 30 agent tokens, the ego token). It returns, per decoder
layer, the predicted normalized residual [T, 2], an absolute heading [T] (tanh * pi) and a mode logit.

Layer (DiffusionDrive `CustomTransformerDecoderLayer`, author branch `speedanchorv4_4`):
  a. BEV grid-sample cross-attention at the absolute points reference + residual:
     value = ReLU(conv3x3(bev)); per-mode weights = softmax over the T points of Dense(T)(f)
     (zero-initialised); bilinear `grid_sample` (PyTorch align_corners=False, zero padding) of value at
     (u, v) = (y / R, x / R), R = `data.lidar_range_m`; weighted sum -> Dense(D) (xavier) -> dropout -> + f.
  b. f = LN(f + dropout(MHA(f, agents)))    c. f = LN(f + dropout(MHA(f, ego')))  (ego' below, as the
     author branch's training path; `model.decoder.ego_attention="raw"` uses the raw ego token, as
     DiffusionDrive and the branch's test path)
  d. f = LN(FFN(f))   (no residual around the FFN, as in the original)
  e. modulation: (scale, shift) = Dense(2D)(Mish(c)); f = f * (1 + scale) + shift
  f. heads: reg = Dense-ReLU-Dense-ReLU-Dense(T*3): normalized residual (x, y) and heading tanh*pi;
     score = [Dense, ReLU, LN] x 2 -> Dense(1), bias -log(99) (prior 0.01).
Layers are cascaded: the features of layer i feed layer i+1 and its sampling points are
reference + denorm(predicted residual of layer i) (stop-gradient), as in the author branch.

Condition c (per mode) = fusion(concat(ego', anchor(concat(time_mlp(t), ref_feature)))), where
ref_feature is the reference's sine embedding through the point encoder shared with the residual
(the paper's "unique positional encoding features derived from each of the perturbed inertial
references"), and ego' = post-LN transformer block: ego token attends to the agent tokens.

Mode independence: the K modes are processed by `nn.vmap` over one-mode modules with shared params, so
mode k's output depends only on mode k's (z_k, t_k, tau_ref,k) and the shared context, and any K works
at inference without retraining. Context-only computations (the BEV value convolution, ego') are not
batched over K and run once per sample.
"""

from __future__ import annotations

import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import flax.linen as nn

from resad_jax import residual as residual_lib

LN_EPS = 1e-5  # PyTorch LayerNorm default


# --------------------------------------------------------------------------------------------
# Functional pieces
# --------------------------------------------------------------------------------------------


def grid_sample(value: jax.Array, grid: jax.Array) -> jax.Array:
    """Bilinear sampling of one feature map, exactly as PyTorch `F.grid_sample(mode="bilinear",
    padding_mode="zeros", align_corners=False)`.

    Args:
      value: [H, W, C] feature map (one image, NHWC without N).
      grid: [..., 2] sampling locations (u, v) in [-1, 1]: u indexes the width (columns), v the height
        (rows); -1 / +1 are the outer edges of the border pixels (align_corners=False).
    Returns:
      [..., C]: the sampled features; corners outside the map contribute zero.
    Batch over images with `jax.vmap`.
    """
    h, w, c = value.shape
    u = grid[..., 0].astype(jnp.float32)
    v = grid[..., 1].astype(jnp.float32)
    x = ((u + 1.0) * w - 1.0) * 0.5
    y = ((v + 1.0) * h - 1.0) * 0.5
    x0 = jnp.floor(x)
    y0 = jnp.floor(y)
    wx1 = x - x0
    wy1 = y - y0
    wx0 = 1.0 - wx1
    wy0 = 1.0 - wy1
    flat = value.reshape(h * w, c)
    out = jnp.zeros(grid.shape[:-1] + (c,), dtype=jnp.promote_types(value.dtype, jnp.float32))
    for xi, yi, wgt in ((x0, y0, wx0 * wy0), (x0 + 1, y0, wx1 * wy0), (x0, y0 + 1, wx0 * wy1),
                        (x0 + 1, y0 + 1, wx1 * wy1)):
        valid = (xi >= 0) & (xi <= w - 1) & (yi >= 0) & (yi <= h - 1)
        xc = jnp.clip(xi, 0, w - 1).astype(jnp.int32)
        yc = jnp.clip(yi, 0, h - 1).astype(jnp.int32)
        vals = jnp.take(flat, yc * w + xc, axis=0)  # [..., C]
        out = out + vals * jnp.where(valid, wgt, 0.0)[..., None]
    return out.astype(value.dtype)


def sine_position_embedding(points: jax.Array, dim: int) -> jax.Array:
    """DAB-DETR sine embedding of 2-D points (DiffusionDrive `gen_sineembed_for_position`).

    Args:
      points: [..., 2] (x, y), in metres here.
      dim: output size per point (dim / 2 for y, then dim / 2 for x; each half interleaves
        sin and cos with temperature 10000 and scale 2*pi). Must be a multiple of 4.
    Returns: [..., dim] float32.
    """
    if dim % 4:
        raise ValueError(f"model.decoder.pos_embed_dim must be a multiple of 4, got {dim}")
    half = dim // 2
    i = jnp.arange(half, dtype=jnp.float32)
    dim_t = 10000.0 ** (2.0 * jnp.floor(i / 2.0) / half)

    def one(coord):
        p = coord[..., None] * (2.0 * math.pi) / dim_t  # [..., half]
        return jnp.stack([jnp.sin(p[..., 0::2]), jnp.cos(p[..., 1::2])], axis=-1).reshape(p.shape)

    points = points.astype(jnp.float32)
    return jnp.concatenate([one(points[..., 1]), one(points[..., 0])], axis=-1)


def timestep_embedding(t: jax.Array, dim: int) -> jax.Array:
    """Sinusoidal embedding of diffusion timesteps (DiffusionDrive `SinusoidalPosEmb`): [..., dim]."""
    half = dim // 2
    freq = jnp.exp(jnp.arange(half, dtype=jnp.float32) * -(math.log(10000.0) / (half - 1)))
    arg = jnp.asarray(t, jnp.float32)[..., None] * freq
    return jnp.concatenate([jnp.sin(arg), jnp.cos(arg)], axis=-1)


def mish(x):
    return x * jnp.tanh(jax.nn.softplus(x))


def score_bias_init(prior: float = 0.01):
    """Constant bias so that sigmoid(logit) = prior at initialisation (focal-loss convention)."""
    value = float(-np.log((1.0 - prior) / prior))
    return nn.initializers.constant(value)


def _dtype(config):
    return jnp.bfloat16 if config.model.dtype == "bfloat16" else jnp.float32


# --------------------------------------------------------------------------------------------
# Modules
# --------------------------------------------------------------------------------------------


class PointsEncoder(nn.Module):
    """Trajectory points [..., T, 2] (metres) -> sine embedding -> flatten -> Linear, ReLU, LN, Linear."""

    d_model: int
    embed_dim: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, points):
        e = sine_position_embedding(points, self.embed_dim)
        e = e.reshape(e.shape[:-2] + (-1,))
        e = nn.Dense(self.d_model, dtype=self.dtype, name="fc1")(e)
        e = nn.LayerNorm(epsilon=LN_EPS, dtype=self.dtype, name="ln")(nn.relu(e))
        return nn.Dense(self.d_model, dtype=self.dtype, name="fc2")(e)


class Mlp2(nn.Module):
    """Linear(hidden) -> ReLU -> Linear(out) (DiffusionDrive's anchor_embedder / fusion_embed)."""

    hidden: int
    out: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        x = nn.relu(nn.Dense(self.hidden, dtype=self.dtype, name="fc1")(x))
        return nn.Dense(self.out, dtype=self.dtype, name="fc2")(x)


class EgoAgentBlock(nn.Module):
    """ego' = post-LN transformer block: the ego token [B?, 1, D] attends to the agent tokens [.., A, D].

    heads = D // 32, MLP D -> 2D (GELU, exact) -> D, dropout `dropout` (author branch `TransformerBlock`).
    """

    d_model: int
    dropout: float
    deterministic: bool = True
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, ego, agents):
        drop = nn.Dropout(self.dropout, deterministic=self.deterministic)
        attn = nn.MultiHeadDotProductAttention(num_heads=max(1, self.d_model // 32), dtype=self.dtype,
                                               name="attn")(ego, agents)
        x = nn.LayerNorm(epsilon=LN_EPS, dtype=self.dtype, name="attn_norm")(ego + drop(attn))
        h = nn.Dense(2 * self.d_model, dtype=self.dtype, name="mlp_fc1")(x)
        h = nn.Dense(self.d_model, dtype=self.dtype, name="mlp_fc2")(nn.gelu(h, approximate=False))
        return nn.LayerNorm(epsilon=LN_EPS, dtype=self.dtype, name="mlp_norm")(x + drop(h))


class GridSampleBEVAttention(nn.Module):
    """One mode's query [D] gathers BEV features at its T points [T, 2] (metres, ego frame).

    The BEV map [H, W, C] covers x, y in [-R, R] (rows = x, columns = y, as the LiDAR BEV).
    """

    d_model: int
    num_points: int
    bev_range_m: float
    dropout: float
    deterministic: bool = True
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, query, points, bev):
        value = nn.relu(nn.Conv(self.d_model, (3, 3), padding=1, dtype=self.dtype, name="value_proj")(bev))
        logits = nn.Dense(self.num_points, kernel_init=nn.initializers.zeros, bias_init=nn.initializers.zeros,
                          dtype=self.dtype, name="attention_weights")(query)
        weights = jax.nn.softmax(logits.astype(jnp.float32), axis=-1)  # [T]
        grid = jnp.stack([points[..., 1], points[..., 0]], axis=-1) / self.bev_range_m  # (u, v) = (y, x) / R
        sampled = grid_sample(value, grid)  # [T, D]
        out = jnp.sum(weights[..., None] * sampled.astype(jnp.float32), axis=-2).astype(self.dtype)
        out = nn.Dense(self.d_model, kernel_init=nn.initializers.xavier_uniform(),
                       bias_init=nn.initializers.zeros, dtype=self.dtype, name="output_proj")(out)
        return nn.Dropout(self.dropout, deterministic=self.deterministic)(out) + query


class DecoderLayer(nn.Module):
    """One DiffusionDrive decoder layer for one mode (see the module docstring, steps a-f).

    Args (call): feat [D], points [T, 2] metres, bev [H, W, D], agents [A, D], ego [1, D], cond [D].
    Returns: (feat [D], residual_norm [T, 2], heading [T], logit []).
    """

    d_model: int
    num_heads: int
    d_ffn: int
    num_points: int
    bev_range_m: float
    dropout: float
    deterministic: bool = True
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, feat, points, bev, agents, ego, cond):
        d, dt = self.d_model, self.dtype
        drop = nn.Dropout(self.dropout, deterministic=self.deterministic)
        f = GridSampleBEVAttention(d, self.num_points, self.bev_range_m, self.dropout, self.deterministic, dt,
                                   name="cross_bev_attention")(feat, points, bev)
        q = f[None, :]
        a = nn.MultiHeadDotProductAttention(num_heads=self.num_heads, dtype=dt, name="cross_agent_attention")(q, agents)
        q = nn.LayerNorm(epsilon=LN_EPS, dtype=dt, name="norm1")(q + drop(a))
        e = nn.MultiHeadDotProductAttention(num_heads=self.num_heads, dtype=dt, name="cross_ego_attention")(q, ego)
        q = nn.LayerNorm(epsilon=LN_EPS, dtype=dt, name="norm2")(q + drop(e))
        h = nn.relu(nn.Dense(self.d_ffn, dtype=dt, name="ffn_fc1")(q))
        q = nn.LayerNorm(epsilon=LN_EPS, dtype=dt, name="norm3")(nn.Dense(d, dtype=dt, name="ffn_fc2")(h))
        f = q[0]
        scale_shift = nn.Dense(2 * d, dtype=dt, name="time_modulation")(mish(cond))
        scale, shift = jnp.split(scale_shift, 2, axis=-1)
        f = f * (1.0 + scale) + shift
        # Heads.
        r = nn.relu(nn.Dense(d, dtype=dt, name="reg_fc1")(f))
        r = nn.relu(nn.Dense(d, dtype=dt, name="reg_fc2")(r))
        r = nn.Dense(self.num_points * 3, dtype=dt, name="reg_out")(r).astype(jnp.float32)
        r = r.reshape(self.num_points, 3)
        s = f
        for i in range(2):
            s = nn.relu(nn.Dense(d, dtype=dt, name=f"score_fc{i}")(s))
            s = nn.LayerNorm(epsilon=LN_EPS, dtype=dt, name=f"score_ln{i}")(s)
        logit = nn.Dense(1, bias_init=score_bias_init(0.01), dtype=dt, name="score_out")(s)[0]
        return f, r[:, :2], jnp.tanh(r[:, 2]) * jnp.pi, logit.astype(jnp.float32)


class ModeDecoder(nn.Module):
    """The whole diffusion decoder for ONE mode of ONE sample.

    Args (call):
      residual_m: [T, 2] noisy residual in metres (already clipped and denormalized).
      t: [] int diffusion timestep.
      reference: [T, 2] inertial reference in metres (zeros when residual modelling is off).
      bev: [H, W, D] cross-attention BEV map; agents: [A, D]; ego: [1, D] key/value of the cross-ego
        attention (DiffusionDecoder passes ego', as the author branch);
      ego_fused: [D] the ego token after attending to the agents (shared by all modes).
      prnorm: `residual.PRNormStats` used to map each layer's prediction back to metres.
    Returns: dict of per-layer stacks: residual [L, T, 2] (normalized), heading [L, T], logit [L].
    """

    config: Any
    deterministic: bool = True

    @nn.compact
    def __call__(self, residual_m, t, reference, bev, agents, ego, ego_fused, prnorm):
        c = self.config
        d = c.model.d_model
        dt = _dtype(c)
        dc = c.model.decoder
        points_encoder = PointsEncoder(d, dc.pos_embed_dim, dt, name="points_encoder")
        feat = points_encoder(residual_m)
        ref_feat = points_encoder(reference)
        te = timestep_embedding(t, d)
        te = nn.Dense(4 * d, dtype=dt, name="time_fc1")(te)
        te = nn.Dense(d, dtype=dt, name="time_fc2")(mish(te))
        anchor = Mlp2(2 * d, d, dt, name="anchor_embedder")(jnp.concatenate([te, ref_feat], axis=-1))
        cond = Mlp2(2 * d, d, dt, name="fusion_embed")(jnp.concatenate([ego_fused.astype(dt), anchor], axis=-1))
        points = reference + residual_m
        res, head, logit = [], [], []
        for i in range(dc.num_layers):
            feat, r, h, s = DecoderLayer(d, c.model.num_heads, dc.d_ffn, c.model.num_poses, c.data.lidar_range_m,
                                         dc.dropout, self.deterministic, dt, name=f"layer{i}")(
                feat, points, bev, agents, ego, cond)
            res.append(r)
            head.append(h)
            logit.append(s)
            points = jax.lax.stop_gradient(reference + residual_lib.denormalize(r, prnorm))
        return {"residual": jnp.stack(res), "heading": jnp.stack(head), "logit": jnp.stack(logit)}


class DiffusionDecoder(nn.Module):
    """Batched decoder: [B, K] modes, the one-mode `ModeDecoder` vmapped over K and B (params shared).

    Args (call):
      residual_m: [B, K, T, 2] noisy residuals in metres; t: [B, K] int; references: [B, K, T, 2] metres;
      context: the encoder's dict (uses bev_feature [B, H, W, D], agent_tokens [B, A, D],
        ego_token [B, 1, D]); prnorm: `PRNormStats`.
    Returns: dict residual [B, K, L, T, 2] (normalized), heading [B, K, L, T], logit [B, K, L]
      (L = decoder layers; the last layer is the prediction).
    """

    config: Any
    deterministic: bool = True

    @nn.compact
    def __call__(self, residual_m, t, references, context, prnorm):
        c = self.config
        dt = _dtype(c)
        bev = context["bev_feature"].astype(dt)
        agents = context["agent_tokens"].astype(dt)
        ego = context["ego_token"].astype(dt)
        ego_fused_tokens = EgoAgentBlock(c.model.d_model, c.model.decoder.dropout, self.deterministic, dt,
                                         name="ego_agent_block")(ego, agents)
        ego_fused = ego_fused_tokens[:, 0]
        # `model.decoder.ego_attention`: "fused" feeds ego' to the layers' cross-ego attention, as the
        # author branch's TRAINING path does (it passes the repeated ego'; attention over K identical keys
        # equals attention over one); its test path passes the raw ego token ("raw", as DiffusionDrive).
        if c.model.decoder.ego_attention == "fused":
            ego = ego_fused_tokens
        over_k = nn.vmap(ModeDecoder, variable_axes={"params": None}, split_rngs={"params": False, "dropout": True},
                         in_axes=(0, 0, 0, None, None, None, None, None), out_axes=0)
        over_bk = nn.vmap(over_k, variable_axes={"params": None}, split_rngs={"params": False, "dropout": True},
                          in_axes=(0, 0, 0, 0, 0, 0, 0, None), out_axes=0)
        return over_bk(c, self.deterministic, name="mode_decoder")(
            residual_m, t, references, bev, agents, ego, ego_fused, prnorm)
