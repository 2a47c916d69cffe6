"""What makes the planner learn (issue 14): the decoder score head's loss, a ranker that sees collisions,
the sampler's first input, headings from positions, stage checks and best-checkpoint selection."""

import dataclasses
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent))
from configs import resad_tiny  # noqa: E402
from resad_jax import diffusion as diffusion_lib  # noqa: E402
from resad_jax.training import losses as L  # noqa: E402
from resad_jax import residual as residual_lib  # noqa: E402
from resad_jax import training as T  # noqa: E402
from resad_jax import experiment  # noqa: E402
from resad_jax.pdm import score as pdm_score  # noqa: E402
from resad_jax.model import ranker as rk  # noqa: E402
from resad_jax.model import resad  # noqa: E402


@pytest.fixture(scope="module")
def tiny():
    return resad_tiny.get_config()


def _stub_context(config, batch, seed=0):
    d, s = config.model.d_model, config.model.encoder.bev_feature_size
    r = np.random.default_rng(seed)
    a = config.data.num_agents
    return {
        "bev_feature": jnp.asarray(r.normal(size=(batch, s, s, d)), jnp.float32),
        "agent_tokens": jnp.asarray(r.normal(size=(batch, a, d)), jnp.float32),
        "ego_token": jnp.asarray(r.normal(size=(batch, 1, d)), jnp.float32),
        "scene_tokens": jnp.asarray(r.normal(size=(batch, 5, d)), jnp.float32),
        "ego_status": jnp.asarray(r.normal(size=(batch, 8)), jnp.float32),
        "agent_states": jnp.asarray(np.concatenate([r.normal(size=(batch, a, 2)) * 20, r.normal(size=(batch, a, 1)),
                                                    np.full((batch, a, 2), 2.0)], -1), jnp.float32),
        "agent_logits": jnp.full((batch, a), -8.0, jnp.float32),
    }


# ------------------------------------------------------------------------------------------ decoder score head


def test_focal_loss_matches_numpy_and_targets_the_closest_mode():
    logits = np.array([[0.3, -1.2, 2.0]], np.float32)
    gt = np.zeros((1, 8, 2), np.float32)
    pred = np.stack([np.full((8, 2), 3.0), np.full((8, 2), 0.5), np.full((8, 2), -2.0)])[None].astype(np.float32)
    got = float(L.mode_score_loss(jnp.asarray(logits), jnp.asarray(pred), jnp.asarray(gt)))
    y = np.array([0.0, 1.0, 0.0])  # mode 1 is closest
    p = 1 / (1 + np.exp(-logits[0].astype(np.float64)))
    ce = -(y * np.log(p) + (1 - y) * np.log(1 - p))
    pt = p * y + (1 - p) * (1 - y)
    want = np.sum((0.25 * y + 0.75 * (1 - y)) * ce * (1 - pt) ** 2)
    np.testing.assert_allclose(got, want, rtol=1e-5)


def test_decoder_score_head_loss_falls_on_a_fixed_batch(tiny):
    """The decoder's per-mode score head (the M0 pick) is trained by the train step's mode_score term."""
    b, k, t = 4, 6, tiny.model.num_poses
    ctx = _stub_context(tiny, b)
    prn = resad.default_prnorm(tiny)
    r = np.random.default_rng(3)
    z = jnp.asarray(r.normal(size=(b, k, t, 2)), jnp.float32)
    ts = jnp.asarray(r.integers(0, 1000, size=(b, k)), jnp.int32)
    refs = jnp.asarray(r.normal(size=(b, k, t, 2)) * 3, jnp.float32)
    gt = jnp.asarray(r.normal(size=(b, t, 2)) * 3, jnp.float32)
    from resad_jax.model.decoder import DiffusionDecoder

    module = DiffusionDecoder(tiny)
    params = jax.jit(module.init)(jax.random.key(0), residual_lib.denormalize(z, prn), ts, refs, ctx, prn)

    def loss_fn(p):
        out = module.apply(p, residual_lib.denormalize(z, prn), ts, refs, ctx, prn)
        return sum(L.mode_score_loss(out["logit"][:, :, i], refs + residual_lib.denormalize(out["residual"][:, :, i], prn),
                                     gt) for i in range(out["logit"].shape[2]))

    tx = optax.adam(3e-3)
    opt = tx.init(params)

    @jax.jit
    def step(p, o):
        v, g = jax.value_and_grad(loss_fn)(p)
        u, o = tx.update(g, o, p)
        return optax.apply_updates(p, u), o, v

    losses = []
    for _ in range(25):
        params, opt, v = step(params, opt)
        losses.append(float(v))
    assert losses[-1] < 0.5 * losses[0], losses


