"""`ranker.ensemble`: R rankers with their own initialisation and dropout, trained side by side (the
loss the mean of theirs), picking and reporting with the mean of their logits."""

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
from test_planner_learning import _collision_batch, _ranker_args, _stub_context, _through_and_clear  # noqa: E402


def _cfg(ensemble):
    c = resad_tiny.get_config()
    return dataclasses.replace(c, ranker=dataclasses.replace(c.ranker, context="perception", ensemble=ensemble))


@pytest.fixture(scope="module")
def three():
    cfg = _cfg(3)
    return cfg, resad.init_heads(cfg, jax.random.key(0), _stub_context(cfg, 2))


def _member(tree, r):
    return jax.tree.map(lambda x: x[r], tree)


def test_members_have_own_parameters_and_the_mean_is_what_ranks(three):
    cfg, v = three
    leaves = jax.tree.leaves(v["params"]["ranker"])
    assert leaves and all(x.shape[0] == 3 for x in leaves)
    w = v["params"]["ranker"]["embed_fc1"]["kernel"]
    assert not np.allclose(w[0], w[1]) and not np.allclose(w[1], w[2])  # own initialisations
    # One ranker's tree is the member's slice: same names and shapes as without the ensemble.
    one = resad.init_heads(_cfg(1), jax.random.key(0), _stub_context(cfg, 2))
    assert jax.tree.structure(one["params"]["ranker"]) == jax.tree.structure(v["params"]["ranker"])
    assert [x.shape for x in jax.tree.leaves(one["params"]["ranker"])] == [x.shape[1:] for x in leaves]
    cand, ctx, _ = _collision_batch(cfg, 4, 5, 1)
    got = resad.rank(v, cand, ctx)
    single = rk.Ranker(cfg)
    per = [single.apply({"params": _member(v["params"]["ranker"], r)}, *_ranker_args(cand, ctx)) for r in range(3)]
    assert set(got) == set(rk.METRICS_V1) | {"imi"}
    for k in got:
        assert got[k].shape == (4, 5)
        np.testing.assert_allclose(got[k], np.mean([p[k] for p in per], 0), rtol=1e-5, atol=1e-5, err_msg=k)
    # The train-mode call returns every member; without dropout differences it is the eval stack.
    mem = resad.rank(v, cand, ctx, train=True, key=jax.random.key(1), members=True)
    assert all(mem[k].shape == (3, 4, 5) for k in mem)
    assert not np.allclose(mem["nc"][0], mem["nc"][1])
    with pytest.raises(ValueError, match="members=True"):
        resad.rank(v, cand, ctx, members=True)


def test_ensemble_loss_is_the_mean_of_member_losses_and_one_member_is_ranker_loss():
    r = np.random.default_rng(0)
    lg = {m: jnp.asarray(r.normal(size=(3, 4, 5)), jnp.float32) for m in (*rk.METRICS_V1, "imi")}
    imi = jax.nn.softmax(jnp.asarray(r.normal(size=(4, 5)), jnp.float32), -1)
    tg = {m: jnp.asarray(r.uniform(size=(4, 5)), jnp.float32) for m in rk.METRICS_V1}
    got = L.ranker_ensemble_loss(lg, imi, tg)
    per = [L.ranker_loss({k: v[i] for k, v in lg.items()}, imi, tg) for i in range(3)]
    for k in ("ranker_imitation", "ranker_metric"):
        np.testing.assert_allclose(got[k], np.mean([p[k] for p in per]), rtol=1e-6)
    one = L.ranker_ensemble_loss({k: v[:1] for k, v in lg.items()}, imi, tg)
    for k in one:
        assert float(one[k]) == float(per[0][k])
    # Each member's gradient comes from its own loss only (independent members, 1/R of the mean).
    g = jax.grad(lambda x: L.ranker_ensemble_loss(dict(lg, nc=x), imi, tg)["ranker_metric"])(lg["nc"])
    g0 = jax.grad(lambda x: L.ranker_loss(dict({k: v[0] for k, v in lg.items()}, nc=x), imi, tg)["ranker_metric"])(lg["nc"][0])
    np.testing.assert_allclose(g[0], g0 / 3, rtol=1e-5)


