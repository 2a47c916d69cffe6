"""ResAD entry points: shapes (tiny for real, paper config through eval_shape), parameter counts vs the
originals, mode independence, no recompiles, denoiser call count, jit == eager, ablation switches."""

import dataclasses
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from configs import resad_navsim, resad_tiny  # noqa: E402
from resad_jax import residual as residual_lib  # noqa: E402
from resad_jax.model import ranker as rk  # noqa: E402
from resad_jax.model import resad  # noqa: E402
from tests.test_decoder import stub_context  # noqa: E402


def _replace(config, **sections):
    """_replace(c, model=dict(residual_modelling=False)) -> config with those section fields set."""
    return dataclasses.replace(config, **{k: dataclasses.replace(getattr(config, k), **v) for k, v in sections.items()})


@pytest.fixture(scope="module")
def tiny():
    # The scene-token ranker (the stub context below has no agent detections); the perception
    # context of the tiny config is tested in test_planner_learning.py.
    c = resad_tiny.get_config()
    return dataclasses.replace(c, ranker=dataclasses.replace(c.ranker, context="scene"))


@pytest.fixture(scope="module")
def tiny_variables(tiny):
    # `init`'s structure with placeholder values: compiling the real init costs ~30 s of CPU; the
    # encoder and head initialisers are compiled and run in test_encoder.py and by `init_heads` below.
    return resad.placeholder_variables(tiny, scale=0.1)


def test_paper_config_shapes_and_param_counts():
    c = resad_navsim.get_config()
    v = jax.eval_shape(lambda k: resad.init(c, k), jax.random.key(0))
    table = resad.param_table(v)
    dec = v["params"]["decoder"]
    resad_only = (resad.count_params(dec["ego_agent_block"]) + resad.count_params(dec["mode_decoder"]["anchor_embedder"])
                  + resad.count_params(dec["mode_decoder"]["fusion_embed"]))
    without_ranker = table["encoder"] + table["decoder"]
    diffusiondrive = without_ranker - resad_only  # the same encoder + DiffusionDrive's head
    print(f"\nparams (paper config): encoder {table['encoder']:,}  decoder {table['decoder']:,} "
          f"(ResAD-only condition modules {resad_only:,})  ranker {table['ranker']:,}\n"
          f"  DiffusionDrive-equivalent {diffusiondrive / 1e6:.2f}M (paper 60M)  ResAD w/o ranker "
          f"{without_ranker / 1e6:.2f}M (62M)  ResAD {table['total'] / 1e6:.2f}M (68M)")
    for got, want in ((diffusiondrive, 60e6), (without_ranker, 62e6), (table["total"], 68e6)):
        assert abs(got - want) / want < 0.10, (got, want)
    feats = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), resad.example_features(c, 1))
    out = jax.eval_shape(lambda vv, f: resad._plan_impl(vv, f, jax.random.key(0), None, resad.default_prnorm(c),
                                                        200, 2), v, feats)
    assert out["candidates"].shape == (1, 200, 8, 3)
    assert out["references"].shape == out["residuals"].shape == (1, 200, 8, 2)
    assert out["trajectory"].shape == (1, 8, 3)
    assert out["scores"].shape == (1, 200) and out["index"].shape == (1,)
    assert set(out["logits"]) == set(rk.METRICS_V1) | {"imi"}


