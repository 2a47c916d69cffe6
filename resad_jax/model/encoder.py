"""Transfuser camera + LiDAR encoder (NAVSIM TransFuser / DiffusionDrive V2TransfuserModel) in flax.linen.

Data flow (paper sizes; every size comes from the config, NHWC throughout):

  camera    [B, 256, 1024, 3]  -> image ResNet-34 (stem, 4 stages)
  lidar_bev [B, 256, 256, 1]   -> LiDAR ResNet-34 (1 input channel)
  after each stage i: both maps adaptive-avg-pooled to the anchors (image 8x32, LiDAR 8x8), the
    LiDAR tokens projected by a 1x1 conv to the image channels, tokens + learned pos-emb ->
    dropout -> `gpt_layers` pre-LN GPT blocks -> LayerNorm, split, LiDAR part projected back by
    a 1x1 conv, both bilinearly resized (PyTorch align_corners=False) to the stage resolution
    and ADDED to the branch.
  fused map = LiDAR stage-4 output [B, 8, 8, 512].
  BEV FPN: 1x1 conv -> 64 + ReLU -> bilinear x`bev_upsample_factor` -> 3x3 conv + ReLU ->
    bilinear to bev_feature_size (64) -> 3x3 conv + ReLU  => [B, 64, 64, 64].
  keyval = 1x1-conv(fused) 64 tokens (row-major over the 8x8 map) + Linear(ego_status) token,
    + learned embedding [65, D].
  queries = learned [1 + num_agents, D] -> nn.TransformerDecoder (PyTorch defaults: post-norm,
    ReLU, LayerNorm eps 1e-5, `tf_num_layers`) over keyval -> ego token, agent tokens.
  heads: agents (MLP D->d_ffn->ReLU->5; x, y = tanh * bev_radius_m, heading = tanh * pi; label
    logit Linear D->1), BEV semantics (conv3x3 + ReLU + conv1x1 -> classes, bilinear to
    data.bev_height x data.bev_width), DiffusionDrive's `cross_bev_feature` (keyval BEV tokens
    resized to 64x64, concatenated with the FPN map, per-pixel Linear -> D + ReLU + LayerNorm).

Frames: `lidar_bev` is indexed [x_bin, y_bin] (H axis = ego x forward, row 0 = x = -range;
W axis = ego y, left positive), so every BEV map here (`bev_feature`, the FPN map, the fused
map, the keyval token order) has H = x and W = y. `bev_semantic_logits` follows the target
`bev_semantic` [Hs, Ws] layout (as the original, the full-range feature map is stretched onto the
forward-half target grid).

Deviations from the PyTorch original, on purpose:
- The image/LiDAR channel counts, the GPT width and the 1x1 `_bev_downscale` input follow the
  ResNet width multiplier (the original hard-codes 512); with width 1.0 they coincide.
- Initialisation follows PyTorch's rules in spirit (GPT Linear N(0, 0.02) with zero bias and
  zero pos-emb as the original; other Linear/conv kernels PyTorch's default
  U(+-1/sqrt(fan_in)) but zero biases; attention projections xavier-uniform; embeddings N(0, 1)).
- The GPT attention dropout is applied to the attention weights as in the original.
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import Any, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import flax.linen as nn

from resad_jax.config import Config
from resad_jax.model.resnet import ResNet, _to_numpy, import_torch_resnet, stage_widths

CONTEXT_KEYS = ("bev_feature", "agent_tokens", "ego_token", "scene_tokens", "ego_status", "agent_states",
                "agent_logits", "bev_semantic_logits")

_torch_default_init = nn.initializers.variance_scaling(1.0 / 3.0, "fan_in", "uniform")
_gpt_init = nn.initializers.normal(0.02)
_xavier = nn.initializers.xavier_uniform()


def _dtype(name) -> Any:
    return {"float32": jnp.float32, "bfloat16": jnp.bfloat16}.get(name, name)


# --------------------------------------------------------------------------
# Resampling with PyTorch semantics
# --------------------------------------------------------------------------


@lru_cache(maxsize=256)
def _bilinear_matrix(n_in: int, n_out: int) -> np.ndarray:
    """[n_out, n_in] weights of 1-D linear interpolation, F.interpolate(align_corners=False)."""
    m = np.zeros((n_out, n_in), np.float64)
    scale = n_in / n_out
    for i in range(n_out):
        src = max((i + 0.5) * scale - 0.5, 0.0)
        i0 = min(int(math.floor(src)), n_in - 1)
        i1 = min(i0 + 1, n_in - 1)
        w1 = src - i0
        m[i, i0] += 1.0 - w1
        m[i, i1] += w1
    return m


@lru_cache(maxsize=256)
def _avgpool_matrix(n_in: int, n_out: int) -> np.ndarray:
    """[n_out, n_in] weights of 1-D nn.AdaptiveAvgPool (bins floor(i*n/o) .. ceil((i+1)*n/o))."""
    m = np.zeros((n_out, n_in), np.float64)
    for i in range(n_out):
        start = (i * n_in) // n_out
        end = -((-(i + 1) * n_in) // n_out)
        m[i, start:end] = 1.0 / (end - start)
    return m


def _separable(x, mh: np.ndarray, mw: np.ndarray):
    dt = x.dtype
    x = jnp.einsum("oh,...hwc->...owc", jnp.asarray(mh, dt), x)
    return jnp.einsum("pw,...owc->...opc", jnp.asarray(mw, dt), x)


def resize_bilinear(x, size: Sequence[int]):
    """Bilinear resize of NHWC `x` [..., H, W, C] to `size` = (H', W').

    Exactly PyTorch's `F.interpolate(mode="bilinear", align_corners=False)` with `size=` (no
    antialiasing, so downsampling samples 2x2 neighbours; source index (i + 0.5) * in / out - 0.5
    clamped at 0). Written as two small matrix products (static weights), which is also how it
    runs fastest on accelerators. `jax.image.resize` differs when downsampling (antialias).
    """
    h, w = x.shape[-3], x.shape[-2]
    oh, ow = int(size[0]), int(size[1])
    if (oh, ow) == (h, w):
        return x
    return _separable(x, _bilinear_matrix(h, oh), _bilinear_matrix(w, ow))


def adaptive_avg_pool(x, size: Sequence[int]):
    """PyTorch `nn.AdaptiveAvgPool2d(size)` on NHWC `x` [..., H, W, C] -> [..., H', W', C]."""
    h, w = x.shape[-3], x.shape[-2]
    oh, ow = int(size[0]), int(size[1])
    if (oh, ow) == (h, w):
        return x
    return _separable(x, _avgpool_matrix(h, oh), _avgpool_matrix(w, ow))


# --------------------------------------------------------------------------
# Attention building blocks
# --------------------------------------------------------------------------


class Attention(nn.Module):
    """Multi-head attention with separate q/k/v/out Linear layers (PyTorch shapes).

    q [B, Nq, D], kv [B, Nk, D] -> [B, Nq, D]. Dropout (`dropout`) on the attention weights.
    """

    num_heads: int
    dropout: float = 0.0
    kernel_init: Any = _xavier
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, q, kv, train: bool = False):
        d = q.shape[-1]
        if d % self.num_heads:
            raise ValueError(f"attention width {d} is not divisible by num_heads={self.num_heads}")
        dense = lambda name: nn.Dense(d, kernel_init=self.kernel_init, dtype=self.dtype, name=name)  # noqa: E731
        hd = d // self.num_heads
        split = lambda t: t.reshape(*t.shape[:-1], self.num_heads, hd)  # noqa: E731
        qh, kh, vh = split(dense("query")(q)), split(dense("key")(kv)), split(dense("value")(kv))
        logits = jnp.einsum("...qhd,...khd->...hqk", qh, kh) / math.sqrt(hd)
        weights = jax.nn.softmax(logits.astype(jnp.float32), axis=-1).astype(self.dtype)
        weights = nn.Dropout(self.dropout, deterministic=not train)(weights)
        out = jnp.einsum("...hqk,...khd->...qhd", weights, vh).reshape(*q.shape[:-1], d)
        return dense("out")(out)


class GPTBlock(nn.Module):
    """Pre-LN transformer block of the TransFuser GPT (ReLU MLP, expansion `block_exp`)."""

    num_heads: int
    block_exp: int = 4
    dropout: float = 0.1
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x, train: bool = False):
        d = x.shape[-1]
        drop = lambda: nn.Dropout(self.dropout, deterministic=not train)  # noqa: E731
        ln = lambda name: nn.LayerNorm(epsilon=1e-5, dtype=self.dtype, name=name)  # noqa: E731
        h = ln("ln1")(x)
        x = x + drop()(Attention(self.num_heads, self.dropout, _gpt_init, self.dtype, name="attn")(h, h, train))
        h = ln("ln2")(x)
        h = nn.Dense(self.block_exp * d, kernel_init=_gpt_init, dtype=self.dtype, name="mlp_fc1")(h)
        h = nn.Dense(d, kernel_init=_gpt_init, dtype=self.dtype, name="mlp_fc2")(nn.relu(h))
        return x + drop()(h)


class GPT(nn.Module):
    """TransFuser fusion transformer: image and LiDAR anchor maps (same channels C) in, same out.

    image [B, hi, wi, C], lidar [B, hl, wl, C] -> (image', lidar') of the same shapes.
    Tokens: image row-major then LiDAR row-major; learned pos-emb [1, hi*wi + hl*wl, C] (zeros).
    """

    num_layers: int
    num_heads: int
    block_exp: int = 4
    dropout: float = 0.1
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, image, lidar, train: bool = False):
        b, hi, wi, c = image.shape
        _, hl, wl, _ = lidar.shape
        tokens = jnp.concatenate([image.reshape(b, hi * wi, c), lidar.reshape(b, hl * wl, c)], axis=1)
        pos = self.param("pos_emb", nn.initializers.zeros, (1, tokens.shape[1], c), jnp.float32)
        x = nn.Dropout(self.dropout, deterministic=not train)(tokens + pos.astype(self.dtype))
        for i in range(self.num_layers):
            x = GPTBlock(self.num_heads, self.block_exp, self.dropout, self.dtype, name=f"block{i}")(x, train)
        x = nn.LayerNorm(epsilon=1e-5, dtype=self.dtype, name="ln_f")(x)
        return x[:, : hi * wi].reshape(b, hi, wi, c), x[:, hi * wi:].reshape(b, hl, wl, c)


class TransformerDecoderLayer(nn.Module):
    """`torch.nn.TransformerDecoderLayer` defaults: post-norm, ReLU, eps 1e-5, no masks.

    x [B, Nq, D], memory [B, Nk, D] -> [B, Nq, D].
    """

    num_heads: int
    d_ffn: int
    dropout: float = 0.0
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x, memory, train: bool = False):
        d = x.shape[-1]
        drop = lambda: nn.Dropout(self.dropout, deterministic=not train)  # noqa: E731
        ln = lambda name: nn.LayerNorm(epsilon=1e-5, dtype=self.dtype, name=name)  # noqa: E731
        x = ln("norm1")(x + drop()(Attention(self.num_heads, self.dropout, dtype=self.dtype, name="self_attn")(
            x, x, train)))
        x = ln("norm2")(x + drop()(Attention(self.num_heads, self.dropout, dtype=self.dtype,
                                             name="cross_attn")(x, memory, train)))
        h = nn.Dense(self.d_ffn, kernel_init=_torch_default_init, dtype=self.dtype, name="linear1")(x)
        h = drop()(nn.relu(h))
        h = nn.Dense(d, kernel_init=_torch_default_init, dtype=self.dtype, name="linear2")(h)
        return ln("norm3")(x + drop()(h))


# --------------------------------------------------------------------------
# Heads
# --------------------------------------------------------------------------


class AgentHead(nn.Module):
    """Agent boxes from agent tokens [B, A, D] -> states [B, A, 5] (x, y, heading, length, width;
    ego frame, metres / rad; x, y = tanh * `xy_range`, heading = tanh * pi), logits [B, A]."""

    d_ffn: int
    xy_range: float = 32.0
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, tokens):
        h = nn.Dense(self.d_ffn, kernel_init=_torch_default_init, dtype=self.dtype, name="states_fc1")(tokens)
        s = nn.Dense(5, kernel_init=_torch_default_init, dtype=self.dtype, name="states_fc2")(nn.relu(h))
        s = s.astype(jnp.float32)
        xy = jnp.tanh(s[..., :2]) * self.xy_range
        heading = jnp.tanh(s[..., 2:3]) * jnp.pi
        states = jnp.concatenate([xy, heading, s[..., 3:]], axis=-1)
        logits = nn.Dense(1, kernel_init=_torch_default_init, dtype=self.dtype, name="label")(tokens)
        return states, logits[..., 0].astype(jnp.float32)


class TransfuserTrajectoryHead(nn.Module):
    """Plain Transfuser trajectory head (the MLP baseline of the ablations).

    ego token [B, 1, D] or [B, D] -> poses [B, num_poses, 3] (x, y in metres, heading = tanh * pi;
    ego frame of the current rear axle): Linear D->d_ffn, ReLU, Linear d_ffn->num_poses*3.
    """

    num_poses: int = 8
    d_ffn: int = 1024
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, ego_token):
        x = ego_token.reshape(ego_token.shape[0], -1)
        h = nn.Dense(self.d_ffn, kernel_init=_torch_default_init, dtype=self.dtype, name="fc1")(x)
        out = nn.Dense(self.num_poses * 3, kernel_init=_torch_default_init, dtype=self.dtype, name="fc2")(nn.relu(h))
        out = out.astype(jnp.float32).reshape(x.shape[0], self.num_poses, 3)
        return jnp.concatenate([out[..., :2], jnp.tanh(out[..., 2:]) * jnp.pi], axis=-1)


# --------------------------------------------------------------------------
# The encoder
# --------------------------------------------------------------------------


def _conv(features, k, name, dtype):
    return nn.Conv(features, (k, k), padding=[(k // 2, k // 2)] * 2, kernel_init=_torch_default_init,
                   dtype=dtype, name=name)


def _check_features(features: Mapping[str, Any], config: Config):
    d = config.data
    expected = {
        "camera": (d.camera_height, d.camera_width, 3),
        "lidar_bev": (d.lidar_resolution, d.lidar_resolution, None),
        "ego_status": (8,),
    }
    batch = None
    for name, tail in expected.items():
        if name not in features:
            raise KeyError(f"TransfuserEncoder: features has no {name!r} (got keys {sorted(features)}); "
                           "expected camera [B, H, W, 3], lidar_bev [B, R, R, C], ego_status [B, 8]")
        shape = tuple(features[name].shape)
        ok = len(shape) == len(tail) + 1 and all(t is None or s == t for s, t in zip(shape[1:], tail))
        if not ok:
            want = "[B, " + ", ".join("C" if t is None else str(t) for t in tail) + "]"
            raise ValueError(f"TransfuserEncoder: features[{name!r}] has shape {shape}, expected {want} "
                             f"(from config.data; NHWC)")
        if batch is None:
            batch = shape[0]
        elif shape[0] != batch:
            raise ValueError(f"TransfuserEncoder: features[{name!r}] has batch {shape[0]}, camera has {batch}")


class TransfuserEncoder(nn.Module):
    """Transfuser camera + LiDAR encoder with the agent and BEV-semantic heads.

    Attributes:
      config: the full :class:`resad_jax.config.Config` (reads `data.*` sizes, `model.d_model`,
        `model.num_heads`, `model.dtype`, `model.encoder.*`).

    `__call__(features, train=False)`:
      features: dict with `camera` float [B, camera_height, camera_width, 3] in [0, 1],
        `lidar_bev` float [B, R, R, 1] (R = lidar_resolution, index [x_bin, y_bin]),
        `ego_status` float [B, 8] (command one-hot 4, vx, vy, ax, ay; ego frame, raw units).
      train: BatchNorm batch statistics (apply with `mutable=["batch_stats"]`) and dropout
        (needs `rngs={"dropout": key}` when `encoder.gpt_dropout` or `tf_dropout` > 0).

    Returns the context dict (float32):
      bev_feature         [B, S, S, D]  DiffusionDrive's cross_bev_feature (S = bev_feature_size)
      agent_tokens        [B, A, D]     (A = data.num_agents)
      ego_token           [B, 1, D]     the trajectory query after the transformer decoder
      scene_tokens        [B, N, D]     keyval tokens (N = h*w of the fused map + 1 status token,
                                        status last), pos-emb added
      ego_status          [B, 8]        the input, as float32
      agent_states        [B, A, 5]     x, y, heading, length, width (ego frame)
      agent_logits        [B, A]        agent existence logits
      bev_semantic_logits [B, Hs, Ws, C] (data.bev_height, data.bev_width, data.bev_num_classes)
    """

    config: Config

    @nn.compact
    def __call__(self, features: Mapping[str, Any], train: bool = False) -> dict:
        cfg, ecfg, dcfg = self.config, self.config.model.encoder, self.config.data
        dt = _dtype(cfg.model.dtype)
        d_model = cfg.model.d_model
        _check_features(features, cfg)
        camera = jnp.asarray(features["camera"], dt)
        lidar = jnp.asarray(features["lidar_bev"], dt)
        status = jnp.asarray(features["ego_status"], jnp.float32)
        batch = camera.shape[0]

        image_enc = ResNet(ecfg.image_backbone, ecfg.width_multiplier, dtype=dt, name="image_encoder")
        lidar_enc = ResNet(ecfg.lidar_backbone, ecfg.width_multiplier, dtype=dt, name="lidar_encoder")

        with jax.named_scope("stem"):
            img, lid = image_enc.stem(camera, train), lidar_enc.stem(lidar, train)
        for i in range(4):
            with jax.named_scope(f"stage{i}"):
                img = image_enc.stage(i, img, train)
                lid = lidar_enc.stage(i, lid, train)
            img, lid = self._fuse(i, img, lid, train, dt)
        fused = lid  # [B, h, w, c4]: transformer_decoder_join=True
        return self._heads(fused, status, batch, train, dt)

    def _fuse(self, i, img, lid, train, dt):
        """TransFuser fusion after stage i: pooled tokens through a GPT, resized back, added."""
        ecfg = self.config.model.encoder
        img_ch = lid_ch = stage_widths(ecfg.width_multiplier)
        with jax.named_scope(f"fusion{i}"):
            img_emb = adaptive_avg_pool(img, (ecfg.img_vert_anchors, ecfg.img_horz_anchors))
            lid_emb = adaptive_avg_pool(lid, (ecfg.lidar_vert_anchors, ecfg.lidar_horz_anchors))
            lid_emb = _conv(img_ch[i], 1, f"lidar_channel_to_img_{i}", dt)(lid_emb)
            img_out, lid_out = GPT(ecfg.gpt_layers, ecfg.gpt_heads, ecfg.gpt_block_exp, ecfg.gpt_dropout, dt,
                                   name=f"transformer_{i}")(img_emb, lid_emb, train)
            lid_out = _conv(lid_ch[i], 1, f"img_channel_to_lidar_{i}", dt)(lid_out)
            img = img + resize_bilinear(img_out, img.shape[1:3])
            lid = lid + resize_bilinear(lid_out, lid.shape[1:3])
        return img, lid

    def _heads(self, fused, status, batch, train, dt):
        """BEV FPN, keyval tokens, cross_bev_feature, transformer decoder and the aux heads."""
        cfg, ecfg, dcfg = self.config, self.config.model.encoder, self.config.data
        d_model = cfg.model.d_model
        fh, fw = fused.shape[1:3]

        # BEV FPN (top-down on the LiDAR branch).
        s = ecfg.bev_feature_size
        ch = ecfg.bev_features_channels
        p5 = nn.relu(_conv(ch, 1, "c5_conv", dt)(fused))
        up = ecfg.bev_upsample_factor
        p4 = nn.relu(_conv(ch, 3, "up_conv5", dt)(resize_bilinear(p5, (fh * up, fw * up))))
        bev_upscale = nn.relu(_conv(ch, 3, "up_conv4", dt)(resize_bilinear(p4, (s, s))))  # [B, S, S, ch]

        # Keyval tokens: fused BEV + status, with learned positional embedding.
        bev_tokens = _conv(d_model, 1, "bev_downscale", dt)(fused).reshape(batch, fh * fw, d_model)
        status_token = nn.Dense(d_model, kernel_init=_torch_default_init, dtype=dt, name="status_encoding")(
            status.astype(dt))[:, None]
        keyval = jnp.concatenate([bev_tokens, status_token], axis=1)
        keyval_emb = self.param("keyval_embedding", nn.initializers.normal(1.0), (fh * fw + 1, d_model), jnp.float32)
        keyval = keyval + keyval_emb.astype(dt)[None]

        # DiffusionDrive cross_bev_feature (bev_proj: Linear(D + ch -> D), ReLU, LayerNorm).
        kv_map = resize_bilinear(keyval[:, :-1].reshape(batch, fh, fw, d_model), (s, s))
        cross = jnp.concatenate([kv_map, bev_upscale], axis=-1)
        cross = nn.Dense(d_model, kernel_init=_torch_default_init, dtype=dt, name="bev_proj")(cross)
        cross = nn.LayerNorm(epsilon=1e-5, dtype=dt, name="bev_proj_ln")(nn.relu(cross))

        # Transformer decoder: 1 ego query + A agent queries over the keyval tokens.
        num_agents = dcfg.num_agents
        query_emb = self.param("query_embedding", nn.initializers.normal(1.0), (1 + num_agents, d_model), jnp.float32)
        q = jnp.broadcast_to(query_emb.astype(dt)[None], (batch, 1 + num_agents, d_model))
        for i in range(ecfg.tf_num_layers):
            q = TransformerDecoderLayer(cfg.model.num_heads, ecfg.tf_d_ffn, ecfg.tf_dropout, dt,
                                        name=f"tf_decoder_{i}")(q, keyval, train)
        ego_token, agent_tokens = q[:, :1], q[:, 1:]

        agent_states, agent_logits = AgentHead(ecfg.tf_d_ffn, dcfg.bev_radius_m, dt, name="agent_head")(agent_tokens)

        sem = nn.relu(_conv(ch, 3, "bev_semantic_conv1", dt)(bev_upscale))
        sem = _conv(dcfg.bev_num_classes, 1, "bev_semantic_conv2", dt)(sem)
        sem = resize_bilinear(sem, (dcfg.bev_height, dcfg.bev_width))

        f32 = lambda t: t.astype(jnp.float32)  # noqa: E731
        return {
            "bev_feature": f32(cross),
            "agent_tokens": f32(agent_tokens),
            "ego_token": f32(ego_token),
            "scene_tokens": f32(keyval),
            "ego_status": status,
            "agent_states": agent_states,
            "agent_logits": agent_logits,
            "bev_semantic_logits": f32(sem),
        }


# --------------------------------------------------------------------------
# Helpers over explicit variables
# --------------------------------------------------------------------------


def example_features(config: Config, batch_size: int = 2, key=None) -> dict:
    """Random encoder inputs of the config's shapes (float32): camera, lidar_bev, ego_status."""
    key = jax.random.PRNGKey(0) if key is None else key
    k1, k2, k3 = jax.random.split(key, 3)
    d = config.data
    return {
        "camera": jax.random.uniform(k1, (batch_size, d.camera_height, d.camera_width, 3), jnp.float32),
        "lidar_bev": jax.random.uniform(k2, (batch_size, d.lidar_resolution, d.lidar_resolution, 1), jnp.float32),
        "ego_status": jax.random.normal(k3, (batch_size, 8), jnp.float32),
    }


