"""Transfuser encoder: resampling vs numpy references of PyTorch, shapes, param counts, jit == eager."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from resad_jax.config import load_config, override
from resad_jax.model import encoder as E
from tests.conftest import REPO


# --------------------------------------------------------------------------
# numpy float64 references of PyTorch's ops (written from the documented formulas)
# --------------------------------------------------------------------------


def torch_bilinear_reference(x, out_h, out_w):
    """F.interpolate(x, size=(out_h, out_w), mode="bilinear", align_corners=False) on [H, W, C]."""
    x = np.asarray(x, np.float64)
    h, w = x.shape[:2]
    out = np.zeros((out_h, out_w) + x.shape[2:], np.float64)
    for i in range(out_h):
        sy = max((i + 0.5) * h / out_h - 0.5, 0.0)
        y0 = int(sy)
        y1 = y0 + 1 if y0 < h - 1 else y0
        ly = sy - y0
        for j in range(out_w):
            sx = max((j + 0.5) * w / out_w - 0.5, 0.0)
            x0 = int(sx)
            x1 = x0 + 1 if x0 < w - 1 else x0
            lx = sx - x0
            out[i, j] = ((1 - ly) * ((1 - lx) * x[y0, x0] + lx * x[y0, x1])
                         + ly * ((1 - lx) * x[y1, x0] + lx * x[y1, x1]))
    return out


def torch_adaptive_avg_reference(x, out_h, out_w):
    x = np.asarray(x, np.float64)
    h, w = x.shape[:2]
    out = np.zeros((out_h, out_w) + x.shape[2:], np.float64)
    for i in range(out_h):
        y0, y1 = (i * h) // out_h, math.ceil((i + 1) * h / out_h)
        for j in range(out_w):
            x0, x1 = (j * w) // out_w, math.ceil((j + 1) * w / out_w)
            out[i, j] = x[y0:y1, x0:x1].mean(axis=(0, 1))
    return out


@pytest.mark.parametrize("src,dst", [((2, 8), (16, 64)), ((5, 3), (8, 7)), ((7, 9), (3, 4)), ((8, 8), (64, 64)),
                                     ((4, 6), (4, 6)), ((1, 3), (2, 5))])
def test_resize_bilinear_matches_torch_reference(src, dst):
    x = np.random.default_rng(0).normal(size=(2, *src, 3))
    got = np.asarray(E.resize_bilinear(jnp.asarray(x, jnp.float32), dst))
    want = np.stack([torch_bilinear_reference(xi, *dst) for xi in x])
    assert got.shape == (2, *dst, 3)
    np.testing.assert_allclose(got, want, atol=1e-5)


def test_resize_bilinear_hand_values():
    # PyTorch: F.interpolate([[0, 1]], size=4, mode="linear") == [0, 0.25, 0.75, 1] (edge clamped).
    x = jnp.asarray([0.0, 1.0]).reshape(1, 1, 2, 1)
    got = np.asarray(E.resize_bilinear(x, (1, 4)))[0, 0, :, 0]
    np.testing.assert_allclose(got, [0.0, 0.25, 0.75, 1.0], atol=1e-7)
    # 4 -> 2 without antialias samples the midpoints: (x0 + x1) / 2, (x2 + x3) / 2.
    x = jnp.asarray([0.0, 2.0, 10.0, 20.0]).reshape(1, 4, 1, 1)
    got = np.asarray(E.resize_bilinear(x, (2, 1)))[0, :, 0, 0]
    np.testing.assert_allclose(got, [1.0, 15.0], atol=1e-6)


@pytest.mark.parametrize("src,dst", [((16, 64), (2, 8)), ((7, 10), (3, 4)), ((8, 8), (8, 8)), ((5, 5), (2, 3))])
def test_adaptive_avg_pool_matches_torch_reference(src, dst):
    x = np.random.default_rng(1).normal(size=(2, *src, 4))
    got = np.asarray(E.adaptive_avg_pool(jnp.asarray(x, jnp.float32), dst))
    want = np.stack([torch_adaptive_avg_reference(xi, *dst) for xi in x])
    np.testing.assert_allclose(got, want, atol=1e-5)


def test_resize_against_torch_if_installed():
    torch = pytest.importorskip("torch", reason="torch is not installed: the numpy reference test covers this")
    x = np.random.default_rng(2).normal(size=(2, 3, 5, 7)).astype(np.float32)  # NCHW
    for size in [(10, 14), (3, 4), (8, 3)]:
        want = torch.nn.functional.interpolate(torch.from_numpy(x), size=size, mode="bilinear",
                                               align_corners=False).numpy()
        got = np.asarray(E.resize_bilinear(jnp.asarray(x.transpose(0, 2, 3, 1)), size)).transpose(0, 3, 1, 2)
        np.testing.assert_allclose(got, want, atol=1e-5)


# --------------------------------------------------------------------------
# The tiny encoder, for real
# --------------------------------------------------------------------------


@pytest.fixture(scope="module")
def tiny():
    cfg = load_config(REPO / "configs" / "resad_tiny.py")
    model = E.TransfuserEncoder(cfg)
    feats = E.example_features(cfg, 2, jax.random.PRNGKey(1))
    # XLA's own bit generator compiles ~3x faster than threefry on CPU (keeps the suite fast).
    variables = jax.jit(model.init)(jax.random.key(0, impl="unsafe_rbg"), feats)
    apply = jax.jit(model.apply, static_argnames=("train", "mutable"))
    return cfg, model, feats, variables, apply


def expected_shapes(cfg, b):
    d, m = cfg.data, cfg.model
    fused = (d.lidar_resolution // 32) ** 2
    s = m.encoder.bev_feature_size
    return {
        "bev_feature": (b, s, s, m.d_model),
        "agent_tokens": (b, d.num_agents, m.d_model),
        "ego_token": (b, 1, m.d_model),
        "scene_tokens": (b, fused + 1, m.d_model),
        "ego_status": (b, 8),
        "agent_states": (b, d.num_agents, 5),
        "agent_logits": (b, d.num_agents),
        "bev_semantic_logits": (b, d.bev_height, d.bev_width, d.bev_num_classes),
    }


def test_tiny_output_shapes_and_ranges(tiny):
    cfg, _, feats, variables, apply = tiny
    out = apply(variables, feats)
    assert sorted(out) == sorted(E.CONTEXT_KEYS)
    assert {k: v.shape for k, v in out.items()} == expected_shapes(cfg, 2)
    for k, v in out.items():
        assert v.dtype == jnp.float32, k
        assert np.all(np.isfinite(np.asarray(v))), k
    st = np.asarray(out["agent_states"])
    assert np.all(np.abs(st[..., :2]) <= cfg.data.bev_radius_m) and np.all(np.abs(st[..., 2]) <= np.pi)
    np.testing.assert_array_equal(np.asarray(out["ego_status"]), np.asarray(feats["ego_status"]))
    # bev_proj ends with a LayerNorm (scale 1, bias 0 at init): per-pixel zero mean, unit variance.
    bev = np.asarray(out["bev_feature"], np.float64)
    np.testing.assert_allclose(bev.mean(-1), 0.0, atol=1e-4)
    # The context depends on each input (the fusion really mixes the two sensors and the status).
    for name in ("camera", "lidar_bev", "ego_status"):
        other = dict(feats, **{name: feats[name] * 0.5 + 0.1})
        out2 = apply(variables, other)
        assert not np.allclose(np.asarray(out2["ego_token"]), np.asarray(out["ego_token"])), name


def test_jit_equals_eager_and_batched_equals_looped(tiny):
    # Eager on sample 1 alone vs jit on the batch of 2: checks jit == eager and batch independence
    # (eval mode: BatchNorm uses running statistics) with one eager pass (op-by-op compiles are slow).
    cfg, model, feats, variables, apply = tiny
    jitted = apply(variables, feats)
    eager = model.apply(variables, jax.tree_util.tree_map(lambda x: x[1:2], feats))
    for k in E.CONTEXT_KEYS:
        np.testing.assert_allclose(np.asarray(eager[k][0]), np.asarray(jitted[k][1]), atol=2e-5, rtol=1e-5,
                                   err_msg=k)


def test_train_mode_updates_batch_stats_and_uses_dropout(tiny):
    cfg, _, feats, variables, apply = tiny
    out1, upd = apply(variables, feats, train=True, mutable=("batch_stats",), rngs={"dropout": jax.random.key(3, impl="unsafe_rbg")})
    out2, _ = apply(variables, feats, train=True, mutable=("batch_stats",), rngs={"dropout": jax.random.key(4, impl="unsafe_rbg")})
    assert jax.tree_util.tree_structure(upd["batch_stats"]) == jax.tree_util.tree_structure(variables["batch_stats"])
    old = np.asarray(variables["batch_stats"]["image_encoder"]["bn1"]["mean"])
    new = np.asarray(upd["batch_stats"]["image_encoder"]["bn1"]["mean"])
    assert not np.allclose(old, new)
    assert not np.allclose(np.asarray(out1["ego_token"]), np.asarray(out2["ego_token"]))  # GPT dropout 0.1


def test_bad_features_raise_naming_the_field(tiny):
    cfg, model, feats, variables, _ = tiny
    bad = dict(feats, camera=feats["camera"][:, :, :128])
    with pytest.raises(ValueError, match="camera"):
        model.apply(variables, bad)
    with pytest.raises(KeyError, match="lidar_bev"):
        model.apply(variables, {k: v for k, v in feats.items() if k != "lidar_bev"})
    with pytest.raises(ValueError, match="ego_status"):
        model.apply(variables, dict(feats, ego_status=feats["ego_status"][:, :6]))


def test_replace_backbone_loads_resnet_weights(tiny):
    cfg, model, feats, variables, apply = tiny
    # A ResNet of the same architecture (what import_torch_resnet returns), here derived from the encoder's own.
    rv = {c: jax.tree_util.tree_map(lambda x: np.asarray(x) + 0.01, variables[c]["image_encoder"])
          for c in ("params", "batch_stats")}
    new = E.replace_backbone(variables, rv, "image_encoder")
    np.testing.assert_array_equal(np.asarray(new["params"]["image_encoder"]["conv1"]["kernel"]),
                                  np.asarray(rv["params"]["conv1"]["kernel"]))
    np.testing.assert_array_equal(np.asarray(new["params"]["lidar_encoder"]["conv1"]["kernel"]),
                                  np.asarray(variables["params"]["lidar_encoder"]["conv1"]["kernel"]))
    with pytest.raises(ValueError, match="shape"):
        E.replace_backbone(variables, rv, "lidar_encoder")  # 3 input channels vs 1
    # Inside a bigger model (resad.py keeps the encoder under "encoder"); the input is not modified.
    nested = {c: {"encoder": variables[c], "decoder": {"w": np.zeros(2)}} for c in ("params", "batch_stats")}
    new2 = E.replace_backbone(nested, rv, "image_encoder", path=("encoder",))
    np.testing.assert_array_equal(np.asarray(new2["params"]["encoder"]["image_encoder"]["bn1"]["bias"]),
                                  np.asarray(rv["params"]["bn1"]["bias"]))
    assert "decoder" in new2["params"]
    assert nested["params"]["encoder"]["image_encoder"] is variables["params"]["image_encoder"]


def test_mlp_trajectory_head():
    head = E.TransfuserTrajectoryHead(num_poses=8, d_ffn=32)
    x = jax.random.normal(jax.random.PRNGKey(0), (3, 1, 16)) * 50
    v = head.init(jax.random.PRNGKey(1), x)
    y = head.apply(v, x)
    assert y.shape == (3, 8, 3)
    assert np.all(np.abs(np.asarray(y[..., 2])) <= np.pi)
    assert E.count_params(v) == 16 * 32 + 32 + 32 * 24 + 24
    # Same MLP written out in numpy.
    p = jax.tree_util.tree_map(np.asarray, v["params"])
    h = np.maximum(np.asarray(x)[:, 0] @ p["fc1"]["kernel"] + p["fc1"]["bias"], 0)
    o = (h @ p["fc2"]["kernel"] + p["fc2"]["bias"]).reshape(3, 8, 3)
    np.testing.assert_allclose(np.asarray(y[..., :2]), o[..., :2], rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(np.asarray(y[..., 2]), np.tanh(o[..., 2]) * np.pi, rtol=1e-5, atol=1e-5)


# --------------------------------------------------------------------------
# The paper config, shapes only
# --------------------------------------------------------------------------


def original_encoder_param_count(d_model=256, d_ffn=1024, layers=3, anchors=(8 * 32, 8 * 8), gpt_layers=2,
                                 bev_ch=64, num_queries=31, keyval=65, classes=7):
    """Parameters of DiffusionDrive's V2TransfuserModel minus the trajectory head, from its module
    definitions (timm resnet34 x2 features_only, GPT x4, channel convs, FPN, _bev_downscale,
    _status_encoding, embeddings, nn.TransformerDecoder, agent head, BEV semantic head, bev_proj)."""
    resnet34 = 21_797_672 - (512 * 1000 + 1000)  # torchvision resnet34 minus fc
    lidar34 = resnet34 - 64 * 2 * 49  # in_chans=1
    lin = lambda i, o: i * o + o  # noqa: E731
    conv = lambda i, o, k: i * o * k * k + o  # noqa: E731
    gpt = 0
    for c in (64, 128, 256, 512):
        block = 4 * c + 4 * lin(c, c) + lin(c, 4 * c) + lin(4 * c, c)
        gpt += sum(anchors) * c + gpt_layers * block + 2 * c + 2 * conv(c, c, 1)
    fpn = conv(512, bev_ch, 1) + 2 * conv(bev_ch, bev_ch, 3)
    mha = 4 * lin(d_model, d_model)
    tf = layers * (2 * mha + lin(d_model, d_ffn) + lin(d_ffn, d_model) + 3 * 2 * d_model)
    head = (conv(512, d_model, 1) + lin(8, d_model) + keyval * d_model + num_queries * d_model + tf
            + lin(d_model, d_ffn) + lin(d_ffn, 5) + lin(d_model, 1)
            + conv(bev_ch, bev_ch, 3) + conv(bev_ch, classes, 1)
            + lin(d_model + bev_ch, d_model) + 2 * d_model)
    return resnet34 + lidar34 + gpt + fpn + head


def test_paper_config_shapes_and_param_count():
    cfg = load_config(REPO / "configs" / "resad_navsim.py")
    model = E.TransfuserEncoder(cfg)
    feats = jax.eval_shape(lambda: E.example_features(cfg, 2))
    variables = jax.eval_shape(model.init, jax.random.PRNGKey(0), feats)
    out = jax.eval_shape(model.apply, variables, feats)
    assert {k: v.shape for k, v in out.items()} == expected_shapes(cfg, 2)
    assert out["bev_feature"].shape == (2, 64, 64, 256) and out["scene_tokens"].shape == (2, 65, 256)
    n = E.count_params(variables["params"])
    want = original_encoder_param_count()
    print(f"\npaper-config encoder parameters: {n:,} (DiffusionDrive encoder share from its module definitions: "
          f"{want:,}; DiffusionDrive total 60M)")
    assert n == want
    assert E.count_params(variables["params"]["image_encoder"]) == 21_284_672
    assert 0.85 * 60e6 < n < 60e6


def test_width_multiplier_and_resnet18_from_config():
    cfg = load_config(REPO / "configs" / "resad_navsim.py",
                      ["model.encoder.image_backbone=resnet18", "model.encoder.width_multiplier=0.5"])
    feats = jax.eval_shape(lambda: E.example_features(cfg, 1))
    variables = jax.eval_shape(E.TransfuserEncoder(cfg).init, jax.random.PRNGKey(0), feats)
    p = variables["params"]
    assert p["image_encoder"]["layer4_1"]["conv2"]["kernel"].shape == (3, 3, 256, 256)
    assert "layer1_2" not in p["image_encoder"] and "layer1_2" in p["lidar_encoder"]
    assert p["transformer_3"]["pos_emb"].shape == (1, 8 * 32 + 8 * 8, 256)


def test_bfloat16_compute_keeps_float32_params_and_outputs():
    cfg = load_config(REPO / "configs" / "resad_tiny.py", ["model.dtype=bfloat16"])
    model = E.TransfuserEncoder(cfg)
    feats = jax.eval_shape(lambda: E.example_features(cfg, 2))
    variables = jax.eval_shape(model.init, jax.random.PRNGKey(0), feats)
    assert {x.dtype for x in jax.tree_util.tree_leaves(variables)} == {jnp.dtype(jnp.float32)}
    out = jax.eval_shape(model.apply, variables, feats)
    assert {k: v.dtype for k, v in out.items()} == {k: jnp.dtype(jnp.float32) for k in E.CONTEXT_KEYS}
    assert {k: v.shape for k, v in out.items()} == expected_shapes(cfg, 2)
