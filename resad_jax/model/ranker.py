"""The ResAD multimodal trajectory ranker (paper sec. 3.3; head layout after Hydra-MDP / GTRS).

    V  = PosEmb(v_k)                                  k = 1..K candidates [T, 3] (ego frame, metres, rad)
    V' = Transformer(Q = V, K = V = E_env) + E        E_env = the encoder's scene tokens, E = ego status
    s_k^m = MLP_m(V'_k)  for every PDM metric m, plus an imitation logit s_k^imi.

PosEmb: per pose, the sine embedding of (x, y) (`model.decoder.pos_embed_dim` values) and of the
heading (half as many), flattened over T -> Linear(d_ffn) -> ReLU -> Linear(D).
Transformer: `ranker.num_layers` post-LN blocks of cross-attention (candidates attend to the scene
tokens) + FFN (`ranker.d_ffn`, ReLU). By default (the paper writes the ranker as cross-attention only)
there is no self-attention between candidates, so each candidate is scored independently of the others
and K can be anything. `ranker.candidate_attention=true` puts a self-attention among the candidates of
a scene before each block's cross-attention (GTRS's HydraTrajHead is a transformer decoder over its
vocabulary queries), so that a candidate is scored beside the others: the order within a scene is
what the pick needs (TRAINING.md, "Candidates that see each other"). The keys of that self-attention
are the candidates marked in `key_mask` [B, K] (default all): the ranker cache's rows carry the body's
K_train candidates and then the vocabulary (`ranker.vocabulary_size`), and only the body's are keys, so
that every candidate of a training row sees what it sees at inference, where the body's candidates
are all there is (`ranker_key_mask`).
Metrics: v1 = nc, dac, ep, ttc, c; v2 adds ddc, tlc, lk (`ranker.metrics_version`). Metric heads are
Linear(d_ffn)-ReLU-Linear(1); the imitation head is a 3-layer MLP.

E_env (`ranker.context`): "scene" = the encoder's keyval tokens only; "perception" adds the 30 agent
queries and the pooled BEV feature map to the keys, and to each pose of the candidate embedding the BEV
feature map sampled at the pose and the distance to the nearest predicted agent (see `Ranker`).

Ensemble (`ranker.ensemble` R > 1; `model.resad.ResAD` wraps this module in a flax `vmap`): R rankers
with their own parameters (a leading axis R on every leaf) and dropout; what picks and what is reported
are the mean of their logits, and the training losses average theirs (`losses.ranker_ensemble_loss`).

Selection (`selection_score`): sum_m w_m log sigmoid(s_m) + w_imi log softmax_K(s_imi), weights from
`config.ranker.weight_*` (RESAD_DECISIONS.md). What picks the plan (`ranker.pick`): this selection or
the decoder's per-mode score; `summarize_picks` scores both on a validation split, and under
`training.choose_pick_on_val` keeps the better one (TRAINING.md, "Choosing the pick on val").
"""

from __future__ import annotations

from typing import Any, Mapping

import jax
import jax.numpy as jnp
import flax.linen as nn
import numpy as np
from jax.experimental import multihost_utils