def count_params(tree) -> int:
    """Number of scalars in a pytree of arrays or ShapeDtypeStructs."""
    return int(sum(int(np.prod(x.shape)) for x in jax.tree_util.tree_leaves(tree)))


def _check_same_leaves(want, got, structure_error, shape_error) -> None:
    """Raises ValueError unless pytrees `want` and `got` have the same leaf paths and shapes.

    `structure_error(diff)` / `shape_error(path, want_shape, got_shape)` build the messages."""
    want_shapes = {jax.tree_util.keystr(k): tuple(np.shape(v)) for k, v in jax.tree_util.tree_leaves_with_path(want)}
    got_shapes = {jax.tree_util.keystr(k): tuple(np.shape(v)) for k, v in jax.tree_util.tree_leaves_with_path(got)}
    if want_shapes.keys() != got_shapes.keys():
        raise ValueError(structure_error(sorted(set(want_shapes) ^ set(got_shapes))[:6]))
    for k, shp in want_shapes.items():
        if shp != got_shapes[k]:
            raise ValueError(shape_error(k, shp, got_shapes[k]))


def replace_backbone(variables: Mapping[str, Any], resnet_variables: Mapping[str, Any],
                     branch: str = "image_encoder", path: Sequence[str] = ()) -> dict:
    """Returns `variables` with one ResNet branch replaced (e.g. ImageNet weights from
    :func:`resad_jax.model.resnet.import_torch_resnet`).

    Args:
      variables: {"params", "batch_stats"} containing the encoder at `path` (e.g. ("encoder",)).
      resnet_variables: {"params", "batch_stats"} of a ResNet of the same architecture and width.
      branch: "image_encoder" or "lidar_encoder".
    Raises ValueError naming the first leaf whose shape differs.
    """
    if branch not in ("image_encoder", "lidar_encoder"):
        raise ValueError(f"replace_backbone: branch must be 'image_encoder' or 'lidar_encoder', got {branch!r}")
    out = {}
    for col in ("params", "batch_stats"):
        tree = jax.tree_util.tree_map(lambda x: x, dict(variables[col]))  # shallow-safe copy
        node = tree
        for p in path:
            node[p] = dict(node[p])
            node = node[p]
        old, new = node[branch], resnet_variables[col]
        _check_same_leaves(
            old, new,
            structure_error=lambda diff: f"replace_backbone: {col} of {branch} and the given ResNet differ in "
                                         f"structure (e.g. {diff}); depth must match",
            shape_error=lambda k, want, got: f"replace_backbone: {col}{k} of {branch} has shape {want}, the given "
                                             f"ResNet has {got} (width multiplier / input channels differ?)")
        node[branch] = jax.tree_util.tree_map(jnp.asarray, new)
        out[col] = tree
    return out


