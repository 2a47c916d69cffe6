"""Diffusion decoder and ranker: grid_sample vs a float64 numpy reference, vmap over K == loop,
mode independence, jit == eager, ranker selection score."""

import math
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from configs import resad_tiny  # noqa: E402
from resad_jax.model import decoder as dec  # noqa: E402
from resad_jax.model import ranker as rk  # noqa: E402
from resad_jax.model.resad import default_prnorm  # noqa: E402


def grid_sample_reference(value, grid):
    """PyTorch grid_sample(bilinear, zeros, align_corners=False) in float64 loops. value [H, W, C]."""
    value = np.asarray(value, np.float64)
    h, w, c = value.shape
    g = np.asarray(grid, np.float64).reshape(-1, 2)
    out = np.zeros((len(g), c))
    for n, (u, v) in enumerate(g):
        x = ((u + 1) * w - 1) / 2
        y = ((v + 1) * h - 1) / 2
        x0, y0 = math.floor(x), math.floor(y)
        for xi in (x0, x0 + 1):
            for yi in (y0, y0 + 1):
                wgt = (1 - abs(x - xi)) * (1 - abs(y - yi))
                if 0 <= xi < w and 0 <= yi < h:
                    out[n] += wgt * value[yi, xi]
    return out.reshape(np.shape(grid)[:-1] + (c,))


def test_grid_sample_matches_numpy_reference():
    rng = np.random.default_rng(0)
    value = rng.normal(size=(5, 7, 3)).astype(np.float32)
    grid = rng.uniform(-1.3, 1.3, size=(4, 6, 2)).astype(np.float32)  # some points outside the map
    got = np.asarray(dec.grid_sample(jnp.asarray(value), jnp.asarray(grid)))
    np.testing.assert_allclose(got, grid_sample_reference(value, grid), rtol=1e-5, atol=1e-5)


def test_grid_sample_hand_values():
    value = np.arange(2 * 4, dtype=np.float32).reshape(2, 4, 1)  # rows 0..1, cols 0..3
    # Pixel centre of (row 1, col 2): u = (2 * 2 + 1) / 4 - 1 = 0.25, v = (2 * 1 + 1) / 2 - 1 = 0.5.
    # The map's outer corner (-1, -1) lies a half pixel outside pixel (0, 0): weight 1/4, rest zero pad.
    grid = np.array([[0.25, 0.5], [-1.0, -1.0], [0.0, 0.0], [3.0, 0.0]], np.float32)
    got = np.asarray(dec.grid_sample(jnp.asarray(value), jnp.asarray(grid)))[:, 0]
    centre = (value[0, 1, 0] + value[0, 2, 0] + value[1, 1, 0] + value[1, 2, 0]) / 4
    np.testing.assert_allclose(got, [value[1, 2, 0], value[0, 0, 0] / 4, centre, 0.0], atol=1e-6)


def test_sine_embedding_and_timestep_embedding():
    p = jnp.array([[1.5, -0.25]])
    e = np.asarray(dec.sine_position_embedding(p, 8))[0]  # 4 for y then 4 for x, dim_t = [1, 1, 100, 100]
    y, x = -0.25 * 2 * np.pi, 1.5 * 2 * np.pi
    want = [np.sin(y), np.cos(y), np.sin(y / 100), np.cos(y / 100), np.sin(x), np.cos(x), np.sin(x / 100),
            np.cos(x / 100)]
    np.testing.assert_allclose(e, want, rtol=1e-5, atol=1e-6)
    te = np.asarray(dec.timestep_embedding(jnp.array([3]), 6))[0]
    f = np.exp(-np.arange(3) * np.log(10000) / 2)
    np.testing.assert_allclose(te, np.concatenate([np.sin(3 * f), np.cos(3 * f)]), rtol=1e-5, atol=1e-6)


def stub_context(config, batch, seed=0):
    """Arrays of the encoder contract's shapes (the encoder itself is tested elsewhere)."""
    d = config.model.d_model
    s = config.model.encoder.bev_feature_size
    r = np.random.default_rng(seed)
    return {
        "bev_feature": jnp.asarray(r.normal(size=(batch, s, s, d)), jnp.float32),
        "agent_tokens": jnp.asarray(r.normal(size=(batch, config.data.num_agents, d)), jnp.float32),
        "ego_token": jnp.asarray(r.normal(size=(batch, 1, d)), jnp.float32),
        "scene_tokens": jnp.asarray(r.normal(size=(batch, 65, d)), jnp.float32),
        "ego_status": jnp.asarray(r.normal(size=(batch, 8)), jnp.float32),
    }