from resad_jax.model.decoder import LN_EPS, _dtype, grid_sample, sine_position_embedding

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
      key_mask: [B, K] bool, the candidates the others attend to under ranker.candidate_attention
        (None: all; ignored without it).
    Returns: dict name -> logits [B, K] for every metric of `ranker_metrics(config)` and "imi".
    """

    config: Any
    deterministic: bool = True

    @nn.compact
    def __call__(self, candidates, scene_tokens, ego_status, agent_tokens=None, bev_feature=None,
                 agent_states=None, agent_logits=None, bev_semantic_logits=None, lidar_occupancy=None,
                 key_mask=None):
        c = self.config
        d, ffn, dt = c.model.d_model, c.ranker.d_ffn, _dtype(c)
        pe = c.model.decoder.pos_embed_dim
        xy = sine_position_embedding(candidates[..., :2], pe)
        hd = heading_embedding(candidates[..., 2], pe // 2)
        parts = [xy, hd]
        kv = scene_tokens.astype(dt)
        if c.ranker.context == "perception":
            if agent_tokens is None or bev_feature is None or agent_states is None or agent_logits is None:
                raise ValueError("ranker.context='perception' needs agent_tokens, bev_feature, agent_states and "
                                 "agent_logits from the encoder context")
            # Per waypoint: the BEV feature map sampled at the candidate's point (road edges, lanes) and
            # the distance to the nearest predicted agent centre (collisions).
            sampled = jax.vmap(lambda v, g: grid_sample(v, g))(
                bev_feature.astype(jnp.float32),
                jnp.stack([candidates[..., 1], candidates[..., 0]], -1) / c.data.lidar_range_m)  # [B, K, T, D]
            parts.append(nn.Dense(pe, dtype=dt, name="point_bev_proj")(sampled.astype(dt)).astype(jnp.float32))
            parts.append(agent_distance_features(candidates[..., :2], agent_states, agent_logits))
            if c.ranker.semantic_at_waypoints:
                if bev_semantic_logits is None:
                    raise ValueError("ranker.semantic_at_waypoints needs bev_semantic_logits from the encoder context")
                parts.append(semantic_at_points(candidates[..., :2], bev_semantic_logits, c.data.lidar_range_m))
            if c.ranker.lidar_at_waypoints:
                if lidar_occupancy is None:
                    raise ValueError("ranker.lidar_at_waypoints needs lidar_occupancy in the encoder context "
                                     "(`lidar_occupancy_grid` of the LiDAR input)")
                parts.append(occupancy_at_points(candidates[..., :2], lidar_occupancy, c.data.lidar_range_m))
            pooled = pool_tokens(bev_feature, c.ranker.bev_tokens_side)
            kv = jnp.concatenate([kv, agent_tokens.astype(dt), pooled.astype(dt)], axis=1)
        e = jnp.concatenate(parts, axis=-1)
        e = e.reshape(e.shape[:-2] + (-1,)).astype(dt)  # [B, K, T * features]
        e = nn.relu(nn.Dense(ffn, dtype=dt, name="embed_fc1")(e))
        q = nn.Dense(d, dtype=dt, name="embed_fc2")(e)
        drop = nn.Dropout(c.model.decoder.dropout, deterministic=self.deterministic)
        self_mask = None
        if c.ranker.candidate_attention and key_mask is not None:
            self_mask = jnp.asarray(key_mask, bool)[:, None, None, :]  # [B, heads, queries, keys]
        for i in range(c.ranker.num_layers):
            if c.ranker.candidate_attention:
                a = nn.MultiHeadDotProductAttention(num_heads=c.model.num_heads, dtype=dt, name=f"layer{i}_self_attn")(
                    q, q, mask=self_mask)
                q = nn.LayerNorm(epsilon=LN_EPS, dtype=dt, name=f"layer{i}_norm0")(q + drop(a))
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


CANDIDATE_KEY_MASK = "candidate_key_mask"  # the context entry `ResAD.rank` passes on as the key_mask


def ranker_key_mask(config, num_candidates: int, batch: int):
    """The key_mask [batch, num_candidates] of a ranker-cache row under ranker.candidate_attention: its
    first `training.num_modes` candidates (the body's K_train) are keys, the vocabulary after them is not;
    None (all are keys) when the row has no more than K_train candidates or without candidate
    attention."""
    k = config.training.num_modes
    if not config.ranker.candidate_attention or num_candidates <= k:
        return None
    return jnp.broadcast_to(jnp.arange(num_candidates) < k, (batch, num_candidates))


def segment_points(points: jax.Array, substeps: int) -> jax.Array:
    """`substeps` points evenly spaced on the segment from each pose's predecessor (the ego origin
    before the first) up to the pose, the pose itself last: [..., T, 2] -> [..., T, S, 2]."""
    prev = jnp.concatenate([jnp.zeros_like(points[..., :1, :]), points[..., :-1, :]], axis=-2)
    frac = jnp.arange(1, substeps + 1, dtype=jnp.float32) / substeps  # [S]
    return prev[..., None, :] + (points - prev)[..., None, :] * frac[:, None]


def semantic_at_points(points: jax.Array, bev_semantic_logits: jax.Array, lidar_range_m: float,
                       substeps: int = 4) -> jax.Array:
    """The BEV semantic head's class probabilities along a candidate, per pose: for each pose of
    `points` [B, K, T, 2] (ego-frame metres), the maximum over `substeps` points evenly spaced on the
    segment from the previous pose (the ego origin before the first) up to it, so that an obstacle
    between two poses 0.5 s apart is not skipped -> [B, K, T, C]; bilinear, zero outside the map. The
    map [B, H, W, C] follows the target's layout (`data/features.bev_semantic_map`): rows are x in
    [0, H * px), columns y in [-W * px / 2, W * px / 2), px = 2 * lidar_range_m / W."""
    h, w = bev_semantic_logits.shape[1:3]
    px = 2.0 * lidar_range_m / w
    dense = segment_points(points, substeps)  # [B, K, T, S, 2]
    u = dense[..., 1] / lidar_range_m  # columns: y (the map is W * px = 2 * lidar_range_m wide)
    v = dense[..., 0] / (h * px) * 2.0 - 1.0  # rows: x
    probs = jax.nn.softmax(bev_semantic_logits.astype(jnp.float32), axis=-1)
    return jnp.max(jax.vmap(grid_sample)(probs, jnp.stack([u, v], -1)), axis=-2)


OCCUPANCY_CELL_M = 1.0  # the cell of the ranker's LiDAR occupancy grid (`lidar_occupancy_grid`)
OCCUPANCY_DILATION = (0, 1, 2)  # cells: the grid itself, and the max within +-1 and +-2 cells


def lidar_occupancy_grid(lidar_bev: jax.Array, lidar_range_m: float, cell_m: float = OCCUPANCY_CELL_M) -> jax.Array:
    """The LiDAR input [B, R, R, C] (`data/features.lidar_bev_histogram`: rows x, columns y, both
    linspace(-range, range, R + 1), clipped point counts / hist_max of the points above the ground
    split) -> its maximum over the channels and over blocks of `cell_m` metres: [B, G, G, 1], G = 2 *
    range / cell_m (64 at 32 m and 1 m: 16 KB a scene whatever the LiDAR resolution, so that the
    ranker cache can hold it). R must be a multiple of G, or G of R (a coarser input is repeated)."""
    b, r = lidar_bev.shape[0], lidar_bev.shape[1]
    g = int(round(2.0 * lidar_range_m / cell_m))
    occ = jnp.max(lidar_bev.astype(jnp.float32), axis=-1)  # [B, R, R]
    if r % g == 0:
        f = r // g
        occ = occ.reshape(b, g, f, g, f).max(axis=(2, 4))
    elif g % r == 0:
        occ = jnp.repeat(jnp.repeat(occ, g // r, axis=1), g // r, axis=2)
    else:
        raise ValueError(f"lidar_occupancy_grid: a {r} x {r} LiDAR map cannot be pooled to {g} x {g} cells of "
                         f"{cell_m} m over +-{lidar_range_m} m (one must divide the other)")
    return occ[..., None]


def occupancy_at_points(points: jax.Array, occupancy: jax.Array, lidar_range_m: float, substeps: int = 4,
                        dilation=OCCUPANCY_DILATION) -> jax.Array:
    """The LiDAR occupancy along a candidate, per pose: for each pose of `points` [B, K, T, 2] (ego-frame
    metres) and each d of `dilation`, the maximum of the occupancy grid [B, G, G, 1]
    (`lidar_occupancy_grid`: rows x, columns y over [-range, range)) taken over +-d cells around the
    cells of `substeps` points evenly spaced on the segment from the previous pose (the ego origin
    before the first) to it -> [B, K, T, len(dilation)], 0 outside the grid. Nearest cell, no
    interpolation: an obstacle the ego box would touch (a pedestrian, a parked car, a stopped queue) shows
    in the raw sensor where the tiny encoder's detections miss it (TRAINING.md, "LiDAR occupancy at the
    ranker's waypoints")."""
    b, g = occupancy.shape[0], occupancy.shape[1]
    cell = 2.0 * lidar_range_m / g
    occ = occupancy[..., 0].astype(jnp.float32)
    dil = []
    for d in dilation:  # max filter of half-width d (zero padding: beyond the grid is free)
        if d == 0:
            dil.append(occ)
        else:
            dil.append(jax.lax.reduce_window(occ, -jnp.inf, jax.lax.max, (1, 2 * d + 1, 2 * d + 1), (1, 1, 1),
                                             [(0, 0), (d, d), (d, d)]))
    maps = jnp.maximum(jnp.stack(dil, -1), 0.0)  # [B, G, G, D]
    dense = segment_points(points, substeps)  # [B, K, T, S, 2]
    ij = jnp.floor((dense.astype(jnp.float32) + lidar_range_m) / cell).astype(jnp.int32)  # rows x, columns y
    inside = jnp.all((ij >= 0) & (ij < g), axis=-1)
    ij = jnp.clip(ij, 0, g - 1)
    flat = maps.reshape(b, g * g, -1)
    idx = (ij[..., 0] * g + ij[..., 1]).reshape(b, -1)
    vals = jnp.take_along_axis(flat, idx[..., None], axis=1).reshape(dense.shape[:-1] + (maps.shape[-1],))
    vals = jnp.where(inside[..., None], vals, 0.0)
    return jnp.max(vals, axis=-2)