def test_train_step_has_a_mode_score_term(tiny):
    assert T.loss_weights(tiny)["mode_score"] == tiny.loss.mode_score_weight > 0


# ------------------------------------------------------------------------------------------ ranker


def _collision_batch(config, n, k, seed):
    """n scenes with one detected agent ahead and k straight candidates at lateral offsets; NC label 0 when a
    candidate passes within 2.5 m of the agent's centre."""
    r = np.random.default_rng(seed)
    ctx = _stub_context(config, n, seed)
    t = np.arange(1, 9) * 0.5
    ax = r.uniform(8, 25, n)
    ay = r.uniform(-6, 6, n)
    states = np.asarray(ctx["agent_states"]).copy()
    states[:, 0, :2] = np.stack([ax, ay], -1)
    logits = np.full((n, config.data.num_agents), -8.0, np.float32)
    logits[:, 0] = 8.0
    ctx = dict(ctx, agent_states=jnp.asarray(states, jnp.float32), agent_logits=jnp.asarray(logits))
    off = r.uniform(-8, 8, (n, k))
    speed = r.uniform(6, 10, (n, k))
    x = speed[..., None] * t
    y = np.broadcast_to(off[..., None] * np.minimum(t / 2.0, 1.0), x.shape)
    cand = np.stack([x, y, np.zeros_like(x)], -1).astype(np.float32)
    d = np.hypot(x - ax[:, None, None], y - ay[:, None, None]).min(-1)
    nc = (d > 2.5).astype(np.float32)
    return jnp.asarray(cand), ctx, jnp.asarray(nc)


def _ranker_args(c, x):
    return (c, x["scene_tokens"], x["ego_status"], x["agent_tokens"], x["bev_feature"], x["agent_states"],
            x["agent_logits"], x.get("bev_semantic_logits"), x.get("lidar_occupancy"))