@pytest.fixture(scope="module")
def tiny():
    # The scene-token ranker (three inputs); the perception context is tested in test_planner_learning.py.
    import dataclasses

    c = resad_tiny.get_config()
    return dataclasses.replace(c, ranker=dataclasses.replace(c.ranker, context="scene"))


@pytest.fixture(scope="module")
def decoder_setup(tiny):
    b, k, t = 2, 5, tiny.model.num_poses
    ctx = stub_context(tiny, b)
    r = np.random.default_rng(1)
    z = jnp.asarray(r.normal(size=(b, k, t, 2)) * 2, jnp.float32)
    ts = jnp.asarray(r.integers(0, 1000, size=(b, k)), jnp.int32)
    refs = jnp.asarray(r.normal(size=(b, k, t, 2)) * 5, jnp.float32)
    prn = default_prnorm(tiny)
    module = dec.DiffusionDecoder(tiny)
    params = jax.jit(module.init)(jax.random.key(0), z, ts, refs, ctx, prn)
    apply = jax.jit(module.apply)
    return module, params, (z, ts, refs, ctx, prn), apply, apply(params, z, ts, refs, ctx, prn)


def test_decoder_shapes(tiny, decoder_setup):
    module, params, (z, ts, refs, ctx, prn), _, out = decoder_setup
    b, k, t = z.shape[:3]
    nl = tiny.model.decoder.num_layers
    assert out["residual"].shape == (b, k, nl, t, 2)
    assert out["heading"].shape == (b, k, nl, t)
    assert out["logit"].shape == (b, k, nl)
    assert np.all(np.abs(np.asarray(out["heading"])) <= np.pi)
    assert np.all(np.isfinite(np.asarray(out["residual"])))
    # The score head starts at the focal prior 0.01 in bias; the BEV attention starts uniform.
    assert set(params["params"]) == {"ego_agent_block", "mode_decoder"}


def test_vmap_over_modes_equals_loop_and_jit_equals_eager(tiny, decoder_setup):
    module, params, (z, ts, refs, ctx, prn), _, out = decoder_setup
    ego_fused = dec.EgoAgentBlock(tiny.model.d_model, tiny.model.decoder.dropout).apply(
        {"params": params["params"]["ego_agent_block"]}, ctx["ego_token"], ctx["agent_tokens"])[:, 0]
    ego_kv = ego_fused[:, None]  # the layers' cross-ego attention attends to ego' (author branch)
    one = jax.jit(dec.ModeDecoder(tiny).apply)  # the un-vmapped one-mode module, same params
    p_one = {"params": params["params"]["mode_decoder"]}
    for bi in range(z.shape[0]):
        for ki in range(z.shape[1]):
            o = one(p_one, z[bi, ki], ts[bi, ki], refs[bi, ki], ctx["bev_feature"][bi],
                    ctx["agent_tokens"][bi], ego_kv[bi], ego_fused[bi], prn)
            for name in ("residual", "heading", "logit"):
                np.testing.assert_allclose(np.asarray(out[name][bi, ki]), np.asarray(o[name]), rtol=2e-4, atol=2e-5)
    # model.decoder.ego_attention="raw": the layers attend to the raw ego token instead of ego'.
    import dataclasses

    raw_cfg = dataclasses.replace(tiny, model=dataclasses.replace(
        tiny.model, decoder=dataclasses.replace(tiny.model.decoder, ego_attention="raw")))
    raw = jax.jit(dec.DiffusionDecoder(raw_cfg).apply)(params, z, ts, refs, ctx, prn)
    o = one(p_one, z[0, 1], ts[0, 1], refs[0, 1], ctx["bev_feature"][0], ctx["agent_tokens"][0],
            ctx["ego_token"][0], ego_fused[0], prn)
    np.testing.assert_allclose(np.asarray(raw["residual"][0, 1]), np.asarray(o["residual"]), rtol=2e-4, atol=2e-5)
    assert np.abs(np.asarray(raw["residual"]) - np.asarray(out["residual"])).max() > 1e-5
    # jit == eager (one mode; the eager vmapped module is the same code and only slower).
    eager = dec.ModeDecoder(tiny).apply(p_one, z[1, 2], ts[1, 2], refs[1, 2], ctx["bev_feature"][1],
                                        ctx["agent_tokens"][1], ego_kv[1], ego_fused[1], prn)
    for name in ("residual", "heading", "logit"):
        np.testing.assert_allclose(np.asarray(eager[name]), np.asarray(out[name][1, 2]), rtol=2e-4, atol=2e-5)