def pool_tokens(bev_feature: jax.Array, side: int) -> jax.Array:
    """BEV map [B, H, W, D] -> [B, s*s, D] tokens by average pooling to s = min(side, H) per side."""
    b, h, w, dd = bev_feature.shape
    s = max(1, min(side, h, w))
    fh, fw = h // s, w // s
    x = bev_feature[:, :s * fh, :s * fw].reshape(b, s, fh, s, fw, dd).mean(axis=(2, 4))
    return x.reshape(b, s * s, dd)


def agent_distance_features(points: jax.Array, agent_states: jax.Array, agent_logits: jax.Array) -> jax.Array:
    """Per waypoint [B, K, T, 2] (metres): features of the nearest predicted agent [B, K, T, 4].

    agent_states [B, A, 5] (x, y, heading, length, width; the encoder's agent head) with agent_logits
    [B, A]: the same agents at every waypoint; or [B, T, A, 5] with logits [B, T, A]: each waypoint
    against the agents at that waypoint's time (a forecast, or the logged future in the lab's
    diagnostics). Each agent's distance is its centre distance minus half its diagonal, plus 50 m times
    (1 - p) so that unlikely detections count as far away; returned: log1p(clipped distance) of the
    nearest one, its probability, and the ego-frame offset to it / 10 m. The encoder's agents are the
    current-frame detections (no forecast), so with them this sees obstacles ahead, not where moving
    agents will be.
    """
    if agent_states.ndim == 3:  # static agents: one set for every waypoint
        agent_states, agent_logits = agent_states[:, None], agent_logits[:, None]
    if agent_states.ndim != 4 or agent_logits.shape != agent_states.shape[:3]:
        raise ValueError(f"agent_distance_features: agent_states {agent_states.shape} / agent_logits "
                         f"{agent_logits.shape}: expected [B, A, 5] / [B, A] or [B, T, A, 5] / [B, T, A]")
    if agent_states.shape[1] not in (1, points.shape[-2]):
        raise ValueError(f"agent_distance_features: agents at {agent_states.shape[1]} times for "
                         f"{points.shape[-2]} waypoints")
    p = jax.nn.sigmoid(agent_logits.astype(jnp.float32))[:, None]  # [B, 1, T|1, A]
    a_xy = agent_states[..., :2].astype(jnp.float32)[:, None]  # [B, 1, T|1, A, 2]
    half_diag = 0.5 * jnp.hypot(agent_states[..., 3], agent_states[..., 4]).astype(jnp.float32)[:, None]
    off = a_xy - points.astype(jnp.float32)[..., None, :]  # [B, K, T, A, 2]
    dist = jnp.linalg.norm(off, axis=-1) - half_diag + 50.0 * (1.0 - p)
    i = jnp.argmin(dist, axis=-1)
    dmin = jnp.take_along_axis(dist, i[..., None], -1)[..., 0]
    pmin = jnp.take_along_axis(jnp.broadcast_to(p, dist.shape), i[..., None], -1)[..., 0]
    omin = jnp.take_along_axis(off, i[..., None, None], -2)[..., 0, :]
    return jnp.concatenate([jnp.log1p(jnp.clip(dmin, 0.0, 100.0))[..., None], pmin[..., None], omin / 10.0], -1)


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