def test_plan_tiny_shapes_no_recompile_and_mode_independence(tiny, tiny_variables):
    v = tiny_variables
    b, k, t = 2, 6, tiny.model.num_poses
    feats = resad.example_features(tiny, b)
    noise = jax.random.normal(jax.random.key(5), (b, k, t, 2))
    key = jax.random.key(3)
    out = resad.plan(v, feats, key, num_modes=k, noise=noise)
    assert out["candidates"].shape == (b, k, t, 3)
    assert out["references"].shape == out["residuals"].shape == (b, k, t, 2)
    assert out["trajectory"].shape == (b, t, 3) and out["index"].shape == (b,)
    cand = np.asarray(out["candidates"])
    np.testing.assert_allclose(cand[..., :2], np.asarray(out["references"]) + np.asarray(out["residuals"]), atol=1e-5)
    np.testing.assert_array_equal(np.asarray(out["trajectory"]), cand[np.arange(b), np.asarray(out["index"])])
    np.testing.assert_allclose(np.asarray(out["scores"]), np.asarray(rk.selection_score(out["logits"], tiny)),
                               rtol=1e-5, atol=1e-5)
    assert np.asarray(out["index"]).tolist() == np.argmax(np.asarray(out["scores"]), -1).tolist()
    assert np.all(np.abs(cand[..., 2]) <= np.pi)
    # References: v0 = (vx, vy) from ego_status plus IRP noise, p(t) = v t.
    refs = np.asarray(out["references"])
    times = residual_lib.default_times()
    v_implied = refs[..., -1, :] / times[-1]
    np.testing.assert_allclose(refs, v_implied[..., None, :] * times[:, None], rtol=1e-5, atol=1e-5)
    assert np.std(v_implied[..., 0], axis=1).min() > 0.1  # perturbed

    # A second call with new values but the same shapes compiles nothing.
    before = resad.trace_counts()
    out2 = resad.plan(v, feats, jax.random.key(4), num_modes=k, noise=noise + 0.5)
    assert resad.trace_counts() == before
    # Mode independence: changing mode 3's noise changes only mode 3 (same key => same references).
    out3 = resad.plan(v, feats, key, num_modes=k, noise=noise.at[:, 3].add(0.7))
    assert resad.trace_counts() == before
    c1, c3 = cand, np.asarray(out3["candidates"])
    others = [i for i in range(k) if i != 3]
    np.testing.assert_allclose(c1[:, others], c3[:, others], rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(refs, np.asarray(out3["references"]))
    assert np.abs(c1[:, 3] - c3[:, 3]).max() > 1e-4


def test_bad_inputs_raise_with_field_names(tiny, tiny_variables):
    feats = resad.example_features(tiny, 1)
    with pytest.raises(ValueError, match="lidar_bev"):
        resad.plan(tiny_variables, dict(feats, lidar_bev=np.zeros((1, 5, 5, 1), np.float32)), jax.random.key(0))
    with pytest.raises(KeyError, match="ego_status"):
        resad.sample(tiny_variables, {k: feats[k] for k in ("camera", "lidar_bev")}, jax.random.key(0))
    with pytest.raises(ValueError, match="config"):
        resad.encode({"params": tiny_variables["params"]}, feats)
    with pytest.raises(ValueError, match="noise"):
        resad.plan(tiny_variables, feats, jax.random.key(0), num_modes=4, noise=jnp.zeros((1, 3, 8, 2)))


@pytest.fixture(scope="module")
def heads(tiny):
    """Trajectory head + ranker on a stub context (the encoder is tested in test_encoder.py)."""
    ctx = stub_context(tiny, 2, seed=3)
    ctx["ego_status"] = ctx["ego_status"].at[:, 4].set(jnp.array([6.0, 9.0])).at[:, 5].set(jnp.array([0.3, -0.2]))
    return resad.init_heads(tiny, jax.random.key(1), ctx), ctx


def test_plan_calls_denoiser_num_steps_times_and_equals_denoise_ddim_and_rank(tiny, heads, monkeypatch):
    """plan_from_context (= sample + rank) calls the denoiser num_steps times, at the DDIM timesteps,
    and equals the contract's denoise with the DDIM update written out in float64, then rank."""
    from resad_jax import diffusion

    v, ctx = heads
    calls = []
    original = resad._decode_step

    def counting(*args):
        out = original(*args)
        jax.debug.callback(lambda t: calls.append(int(t)), args[2][0, 0])
        return out

    monkeypatch.setattr(resad, "_decode_step", counting)
    k, steps = 4, 3
    noise = jax.random.normal(jax.random.key(2), (2, k, tiny.model.num_poses, 2))
    out = resad.plan_from_context(v, ctx, jax.random.key(7), num_modes=k, num_steps=steps, noise=noise)
    jax.block_until_ready(out)
    # leading spacing, 3 steps: one call per step (sorted: unordered debug callbacks may interleave)
    assert sorted(calls, reverse=True) == [666, 333, 0], calls
    monkeypatch.setattr(resad, "_decode_step", original)

    prn = resad.default_prnorm(tiny)
    sched = diffusion.make_schedule()
    refs = out["references"]
    x = np.asarray(noise, np.float64)
    for t, t_prev in ((666, 333), (333, 0), (0, -333)):
        o = resad.denoise(v, jnp.asarray(x, jnp.float32), jnp.full((2, k), t), refs, ctx, prn)
        x0 = np.clip(np.asarray(o["residual"], np.float64), -1.0, 1.0)
        a_t = float(sched.alphas_cumprod[t])
        a_prev = float(sched.alphas_cumprod[t_prev]) if t_prev >= 0 else 1.0
        eps = (x - np.sqrt(a_t) * x0) / np.sqrt(1 - a_t)
        x = np.sqrt(a_prev) * x0 + np.sqrt(1 - a_prev) * eps
    np.testing.assert_allclose(np.asarray(out["residuals"]), np.asarray(residual_lib.denormalize(x0, prn)),
                               rtol=1e-3, atol=1e-3)
    np.testing.assert_allclose(np.asarray(out["candidates"][..., 2]), np.asarray(o["heading"]), atol=1e-3)
    np.testing.assert_allclose(np.asarray(out["mode_logits"]), np.asarray(o["logit"]), atol=1e-3)
    logits = resad.rank(v, out["candidates"], ctx)
    for m in logits:
        np.testing.assert_allclose(np.asarray(logits[m]), np.asarray(out["logits"][m]), rtol=1e-4, atol=1e-4)


def test_reference_switches(tiny):
    status = jnp.array([[0, 1, 0, 0, 8.0, 0.5, 0, 0]], jnp.float32)
    key = jax.random.key(0)
    times = residual_lib.default_times()
    refs = np.asarray(resad.make_references(tiny, status, key, 5))
    assert refs.shape == (1, 5, 8, 2) and np.std(refs[0, :, -1, 0]) > 0.1
    no_irp = np.asarray(resad.make_references(_replace(tiny, residual=dict(use_perturbation=False)), status, key, 5))
    np.testing.assert_allclose(no_irp, np.broadcast_to(np.array([8.0, 0.5]) * times[:, None], (1, 5, 8, 2)), rtol=1e-6)
    vx_only = np.asarray(resad.make_references(_replace(tiny, residual=dict(use_perturbation=False, lateral_velocity=False)),
                                           status, key, 2))
    np.testing.assert_allclose(vx_only[..., 1], 0.0)
    off = np.asarray(resad.make_references(_replace(tiny, model=dict(residual_modelling=False)), status, key, 3))
    np.testing.assert_array_equal(off, 0.0)
    keep0 = np.asarray(resad.make_references(_replace(tiny, residual=dict(keep_unperturbed_mode0=True)), status, key, 3))
    np.testing.assert_allclose(keep0[0, 0], np.array([8.0, 0.5]) * times[:, None], rtol=1e-6)
    # Normalization bounds: per point (PRNorm), per axis (PRNorm off), vanilla trajectory (residual off).
    per_point = resad.default_prnorm(tiny)
    per_axis = resad.default_prnorm(_replace(tiny, residual=dict(use_prnorm=False)))
    vanilla = resad.default_prnorm(_replace(tiny, model=dict(residual_modelling=False)))
    assert np.ptp(np.asarray(per_point.r_max)[:, 0]) > 10
    np.testing.assert_allclose(np.asarray(per_axis.r_min), np.asarray(per_point.r_min).min(0, keepdims=True) + 0 * np.asarray(per_point.r_min))
    np.testing.assert_allclose(np.asarray(vanilla.r_max)[:, 0], 55.7)


@pytest.mark.parametrize("sections", [
    dict(ranker=dict(enabled=False), model=dict(residual_modelling=False), residual=dict(use_perturbation=False)),
    dict(model=dict(trajectory_head="mlp")),
])
def test_ablation_switches_plan(tiny, heads, sections):
    v0, ctx = heads
    c = _replace(tiny, **sections)
    if c.model.trajectory_head == "mlp":
        v = resad.init_heads(c, jax.random.key(1), ctx)
    else:  # the same parameter structure minus the ranker
        v = resad.bind(c, {k: p for k, p in v0["params"].items() if k != "ranker"})
    k = 5
    out = resad.plan_from_context(v, ctx, jax.random.key(2), num_modes=k)
    kk = 1 if c.model.trajectory_head == "mlp" else k
    assert out["candidates"].shape == (2, kk, 8, 3) and out["trajectory"].shape == (2, 8, 3)
    assert np.all(np.isfinite(np.asarray(out["candidates"])))
    if not c.ranker.enabled:
        assert out["logits"] == {}
        np.testing.assert_array_equal(np.asarray(out["scores"]), np.asarray(out["mode_logits"]))
        with pytest.raises(ValueError, match="ranker"):
            resad.rank(v, out["candidates"], ctx)
    if not c.model.residual_modelling:
        np.testing.assert_array_equal(np.asarray(out["references"]), 0.0)
        np.testing.assert_allclose(np.asarray(out["candidates"][..., :2]), np.asarray(out["residuals"]), atol=1e-6)
        # Trajectories in the vanilla min-max box of the raw trajectory.
        assert np.all(np.asarray(out["candidates"][..., 0]) <= 55.7 + 1e-3)
    if c.model.trajectory_head == "mlp":
        assert "decoder" not in v["params"] and "mlp_head" in v["params"]
        # TRM + PRNorm attached: trajectory = unperturbed reference + PRNorm^-1(MLP xy).
        raw = resad._module(c).apply(resad._flax_vars(v), ctx, method=resad.ResAD.mlp)
        times = residual_lib.default_times()
        ref = np.asarray(ctx["ego_status"][:, 4:6])[:, None, :] * times[:, None]
        want = ref + np.asarray(residual_lib.denormalize(raw[..., :2], resad.default_prnorm(c)))
        np.testing.assert_allclose(np.asarray(out["trajectory"][..., :2]), want, rtol=1e-5, atol=1e-4)


def test_train_forward_shapes(tiny):
    """The training-mode forward (BatchNorm batch stats, dropout) traces with the contract's shapes."""
    b, k, t = 2, 3, tiny.model.num_poses
    v = jax.eval_shape(lambda key: resad.init(tiny, key), jax.random.key(0))
    feats = jax.tree.map(jnp.asarray, resad.example_features(tiny, b))
    z = jnp.zeros((b, k, t, 2))
    ts = jnp.zeros((b, k), jnp.int32)
    cand = jnp.zeros((b, 5, t, 3))
    out, updates = jax.eval_shape(
        lambda vv: resad.train_forward(vv, feats, z, ts, z, resad.default_prnorm(tiny), jax.random.key(1), cand), v)
    assert out["ranker"]["imi"].shape == (b, 5)
    nl = tiny.model.decoder.num_layers
    assert out["decoder"]["residual"].shape == (b, k, nl, t, 2)
    assert out["decoder"]["heading"].shape == (b, k, nl, t) and out["decoder"]["logit"].shape == (b, k, nl)
    assert out["agent_states"].shape == (b, tiny.data.num_agents, 5)
    assert out["bev_semantic_logits"].shape == (b, tiny.data.bev_height, tiny.data.bev_width, tiny.data.bev_num_classes)
    assert jax.tree.structure(updates["batch_stats"]) == jax.tree.structure(v["batch_stats"])
    ctx, upd = jax.eval_shape(lambda vv: resad.encode(vv, feats, train=True, key=jax.random.key(2)), v)
    assert ctx["ego_token"].shape == (b, 1, tiny.model.d_model) and "batch_stats" in upd


def test_ranker_pick_decoder_picks_by_the_decoder_score_and_still_ranks(tiny, heads):
    """ranker.pick="decoder": the same candidates, picked by the decoder's per-mode score (M0's pick),
    while the ranker's logits are still computed; the default picks by the ranker's selection."""
    v0, ctx = heads
    key = jax.random.key(4)
    by_ranker = resad.plan_from_context(v0, ctx, key, num_modes=6)
    c = _replace(tiny, ranker=dict(pick="decoder"))
    by_decoder = resad.plan_from_context(resad.bind(c, v0["params"], v0.get("batch_stats")), ctx, key, num_modes=6)
    np.testing.assert_array_equal(np.asarray(by_decoder["candidates"]), np.asarray(by_ranker["candidates"]))
    np.testing.assert_array_equal(np.asarray(by_decoder["scores"]), np.asarray(by_decoder["mode_logits"]))
    np.testing.assert_array_equal(np.asarray(by_decoder["index"]), np.argmax(np.asarray(by_ranker["mode_logits"]), -1))
    np.testing.assert_allclose(np.asarray(by_ranker["scores"]),
                               np.asarray(resad.selection_score(by_ranker["logits"], tiny)), rtol=1e-6)
    assert set(by_decoder["logits"]) == set(by_ranker["logits"]) and by_decoder["logits"]
    assert not np.allclose(np.asarray(by_ranker["scores"]), np.asarray(by_ranker["mode_logits"]))
    traj = np.take_along_axis(np.asarray(by_decoder["candidates"]),
                              np.asarray(by_decoder["index"])[:, None, None, None], 1)[:, 0]
    np.testing.assert_array_equal(np.asarray(by_decoder["trajectory"]), traj)