def test_mode_independence(decoder_setup):
    module, params, (z, ts, refs, ctx, prn), apply, base = decoder_setup
    k = 3
    for z2, t2, r2 in ((z.at[:, k].add(1.0), ts, refs), (z, ts.at[:, k].set(7), refs), (z, ts, refs.at[:, k].add(2.0))):
        out = apply(params, z2, t2, r2, ctx, prn)
        for name in ("residual", "heading", "logit"):
            a, b_ = np.asarray(base[name]), np.asarray(out[name])
            others = [i for i in range(z.shape[1]) if i != k]
            np.testing.assert_array_equal(a[:, others], b_[:, others])
            assert np.max(np.abs(a[:, k] - b_[:, k])) > 1e-6, f"mode {k}'s {name} did not change"


def test_ranker_shapes_independence_and_selection(tiny):
    b, k, t = 2, 6, tiny.model.num_poses
    ctx = stub_context(tiny, b)
    cand = jnp.asarray(np.random.default_rng(2).normal(size=(b, k, t, 3)) * 3, jnp.float32)
    ranker = rk.Ranker(tiny)
    params = jax.jit(ranker.init)(jax.random.key(1), cand, ctx["scene_tokens"], ctx["ego_status"])
    apply = jax.jit(ranker.apply)
    out = apply(params, cand, ctx["scene_tokens"], ctx["ego_status"])
    assert set(out) == set(rk.METRICS_V1) | {"imi"}
    assert all(v.shape == (b, k) for v in out.values())
    # Each candidate is scored on its own: perturbing candidate 2 changes only its logits.
    out2 = apply(params, cand.at[:, 2].add(1.0), ctx["scene_tokens"], ctx["ego_status"])
    for m in out:
        np.testing.assert_allclose(np.delete(np.asarray(out[m]), 2, 1), np.delete(np.asarray(out2[m]), 2, 1),
                                   rtol=1e-5, atol=1e-6)
        assert np.max(np.abs(np.asarray(out[m])[:, 2] - np.asarray(out2[m])[:, 2])) > 1e-7
    # Selection score against float64 numpy.
    s = np.asarray(rk.selection_score(out, tiny))
    o = {m: np.asarray(v, np.float64) for m, v in out.items()}
    imi = o["imi"] - o["imi"].max(-1, keepdims=True)
    want = tiny.ranker.weight_imitation * (imi - np.log(np.exp(imi).sum(-1, keepdims=True)))
    for m in rk.METRICS_V1:
        want = want + getattr(tiny.ranker, f"weight_{m}") * -np.log1p(np.exp(-o[m]))
    np.testing.assert_allclose(s, want, rtol=1e-5, atol=1e-5)


def test_ranker_v2_metrics(tiny):
    import dataclasses

    c = dataclasses.replace(tiny, ranker=dataclasses.replace(tiny.ranker, metrics_version="v2"))
    ctx = stub_context(c, 1)
    cand = jnp.zeros((1, 3, c.model.num_poses, 3))
    out = jax.eval_shape(rk.Ranker(c).init_with_output, jax.random.key(0), cand, ctx["scene_tokens"],
                         ctx["ego_status"])[0]
    assert set(out) == set(rk.METRICS_V2) | {"imi"}
    assert all(v.shape == (1, 3) for v in out.values())
    with pytest.raises(KeyError, match="ddc"):
        rk.selection_score({m: jnp.zeros((1, 3)) for m in rk.METRICS_V1 + ("imi",)}, c)
