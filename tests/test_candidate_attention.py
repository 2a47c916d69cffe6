"""ranker.candidate_attention: a self-attention among a scene's candidates (GTRS's HydraTrajHead), with
the ranker cache's vocabulary left out of its keys (`model/ranker.ranker_key_mask`)."""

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
from resad_jax.model import ranker as rk  # noqa: E402
from resad_jax.model import resad  # noqa: E402
from resad_jax.training import losses as L  # noqa: E402
from resad_jax.training import ranker_cache  # noqa: E402
from test_planner_learning import _ranker_args, _stub_context  # noqa: E402


def _cfg(attention: bool, context: str = "perception"):
    c = resad_tiny.get_config()
    return dataclasses.replace(c, ranker=dataclasses.replace(c.ranker, context=context, candidate_attention=attention))


def _candidates(b, k, seed):
    r = np.random.default_rng(seed)
    t = np.arange(1, 9) * 0.5
    x = r.uniform(3, 10, (b, k, 1)) * t
    y = r.uniform(-4, 4, (b, k, 1)) * np.minimum(t / 2, 1.0)
    return jnp.asarray(np.stack([x, y, 0.1 * y], -1), jnp.float32)


def _ranker(attention: bool, k: int):
    """(config, 2-scene perception context, k candidates, params, jitted apply(params, cand, ctx, key_mask))."""
    cfg = _cfg(attention)
    ctx = _stub_context(cfg, 2, 0)
    cand = _candidates(2, k, 1)
    ranker = rk.Ranker(cfg)
    params = ranker.init(jax.random.key(0), *_ranker_args(cand, ctx))
    return cfg, ctx, cand, params, jax.jit(lambda p, c, x, m: ranker.apply(p, *_ranker_args(c, x), m))


@pytest.fixture(scope="module")
def with_attention():
    return _ranker(True, 5)


def test_without_candidate_attention_a_candidate_is_scored_alone():
    _, ctx, cand, params, apply = _ranker(False, 4)
    assert not any("self_attn" in k for k in params["params"])  # the paper's ranker: old checkpoints load
    a = apply(params, cand, ctx, None)
    b = apply(params, cand.at[:, 1:].set(_candidates(2, 3, 7)), ctx, None)
    for m in a:
        np.testing.assert_allclose(a[m][:, 0], b[m][:, 0], rtol=1e-5, atol=1e-5)


def test_with_candidate_attention_a_score_depends_on_the_other_candidates(with_attention):
    cfg, ctx, cand, params, apply = with_attention
    assert {f"layer{i}_self_attn" for i in range(cfg.ranker.num_layers)} <= set(params["params"])
    a = apply(params, cand, ctx, None)
    b = apply(params, cand.at[:, 1:].set(_candidates(2, 4, 7)), ctx, None)
    for m in a:
        assert float(jnp.max(jnp.abs(a[m][:, 0] - b[m][:, 0]))) > 1e-3, m


def test_candidate_attention_is_permutation_equivariant(with_attention):
    _, ctx, cand, params, apply = with_attention
    perm = np.array([3, 0, 4, 1, 2])
    a = apply(params, cand, ctx, None)
    b = apply(params, cand[:, perm], ctx, None)
    for m in a:
        np.testing.assert_allclose(np.asarray(a[m])[:, perm], b[m], rtol=1e-4, atol=1e-4)


def test_the_key_mask_hides_the_vocabulary(with_attention):
    """Rows of 3 body candidates + 2 vocabulary entries with the mask: the body's logits are those of the
    3 alone (as at inference); a vocabulary entry's logits depend on the body's and its own pose only."""
    _, ctx, cand, params, apply = with_attention
    mask = jnp.broadcast_to(jnp.arange(5) < 3, (2, 5))
    full = apply(params, cand, ctx, mask)
    alone = apply(params, cand[:, :3], ctx, None)
    changed = apply(params, cand.at[:, 4].set(_candidates(2, 1, 9)[:, 0]), ctx, mask)
    unmasked = apply(params, cand, ctx, None)
    for m in full:
        np.testing.assert_allclose(full[m][:, :3], alone[m], rtol=1e-4, atol=1e-4)
        np.testing.assert_allclose(full[m][:, :4], changed[m][:, :4], rtol=1e-4, atol=1e-4)
        assert float(jnp.max(jnp.abs(unmasked[m][:, :3] - alone[m]))) > 1e-3, m  # the mask is what does it


def test_ranker_key_mask_marks_the_body_candidates_of_a_cache_row():
    cfg = _cfg(True)
    k = cfg.training.num_modes
    m = np.asarray(rk.ranker_key_mask(cfg, k + 3, 2))
    assert m.shape == (2, k + 3)
    np.testing.assert_array_equal(m, np.broadcast_to(np.arange(k + 3) < k, (2, k + 3)))
    assert rk.ranker_key_mask(cfg, k, 2) is None  # body-only rows: every candidate is a key
    assert rk.ranker_key_mask(_cfg(False), k + 3, 2) is None