def _pedestrian_map(config, xy):
    """BEV semantic logits [B, H, W, 7] (the target's layout: rows x in [0, H px), columns y) with road
    everywhere and a pedestrian on the 3x3 pixels around each of the points xy [B, 2] (metres)."""
    h, w = config.data.bev_height, config.data.bev_width
    px = 2 * config.data.lidar_range_m / w
    m = np.full((len(xy), h, w, 7), -6.0, np.float32)
    m[..., 1] = 6.0
    for i, (x, y) in enumerate(np.asarray(xy)):
        r, c = int(x // px), int(y // px + w / 2)
        m[i, max(r - 1, 0):r + 2, max(c - 1, 0):c + 2, 6] = 12.0
    return jnp.asarray(m)


def _pedestrian_batch(config, n, k, seed):
    """`_collision_batch` with the obstacle a pedestrian: only in the BEV semantic map, no detection."""
    cand, ctx, nc = _collision_batch(config, n, k, seed)
    xy = np.asarray(ctx["agent_states"])[:, 0, :2]
    ctx = dict(ctx, agent_logits=jnp.full_like(ctx["agent_logits"], -8.0), bev_semantic_logits=_pedestrian_map(config, xy))
    return cand, ctx, nc


def _train_ranker(config, steps, batch=None, seed=0, imitation="first", make_batch=None):
    """Adam (3e-3) on the ranker's metric + imitation loss (NC label from `_collision_batch`, the other
    metrics 1; imitation target candidate 0, or with imitation="pdms" the listwise softmax of the
    candidates' PDMS, which here is the NC label) for `steps` steps on fresh 16-scene x 8-candidate
    batches, or on the fixed `batch` every step. Returns (ranker, params, losses, NC-head BCE per step,
    loss on the first batch after training)."""
    ranker = rk.Ranker(config)
    make_batch = make_batch or _collision_batch
    first = batch if batch is not None else make_batch(config, 16, 8, 100)
    params = jax.jit(ranker.init)(jax.random.key(seed), *_ranker_args(*first[:2]))
    tx = optax.adam(3e-3)
    opt = tx.init(params)

    def loss_fn(p, c, x, y):
        out = ranker.apply(p, *_ranker_args(c, x))
        metric = {m: (y if m == "nc" else jnp.ones_like(y)) for m in rk.METRICS_V1}
        if imitation == "pdms":
            imi = L.pdms_imitation_targets(y, 0.1)
        else:
            imi = jax.nn.one_hot(jnp.zeros(c.shape[0], jnp.int32), c.shape[1])
        lo = L.ranker_loss(out, imi, metric)
        nc_bce = L.ranker_loss(out, imi, {"nc": y})["ranker_metric"]  # the head that needs the agents
        return lo["ranker_metric"] + lo["ranker_imitation"], nc_bce

    @jax.jit
    def step(p, o, c, x, y):
        (v, nc_bce), g = jax.value_and_grad(loss_fn, has_aux=True)(p, c, x, y)
        u, o = tx.update(g, o, p)
        return optax.apply_updates(p, u), o, v, nc_bce

    losses, nc_losses = [], []
    for i in range(steps):
        c, x, y = batch if batch is not None else make_batch(config, 16, 8, i)
        params, opt, v, nc_bce = step(params, opt, c, x, y)
        losses.append(float(v))
        nc_losses.append(float(nc_bce))
    return ranker, params, losses, nc_losses, float(loss_fn(params, *first)[0])


def test_ranker_loss_falls_on_a_fixed_batch(tiny):
    # The same shapes and config as the perception case below: its compiled train step is shared
    # (through the session's compilation cache).
    cfg = dataclasses.replace(tiny, ranker=dataclasses.replace(tiny.ranker, context="perception"))
    batch = _collision_batch(cfg, 16, 8, 0)
    _, _, losses, nc_losses, final = _train_ranker(cfg, 30, batch=batch)
    assert losses[-1] < 0.6 * losses[0], losses
    assert nc_losses[-1] < 0.6 * nc_losses[0], nc_losses  # not only the constant-target heads
    assert final < losses[-1]  # the fixed batch's loss after the last update is lower still


@pytest.mark.parametrize("context", ["perception", "scene"])
def test_ranker_ranks_the_clean_candidate_first(tiny, context):
    """Trained a few steps on scenes with a detected car ahead, the ranker (perception context) puts the
    candidate that clears the car above the one that drives into it on an unseen scene. With the scene
    tokens only (no agents, no BEV at the waypoints) it cannot, which is what the old ranker saw."""
    cfg = dataclasses.replace(tiny, ranker=dataclasses.replace(tiny.ranker, context=context))
    ranker, params, losses, _, _ = _train_ranker(cfg, 300)
    two, ctx = _through_and_clear(cfg)
    out = jax.jit(ranker.apply)(params, *_ranker_args(two, ctx))  # one compile (eager: ~4x the CPU time)
    nc_logit = np.asarray(out["nc"])
    frac = float(np.mean(nc_logit[:, 1] > nc_logit[:, 0]))
    if context == "perception":
        assert frac > 0.9, frac
        assert np.mean(losses[-10:]) < np.mean(losses[:10])
    else:
        assert frac < 0.75, frac  # blind to where the car is


def _through_and_clear(cfg, n=64):
    """Unseen scenes: a car at (x in [10, 20], y = +-5); candidate 0 swerves into it, candidate 1 drives
    straight past it (5 m clear). Neither candidate's shape alone says which is safe."""
    cand, ctx, _ = _collision_batch(cfg, n, 2, 999)
    t = np.arange(1, 9) * 0.5
    states = np.asarray(ctx["agent_states"]).copy()
    rng = np.random.default_rng(5)
    ax, ay = rng.uniform(10, 20, n), rng.choice([-5.0, 5.0], n)
    states[:, 0, :2] = np.stack([ax, ay], -1)
    ctx = dict(ctx, agent_states=jnp.asarray(states))
    xs = np.broadcast_to(8.0 * t, (n, 8))
    through = np.stack([xs, ay[:, None] * np.minimum(t / 2, 1.0), np.zeros((n, 8))], -1)
    clear = np.stack([xs, np.zeros((n, 8)), np.zeros((n, 8))], -1)
    return jnp.asarray(np.stack([through, clear], 1), jnp.float32), ctx


def test_pdms_target_teaches_the_imitation_head_to_rank_the_clean_candidate_first(tiny):
    """ranker.imitation_target="pdms": the "imi" head, trained on the listwise softmax of the candidates'
    scores instead of candidate 0 (the expert stand-in), ranks the candidate that clears the car first
    on unseen scenes; trained on the fixed candidate-0 target it cannot (the pick would follow it)."""
    cfg = dataclasses.replace(tiny, ranker=dataclasses.replace(tiny.ranker, context="perception"))
    two, ctx = _through_and_clear(cfg)
    frac = {}
    for target in ("pdms", "first"):
        ranker, params, _, _, _ = _train_ranker(cfg, 300, imitation=target)
        imi = np.asarray(jax.jit(ranker.apply)(params, *_ranker_args(two, ctx))["imi"])
        frac[target] = float(np.mean(imi[:, 1] > imi[:, 0]))
    assert frac["pdms"] > 0.9 and frac["first"] < 0.75, frac


def test_pdms_imitation_targets_hand_values_and_dispatch(tiny):
    s = np.array([[0.9, 0.5, 0.0, 0.9], [1.0, 1.0, 1.0, 1.0]])
    want = np.exp(s / 0.1) / np.exp(s / 0.1).sum(-1, keepdims=True)  # float64 reference
    got = L.pdms_imitation_targets(jnp.asarray(s, jnp.float32), 0.1)
    np.testing.assert_allclose(np.asarray(got), want, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(np.asarray(jax.jit(L.pdms_imitation_targets, static_argnums=1)(
        jnp.asarray(s, jnp.float32), 0.1)), np.asarray(got), rtol=1e-6)
    assert got[0, 0] == got[0, 3] > got[0, 1] > got[0, 2] and np.allclose(got[1], 0.25)
    with pytest.raises(ValueError, match="imitation_temperature must be > 0"):
        L.pdms_imitation_targets(jnp.asarray(s), 0.0)
    xy = jnp.asarray(np.random.default_rng(0).normal(size=(2, 4, 8, 2)), jnp.float32)
    gt = jnp.zeros((2, 8, 2), jnp.float32)
    scores = {"pdms": jnp.asarray(s, jnp.float32)}
    np.testing.assert_array_equal(np.asarray(L.ranker_imitation_targets(tiny, xy, gt, {})),
                                  np.asarray(L.imitation_targets(xy, gt)))  # the paper's default
    cfg = dataclasses.replace(tiny, ranker=dataclasses.replace(tiny.ranker, imitation_target="pdms"))
    np.testing.assert_array_equal(np.asarray(L.ranker_imitation_targets(cfg, xy, gt, scores)),
                                  np.asarray(got))
    with pytest.raises(KeyError, match="needs the scorer's 'epdms'"):
        L.ranker_imitation_targets(dataclasses.replace(cfg, scoring=dataclasses.replace(cfg.scoring, version="v2")),
                                   xy, gt, scores)


def test_semantic_at_points_hand_values_jit_and_batched(tiny):
    m = np.full((2, 32, 64, 7), -10.0, np.float32)
    m[0, 5, 40, 6] = 10.0  # row 5: x in [5, 6) m; column 40: y in [8, 9) m (1 m pixels)
    m[1, 20, 10, 3] = 10.0  # x in [20, 21), y in [-22, -21)
    pts = jnp.asarray([[[[5.5, 8.5], [5.5, 9.0], [50.0, 0.0]]], [[[20.5, -21.5], [20.5, -21.5], [-1.0, 0.0]]]],
                      jnp.float32)  # [B=2, K=1, T=3, 2]
    out = np.asarray(rk.semantic_at_points(pts, jnp.asarray(m), 32.0, substeps=1))  # at the poses only
    np.testing.assert_allclose(out[0, 0, 0, 6], 1.0, atol=1e-6)  # the pixel centre
    np.testing.assert_allclose(out[0, 0, 1, 6], 0.5 + 0.5 / 7, atol=1e-6)  # half way to a uniform pixel
    np.testing.assert_allclose(out[1, 0, 0, 3], 1.0, atol=1e-6)
    assert out[0, 0, 2].sum() == 0 and out[1, 0, 2].sum() == 0  # beyond the map / behind the ego
    # with sub-steps, a pose's value is the maximum along the segment that leads to it: the segment
    # (0, 8.5) -> (11, 8.5) crosses the pedestrian pixel at x = 5.5 (sub-step 2 of 4), its end does not
    seg = jnp.asarray([[[[0.0, 8.5], [11.0, 8.5]]]], jnp.float32)
    dense = np.asarray(rk.semantic_at_points(seg, jnp.asarray(m[:1]), 32.0, substeps=4))
    sparse = np.asarray(rk.semantic_at_points(seg, jnp.asarray(m[:1]), 32.0, substeps=1))
    np.testing.assert_allclose(dense[0, 0, 1, 6], 1.0, atol=1e-6)
    assert sparse[0, 0, 1, 6] < 0.2 and dense[0, 0, 0, 6] < 0.2
    full = np.asarray(rk.semantic_at_points(pts, jnp.asarray(m), 32.0))
    np.testing.assert_allclose(np.asarray(jax.jit(rk.semantic_at_points, static_argnums=(2, 3))(
        pts, jnp.asarray(m), 32.0, 4)), full, atol=1e-6)
    for b in range(2):  # batched = one map at a time
        np.testing.assert_allclose(np.asarray(rk.semantic_at_points(pts[b:b + 1], jnp.asarray(m[b:b + 1]), 32.0)),
                                   full[b:b + 1], atol=1e-6)


def clear_ranked_first_with_and_without(tiny, option, make_batch, undetected):
    """Trains a ranker (200 steps) with `ranker.<option>` on and off on `make_batch` scenes, and returns
    {on: the fraction of unseen `_through_and_clear` scenes, their obstacle undetected and shown only
    as `undetected(cfg, ctx, obstacle xy [B, 2])` puts it in the context, where the NC head ranks the
    clear candidate above the one through the obstacle}."""
    frac = {}
    for on in (True, False):
        cfg = dataclasses.replace(tiny, ranker=dataclasses.replace(tiny.ranker, context="perception", **{option: on}))
        ranker, params, _, _, _ = _train_ranker(cfg, 200, make_batch=make_batch)
        two, ctx = _through_and_clear(cfg)
        ctx = undetected(cfg, dict(ctx, agent_logits=jnp.full_like(ctx["agent_logits"], -8.0)),
                         np.asarray(ctx["agent_states"])[:, 0, :2])
        nc = np.asarray(jax.jit(ranker.apply)(params, *_ranker_args(two, ctx))["nc"])
        frac[on] = float(np.mean(nc[:, 1] > nc[:, 0]))
    return frac


def test_ranker_sees_a_pedestrian_only_with_the_semantic_map(tiny):
    """A pedestrian is not among the (vehicle-only) agent detections; with ranker.semantic_at_waypoints
    the ranker learns from the BEV semantic probabilities at its poses that the candidate crossing it
    collides, and ranks the clear one first on unseen scenes; without them it cannot."""
    frac = clear_ranked_first_with_and_without(
        tiny, "semantic_at_waypoints", _pedestrian_batch,
        lambda cfg, ctx, xy: dict(ctx, bev_semantic_logits=_pedestrian_map(cfg, xy)))
    assert frac[True] > 0.9 and frac[False] < 0.75, frac


def test_selection_prefers_the_clean_candidate():
    cfg = resad_tiny.get_config()
    logits = {m: jnp.asarray([[2.0, 2.0]]) for m in rk.METRICS_V1}
    logits["nc"] = jnp.asarray([[-3.0, 3.0]])  # candidate 0 predicted to collide
    logits["ep"] = jnp.asarray([[3.0, 0.0]])  # ... but it makes more progress
    logits["imi"] = jnp.asarray([[0.5, 0.0]])
    assert int(jnp.argmax(rk.selection_score(logits, cfg), -1)[0]) == 1


# ------------------------------------------------------------------------------------------ sampler


def _first_inputs(config, prnorm, n=4000, seed=0):
    """The x_t the decoder gets at the sampler's first step (captured from the real sampling loop)."""
    seen = []

    def fake_decode(variables, z_t, t, references, context, prnorm):
        jax.debug.callback(lambda z, tt: seen.append((np.asarray(z), np.asarray(tt))), z_t, t)
        zeros = jnp.zeros_like(z_t)
        return {"residual": zeros, "heading": zeros[..., 0], "logit": zeros[..., 0, 0], "layers": {}}

    import unittest.mock as mock

    variables = {"params": {}, "batch_stats": {}, "config": resad.StaticConfig(config)}
    ctx = {"ego_status": jnp.zeros((n // 8, 8), jnp.float32).at[:, 4].set(5.0)}
    with mock.patch.object(resad, "_decode_step", fake_decode):
        jax.block_until_ready(resad._sample_from_context(variables, ctx, jax.random.key(seed), 8, 2, None, prnorm))
    return seen[0]


@pytest.mark.parametrize("spacing,start,ok", [("leading", "noise", False), ("trailing", "noise", True),
                                              ("leading", "reference", True)])
def test_sampler_first_input_matches_training_input(tiny, spacing, start, ok):
    """Mean and std of the sampler's first input equal those of training inputs q_sample(x0, t, eps) at that
    t (x0 = normalized residuals of IRP references, as in training); pure noise labelled t = 500 does not."""
    cfg = dataclasses.replace(tiny, diffusion=dataclasses.replace(tiny.diffusion, spacing=spacing, sampler_start=start))
    # Residuals of a straight 5 m/s ground truth against IRP references (what the train step normalizes).
    n = 4000
    status = jnp.zeros((n, 8), jnp.float32).at[:, 4].set(5.0)
    refs = T.make_references(jax.random.key(1), status, cfg, 1)[:, 0]
    gt = residual_lib.inertial_reference(status[:, 4:6], residual_lib.default_times())
    prn = residual_lib.fit_prnorm(np.asarray(gt - refs), gamma=1.0)
    x0 = residual_lib.normalize(gt - refs, prn)
    z, t = _first_inputs(cfg, prn, n)
    t0 = int(np.unique(t)[0])
    sched = diffusion_lib.make_schedule(1000, cfg.diffusion.schedule, cfg.diffusion.beta_start, cfg.diffusion.beta_end)
    train_in = np.asarray(diffusion_lib.q_sample(sched, x0, t0, jax.random.normal(jax.random.key(2), x0.shape)))
    z = z.reshape(-1, 8, 2)
    mean_err = np.abs(z.mean(0) - train_in.mean(0)).max()
    std_ratio = np.abs(z.std(0) / train_in.std(0) - 1).max()
    matches = mean_err < 0.1 and std_ratio < 0.1
    assert matches == ok, (t0, mean_err, std_ratio)


def test_heading_from_positions_hand_values():
    xy = jnp.asarray([[1.0, 0.0], [2.0, 1.0], [2.0, 1.05], [2.0, 3.0]])
    h = np.asarray(resad.heading_from_positions(xy))
    np.testing.assert_allclose(h, [0.0, np.pi / 4, np.pi / 4, np.pi / 2], atol=1e-6)


# ------------------------------------------------------------------------------------------ stages, best


def test_ranker_without_steps_is_refused(tiny, tmp_path):
    cfg = dataclasses.replace(tiny, training=dataclasses.replace(tiny.training, ranker_steps=0))
    with pytest.raises(ValueError, match="training.ranker_steps"):
        experiment.train_and_evaluate(cfg, tmp_path / "w", model=object(), data=object())
    T.check_stages(dataclasses.replace(cfg, ranker=dataclasses.replace(cfg.ranker, enabled=False)))


def test_best_checkpoint_comes_from_the_ranker_stage(tmp_path, monkeypatch):
    """A high validation score before the ranker stage must not become the exported "best" model."""
    from train_helpers import FakeData, FakeModel, tiny_config, fake_references

    from resad_jax.checkpoint import CheckpointManager

    config = tiny_config(max_steps=4, ranker_steps=4, eval_every_steps=2, checkpoint_every_steps=2)
    config = dataclasses.replace(config, ranker=dataclasses.replace(config.ranker, enabled=True))
    monkeypatch.setattr(pdm_score, "score_candidates", lambda s, c, v: {m: jnp.ones(c.shape[:2]) for m in
                                                                ("nc", "dac", "ep", "ttc", "c")})
    monkeypatch.setattr(T.step, "ranker_metric_names", lambda c: ("nc", "dac", "ep", "ttc", "c"))
    fake_references(monkeypatch)  # no PDM-Closed compile for the cached references either

    class Data(FakeData):
        def train_iterator(self, *a):
            it = super().train_iterator(*a)
            nxt = it.__next__
            it.__class__ = type("I", (type(it),), {"__next__": lambda s: dict(nxt(), scoring=np.zeros((8, 1)))})
            return it

    scores = {2: 0.9, 4: 0.8, 6: 0.3, 8: 0.4}  # the diffusion-stage validations score higher
    steps = iter(sorted(scores))
    experiment.train_and_evaluate(config, tmp_path / "w", model=FakeModel(config), data=Data(config), progress=False,
                                  validate_fn=lambda *a: {"score": scores[next(steps)]})
    mgr = CheckpointManager(tmp_path / "w")
    assert mgr.best_step() == 8
    mgr.close()
