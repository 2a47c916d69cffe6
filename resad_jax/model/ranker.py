"""The ResAD multimodal trajectory ranker (paper sec. 3.3; head layout after Hydra-MDP / GTRS).

    V  = PosEmb(v_k)                                  k = 1..K candidates [T, 3] (ego frame, metres, rad)
    V' = Transformer(Q = V, K = V = E_env) + E        E_env = the encoder's scene tokens, E = ego status
    s_k^m = MLP_m(V'_k)  for every PDM metric m, plus an imitation logit s_k^imi.

PosEmb: per pose, the sine embedding of (x, y) (`model.decoder.pos_embed_dim` values) and of the
heading (half as many), flattened over T -> Linear(d_ffn) -> ReLU -> Linear(D).
Transformer: `ranker.num_layers` post-LN blocks of cross-attention (candidates attend to the scene
tokens) + FFN (`ranker.d_ffn`, ReLU). Deviation from GTRS's HydraTrajHead: no self-attention between
candidates, so each candidate is scored independently of the others and K can be anything (the paper
writes the ranker as cross-attention only).
Metrics: v1 = nc, dac, ep, ttc, c; v2 adds ddc, tlc, lk (`ranker.metrics_version`). Metric heads are
Linear(d_ffn)-ReLU-Linear(1); the imitation head is a 3-layer MLP.

Selection (`selection_score`): sum_m w_m log sigmoid(s_m) + w_imi log softmax_K(s_imi), weights from
`config.ranker.weight_*` (RESAD_DECISIONS.md).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import flax.linen as nn

from resad_jax.model.decoder import LN_EPS, _dtype, sine_position_embedding

METRICS_V1 = ("nc", "dac", "ep", "ttc", "c")
METRICS_V2 = ("nc", "dac", "ep", "ttc", "c", "ddc", "tlc", "lk")


def ranker_metrics(config) -> tuple[str, ...]:
    """The metric names the ranker predicts for this config (v1 or v2)."""
    return METRICS_V2 if config.ranker.metrics_version == "v2" else METRICS_V1


def heading_embedding(heading: jax.Array, dim: int) -> jax.Array:
    """Sine embedding of an angle [...] -> [..., dim] (same frequencies as the point embedding)."""
    i = jnp.arange(dim, dtype=jnp.float32)
    dim_t = 10000.0 ** (2.0 * jnp.floor(i / 2.0) / dim)
    p = heading.astype(jnp.float32)[..., None] / dim_t
    return jnp.stack([jnp.sin(p[..., 0::2]), jnp.cos(p[..., 1::2])], axis=-1).reshape(p.shape)


class Ranker(nn.Module):
    """Scores candidates.

    Args (call):
      candidates: [B, K, T, 3] ego-frame poses.
      scene_tokens: [B, N, D]; ego_status: [B, 8].
    Returns: dict name -> logits [B, K] for every metric of `ranker_metrics(config)` and "imi".
    """

    config: Any
    deterministic: bool = True

    @nn.compact
    def __call__(self, candidates, scene_tokens, ego_status):
        c = self.config
        d, ffn, dt = c.model.d_model, c.ranker.d_ffn, _dtype(c)
        pe = c.model.decoder.pos_embed_dim
        xy = sine_position_embedding(candidates[..., :2], pe)
        hd = heading_embedding(candidates[..., 2], pe // 2)
        e = jnp.concatenate([xy, hd], axis=-1)
        e = e.reshape(e.shape[:-2] + (-1,)).astype(dt)  # [B, K, T * 1.5 pe]
        e = nn.relu(nn.Dense(ffn, dtype=dt, name="embed_fc1")(e))
        q = nn.Dense(d, dtype=dt, name="embed_fc2")(e)
        kv = scene_tokens.astype(dt)
        drop = nn.Dropout(c.model.decoder.dropout, deterministic=self.deterministic)
        for i in range(c.ranker.num_layers):
            a = nn.MultiHeadDotProductAttention(num_heads=c.model.num_heads, dtype=dt, name=f"layer{i}_attn")(q, kv)
            q = nn.LayerNorm(epsilon=LN_EPS, dtype=dt, name=f"layer{i}_norm1")(q + drop(a))
            h = nn.relu(nn.Dense(ffn, dtype=dt, name=f"layer{i}_ffn1")(q))
            h = nn.Dense(d, dtype=dt, name=f"layer{i}_ffn2")(h)
            q = nn.LayerNorm(epsilon=LN_EPS, dtype=dt, name=f"layer{i}_norm2")(q + drop(h))
        status = nn.Dense(d, dtype=dt, name="status_encoding")(ego_status.astype(dt))
        v = q + status[:, None, :]
        out = {}
        for m in ranker_metrics(c):
            h = nn.relu(nn.Dense(ffn, dtype=dt, name=f"head_{m}_fc1")(v))
            out[m] = nn.Dense(1, dtype=dt, name=f"head_{m}_fc2")(h)[..., 0].astype(jnp.float32)
        h = nn.relu(nn.Dense(ffn, dtype=dt, name="head_imi_fc1")(v))
        h = nn.relu(nn.Dense(ffn, dtype=dt, name="head_imi_fc2")(h))
        out["imi"] = nn.Dense(1, dtype=dt, name="head_imi_fc3")(h)[..., 0].astype(jnp.float32)
        return out


def selection_score(logits: dict, config) -> jax.Array:
    """Weighted selection score [..., K] = sum_m w_m log sigmoid(s_m) + w_imi log softmax_K(s_imi).

    `logits` holds [..., K] arrays for the metrics of `ranker_metrics(config)` and "imi"; weights are
    `config.ranker.weight_<metric>` and `config.ranker.weight_imitation`.
    """
    r = config.ranker
    score = r.weight_imitation * jax.nn.log_softmax(logits["imi"], axis=-1)
    for m in ranker_metrics(config):
        if m not in logits:
            raise KeyError(f"ranker logits have no {m!r} (have {sorted(logits)}); metrics_version={r.metrics_version}")
        score = score + getattr(r, f"weight_{m}") * jax.nn.log_sigmoid(logits[m])
    return score