def test_the_cached_ranker_loss_masks_the_vocabulary_through_the_model():
    """`cached_ranker_loss` on a row of K_train body candidates + 2 vocabulary entries equals the ranker
    loss of the model's logits under `ranker_key_mask` (and not the unmasked ones): the cache path passes
    the mask on through `ResAD.rank`'s context."""
    cfg = _cfg(True, context="scene")
    cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, decoder=dataclasses.replace(
        cfg.model.decoder, dropout=0.0)))
    k, b = cfg.training.num_modes, 2
    ctx = {key: v for key, v in _stub_context(cfg, b, 3).items() if key in ("scene_tokens", "ego_status")}
    cand = _candidates(b, k + 2, 4)
    model = resad.ResAD(cfg)
    ranker = rk.Ranker(cfg)
    rp = ranker.init(jax.random.key(1), cand, ctx["scene_tokens"], ctx["ego_status"])["params"]
    variables = {"params": {"ranker": rp}, "batch_stats": {}}
    r = np.random.default_rng(5)
    targets = {m: jnp.asarray(r.uniform(size=(b, k + 2)) > 0.3, jnp.float32) for m in rk.METRICS_V1}
    imitation = jax.nn.softmax(jnp.asarray(r.normal(size=(b, k + 2)), jnp.float32), -1)
    batch = {"candidates": cand, "context": ctx, "targets": targets, "imitation": imitation}

    class _Model:
        def rank(self, variables, candidates, context, *, train, key, members=False):
            out = model.apply(variables, candidates, context, members, method=resad.ResAD.rank)
            return out

    total, _ = ranker_cache.cached_ranker_loss(variables["params"], {}, batch, jax.random.key(0), config=cfg,
                                               model=_Model())
    w = ranker_cache.step_lib.loss_weights(cfg)

    def expected(context):
        logits = model.apply(variables, cand, context, True, method=resad.ResAD.rank)
        terms = L.ranker_ensemble_loss(logits, imitation, targets)
        return float(sum(w[key] * v for key, v in terms.items()))

    masked = expected(dict(ctx, **{rk.CANDIDATE_KEY_MASK: rk.ranker_key_mask(cfg, k + 2, b)}))
    assert float(total) == pytest.approx(masked, rel=1e-5)
    assert abs(expected(ctx) - masked) > 1e-4


def _consensus_batch(n, k, seed):
    """n scenes of k straight candidates at lateral offsets; a scene's offsets are centred at a random
    lateral position, and the target is the candidate nearest to the scene's mean offset (a property of
    the set: the same pose is the target in one scene and not in another)."""
    r = np.random.default_rng(seed)
    t = np.arange(1, 9) * 0.5
    centre = r.uniform(-4, 4, (n, 1))
    off = centre + r.uniform(-3, 3, (n, k))
    x = np.broadcast_to(6.0 * t, (n, k, 8))
    y = off[..., None] * np.minimum(t / 2, 1.0)
    cand = np.stack([x, y, np.zeros_like(x)], -1).astype(np.float32)
    best = np.argmin(np.abs(off - off.mean(1, keepdims=True)), axis=1)
    return jnp.asarray(cand), jnp.asarray(best)


def test_candidate_attention_learns_a_target_that_depends_on_the_other_candidates():
    """Trained for a few hundred steps to pick the candidate nearest to its scene's consensus, the ranker
    with candidate attention picks it on unseen scenes far more often than the one that scores each
    candidate alone (which can only learn where consensus usually lies)."""
    acc = {}
    for attention in (False, True):
        cfg = _cfg(attention, context="scene")
        ctx = {key: v for key, v in _stub_context(cfg, 32, 0).items() if key in ("scene_tokens", "ego_status")}
        ctx = {key: jnp.zeros_like(v) for key, v in ctx.items()}  # the scene says nothing
        ranker = rk.Ranker(cfg)
        cand, _ = _consensus_batch(32, 6, 0)
        params = ranker.init(jax.random.key(0), cand, ctx["scene_tokens"], ctx["ego_status"])
        tx = optax.adam(1e-3)
        opt = tx.init(params)

        @jax.jit
        def step(p, o, c, best):
            def loss_fn(p):
                out = ranker.apply(p, c, ctx["scene_tokens"], ctx["ego_status"])
                return -jnp.mean(jnp.take_along_axis(jax.nn.log_softmax(out["imi"], -1), best[:, None], 1))

            v, g = jax.value_and_grad(loss_fn)(p)
            u, o = tx.update(g, o, p)
            return optax.apply_updates(p, u), o, v

        for i in range(250):
            c, best = _consensus_batch(32, 6, 1 + i)
            params, opt, _ = step(params, opt, c, best)
        c, best = _consensus_batch(32, 6, 10_000)
        picked = np.argmax(np.asarray(ranker.apply(params, c, ctx["scene_tokens"], ctx["ego_status"])["imi"]), -1)
        acc[attention] = float(np.mean(picked == np.asarray(best)))
    assert acc[True] > 0.6 and acc[True] > acc[False] + 0.25, acc