# --------------------------------------------------------------------------
# PyTorch (NAVSIM TransFuser / DiffusionDrive) checkpoint import
# --------------------------------------------------------------------------


def import_torch_transfuser(state_dict: Mapping[str, Any], config: Config, prefix: str = "") -> dict:
    """Maps the encoder part of a NAVSIM TransFuser / DiffusionDrive `V2TransfuserModel` state dict
    onto :class:`TransfuserEncoder` variables for `config`.

    Args:
      state_dict: name -> torch tensor or numpy array. Keys as in the PyTorch model
        (`_backbone.image_encoder.*`, `_backbone.transformers.{i}.*`, `_tf_decoder.layers.{l}.*`,
        `_keyval_embedding.weight`, `bev_proj.{0,2}.*`, ...). Keys of other parts (e.g.
        `_trajectory_head.*`) are ignored.
      config: the config the variables are for; every shape is checked against it.
      prefix: stripped from the keys (a Lightning checkpoint of the agent uses
        "agent._transfuser_model.").

    Returns {"params", "batch_stats"} (float32 numpy). Raises KeyError naming a missing key and
    ValueError naming a key whose shape does not fit `config`.
    """
    sd = {k[len(prefix):]: v for k, v in state_dict.items() if k.startswith(prefix)}

    def get(key):
        if key not in sd:
            raise KeyError(f"import_torch_transfuser: missing '{prefix}{key}' in the state dict")
        return _to_numpy(sd[key]).astype(np.float32)

    def linear(key):
        return {"kernel": get(key + ".weight").T, "bias": get(key + ".bias")}

    def conv(key):
        return {"kernel": np.transpose(get(key + ".weight"), (2, 3, 1, 0)), "bias": get(key + ".bias")}

    def ln(key):
        return {"scale": get(key + ".weight"), "bias": get(key + ".bias")}

    def mha(key):  # nn.MultiheadAttention: stacked in_proj (q, k, v) + out_proj
        w, b = get(key + ".in_proj_weight"), get(key + ".in_proj_bias")
        d = w.shape[1]
        out = {n: {"kernel": w[i * d:(i + 1) * d].T, "bias": b[i * d:(i + 1) * d]}
               for i, n in enumerate(("query", "key", "value"))}
        out["out"] = linear(key + ".out_proj")
        return out

    ecfg = config.model.encoder
    params, stats = {}, {}
    for branch in ("image_encoder", "lidar_encoder"):
        rv = import_torch_resnet(sd, prefix=f"_backbone.{branch}.", strict=False)
        params[branch], stats[branch] = rv["params"], rv["batch_stats"]
    for i in range(4):
        g = f"_backbone.transformers.{i}"
        t = {"pos_emb": get(g + ".pos_emb"), "ln_f": ln(g + ".ln_f")}
        for l in range(ecfg.gpt_layers):
            b = f"{g}.blocks.{l}"
            t[f"block{l}"] = {
                "ln1": ln(b + ".ln1"), "ln2": ln(b + ".ln2"),
                "attn": {"query": linear(b + ".attn.query"), "key": linear(b + ".attn.key"),
                         "value": linear(b + ".attn.value"), "out": linear(b + ".attn.proj")},
                "mlp_fc1": linear(b + ".mlp.0"), "mlp_fc2": linear(b + ".mlp.2"),
            }
        params[f"transformer_{i}"] = t
        params[f"lidar_channel_to_img_{i}"] = conv(f"_backbone.lidar_channel_to_img.{i}")
        params[f"img_channel_to_lidar_{i}"] = conv(f"_backbone.img_channel_to_lidar.{i}")
    for name in ("c5_conv", "up_conv5", "up_conv4"):
        params[name] = conv(f"_backbone.{name}")
    params["bev_downscale"] = conv("_bev_downscale")
    params["status_encoding"] = linear("_status_encoding")
    params["keyval_embedding"] = get("_keyval_embedding.weight")
    params["query_embedding"] = get("_query_embedding.weight")
    params["bev_proj"] = linear("bev_proj.0")
    params["bev_proj_ln"] = ln("bev_proj.2")
    for l in range(ecfg.tf_num_layers):
        k = f"_tf_decoder.layers.{l}"
        params[f"tf_decoder_{l}"] = {
            "self_attn": mha(k + ".self_attn"), "cross_attn": mha(k + ".multihead_attn"),
            "linear1": linear(k + ".linear1"), "linear2": linear(k + ".linear2"),
            "norm1": ln(k + ".norm1"), "norm2": ln(k + ".norm2"), "norm3": ln(k + ".norm3"),
        }
    params["agent_head"] = {"states_fc1": linear("_agent_head._mlp_states.0"),
                            "states_fc2": linear("_agent_head._mlp_states.2"),
                            "label": linear("_agent_head._mlp_label.0")}
    params["bev_semantic_conv1"] = conv("_bev_semantic_head.0")
    params["bev_semantic_conv2"] = conv("_bev_semantic_head.2")
    variables = {"params": params, "batch_stats": stats}

    # Check every shape against the config's encoder.
    d = config.data
    feats = {"camera": jax.ShapeDtypeStruct((1, d.camera_height, d.camera_width, 3), jnp.float32),
             "lidar_bev": jax.ShapeDtypeStruct((1, d.lidar_resolution, d.lidar_resolution,
                                                variables["params"]["lidar_encoder"]["conv1"]["kernel"].shape[2]),
                                               jnp.float32),
             "ego_status": jax.ShapeDtypeStruct((1, 8), jnp.float32)}
    want = jax.eval_shape(TransfuserEncoder(config).init, jax.random.PRNGKey(0), feats)
    _check_same_leaves(
        dict(want), variables,
        structure_error=lambda diff: f"import_torch_transfuser: the checkpoint's structure does not fit the "
                                     f"config (differences: {diff}; check backbones, gpt_layers, tf_num_layers)",
        shape_error=lambda k, want_shape, got: f"import_torch_transfuser: {k} has shape {got} in the checkpoint, "
                                               f"the config expects {want_shape}")
    return variables