def configured_pick(config) -> str:
    """The selection that picks the plan under `config`: "ranker" or "decoder" (the decoder's per-mode
    score; always when the ranker is off)."""
    return config.ranker.pick if config.ranker.enabled else "decoder"


def summarize_picks(config, score, selections: Mapping[str, Any]) -> dict:
    """The validation summary from the candidates' scores [S, K] and the selection score [S, K] of each
    pick in `selections` ("ranker", "decoder"): `score_<pick>` (mean score of that pick's argmax) for
    each, `p_m` (mean over all candidates), `scenes`, and `score` / `pick`: the configured pick's
    (`configured_pick`), or under training.choose_pick_on_val the better one on these scenes (the
    configured pick on a tie). Sums over all processes (host numpy, not jitted)."""
    score = np.asarray(score, np.float64)
    names = sorted(selections)
    local = [np.nansum(score), np.sum(np.isfinite(score))]
    for name in names:
        if score.size:
            pick = score[np.arange(len(score)), np.argmax(np.asarray(selections[name]), axis=-1)]
            local += [np.nansum(pick), np.sum(np.isfinite(pick))]
        else:
            local += [0.0, 0.0]
    total = np.asarray(local, np.float64)
    if jax.process_count() > 1:
        total = np.asarray(multihost_utils.process_allgather(total)).sum(0)
    out = {"p_m": float(total[0] / max(total[1], 1.0))}
    counts = {}
    for i, name in enumerate(names):
        out[f"score_{name}"] = float(total[2 + 2 * i] / max(total[3 + 2 * i], 1.0))
        counts[name] = int(total[3 + 2 * i])
    chosen = configured_pick(config)
    if config.training.choose_pick_on_val and len(names) > 1:
        chosen = max(names, key=lambda n: (out[f"score_{n}"], n == chosen))
    if chosen not in names:
        raise ValueError(f"no '{chosen}' selection among the validation's selections {names}")
    out.update(score=out[f"score_{chosen}"], pick=chosen, scenes=counts[chosen])
    return out