def test_an_ensemble_trained_through_the_model_ranks_the_clean_candidate_first(three):
    """Trained through `resad.rank(train=True, members=True)` and `ranker_ensemble_loss` on scenes with a
    detected car ahead, the ensemble's mean logits put the candidate that clears the car first, and
    every member learns it."""
    cfg, v = three
    params = v["params"]["ranker"]
    tx = optax.adam(3e-3)
    opt = tx.init(params)

    def loss(p, c, x, y, key):
        lg = resad.rank(resad.bind(cfg, dict(v["params"], ranker=p), {}), c, x, train=True, key=key, members=True)
        metric = {m: (y if m == "nc" else jnp.ones_like(y)) for m in rk.METRICS_V1}
        lo = L.ranker_ensemble_loss(lg, jax.nn.one_hot(jnp.zeros(c.shape[0], jnp.int32), c.shape[1]), metric)
        return lo["ranker_metric"] + lo["ranker_imitation"]

    @jax.jit
    def step(p, o, c, x, y, key):
        val, g = jax.value_and_grad(loss)(p, c, x, y, key)
        u, o = tx.update(g, o, p)
        return optax.apply_updates(p, u), o, val

    first = []
    for i in range(300):
        c, x, y = _collision_batch(cfg, 16, 8, i)
        params, opt, val = step(params, opt, c, x, y, jax.random.key(i))
        first.append(float(val))
    assert np.mean(first[-10:]) < np.mean(first[:10])
    trained = resad.bind(cfg, dict(v["params"], ranker=params), {})
    two, ctx = _through_and_clear(cfg)
    nc = np.asarray(resad.rank(trained, two, ctx)["nc"])
    assert np.mean(nc[:, 1] > nc[:, 0]) > 0.9
    single = rk.Ranker(cfg)
    for r in range(3):
        m = np.asarray(jax.jit(single.apply)({"params": _member(params, r)}, *_ranker_args(two, ctx))["nc"])
        assert np.mean(m[:, 1] > m[:, 0]) > 0.8, r


def test_ensemble_must_be_positive():
    with pytest.raises(ValueError, match="ranker.ensemble"):
        resad.init_heads(_cfg(0), jax.random.key(0), _stub_context(_cfg(1), 1))


def test_an_ensemble_exports_and_loads_strictly(tmp_path):
    """The members' stacked parameters go through the orbax export and the strict inference load (the
    target built from the config has the leading axis R)."""
    from resad_jax import checkpoint
    from resad_jax import config as config_lib
    cfg = dataclasses.replace(_cfg(2), data=dataclasses.replace(_cfg(2).data, camera_height=32, camera_width=64))
    v = resad.placeholder_variables(cfg, seed=3)
    checkpoint.export(tmp_path / "ens", cfg, v["params"], v["batch_stats"], resad.default_prnorm(cfg), step=7)
    config, got, _, info = checkpoint.load_for_inference(tmp_path / "ens")
    assert config.ranker.ensemble == 2 and info["step"] == 7
    w = got["params"]["ranker"]["embed_fc1"]["kernel"]
    assert w.shape[0] == 2
    np.testing.assert_array_equal(w, v["params"]["ranker"]["embed_fc1"]["kernel"])
    # The same export read as one ranker does not fit: the strict restore names the mismatch.
    one = dataclasses.replace(cfg, ranker=dataclasses.replace(cfg.ranker, ensemble=1))
    (tmp_path / "ens" / "config.json").write_text(config_lib.to_json(one))
    with pytest.raises(checkpoint.CheckpointMismatchError, match="ranker"):
        checkpoint.load_for_inference(tmp_path / "ens")
