"""Inertial reference, IRP and PRNorm against float64 numpy references and invariants."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from resad_jax import residual as R


def test_default_times():
    np.testing.assert_allclose(R.default_times(), np.arange(1, 9) * 0.5)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_inertial_reference_against_numpy(seed):
    rng = np.random.default_rng(seed)
    v = rng.normal(0, 8, (3, 5, 2))
    t = np.arange(1, 9) * 0.5
    want = v[..., None, :] * t[:, None]  # p(t) = v0 * t, p0 = 0 in the ego frame
    got = np.asarray(R.inertial_reference(jnp.asarray(v, jnp.float32)))
    assert got.shape == (3, 5, 8, 2)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
    vx_only = np.asarray(R.inertial_reference(jnp.asarray(v, jnp.float32), lateral_velocity=False))
    np.testing.assert_allclose(vx_only[..., 1], 0.0)
    np.testing.assert_allclose(vx_only[..., 0], want[..., 0], rtol=1e-5, atol=1e-5)
    jitted = np.asarray(jax.jit(R.inertial_reference)(jnp.asarray(v, jnp.float32)))
    np.testing.assert_allclose(jitted, got, atol=1e-6)
    looped = np.stack([np.asarray(R.inertial_reference(jnp.asarray(x, jnp.float32))) for x in v.reshape(-1, 2)])
    np.testing.assert_allclose(looped.reshape(got.shape), got, atol=1e-6)
    custom = np.asarray(R.inertial_reference(jnp.ones(2), times=jnp.array([1.0, 2.0])))
    np.testing.assert_allclose(custom, [[1, 1], [2, 2]])


def test_perturb_velocity_statistics_and_keep_first():
    key = jax.random.PRNGKey(0)
    v = jnp.array([10.0, 0.5])
    out = np.asarray(R.perturb_velocity(key, v, 20000, sigma=(1.5, 0.75)))
    assert out.shape == (20000, 2)
    delta = out - np.asarray(v)
    np.testing.assert_allclose(delta.mean(0), [0, 0], atol=0.03)
    np.testing.assert_allclose(delta.std(0), [1.5, 0.75], rtol=0.03)
    assert abs(np.corrcoef(delta.T)[0, 1]) < 0.03  # diagonal covariance
    kept = np.asarray(R.perturb_velocity(key, jnp.ones((4, 2)), 5, keep_first=True))
    assert kept.shape == (4, 5, 2)
    np.testing.assert_allclose(kept[:, 0], 1.0)
    assert np.all(np.abs(kept[:, 1:] - 1.0).sum(-1) > 0)
    # deterministic given the key; jit == eager
    again = np.asarray(jax.jit(R.perturb_velocity, static_argnums=(2,))(key, v, 20000))
    np.testing.assert_allclose(again, out, atol=1e-6)


def test_speed_relative_perturbation_against_hand_values():
    """residual.sigma_full_speed: the draw of each sample is the constant-sigma draw (same key) times
    clip(|v| / full_speed, min_scale, 1): 0.1 at standstill, 0.5 at half the speed, 1 from it on."""
    key = jax.random.PRNGKey(3)
    v = jnp.array([[0.0, 0.0], [4.0, 3.0], [10.0, 0.0], [30.0, 0.0]])  # |v| = 0, 5, 10, 30 m/s
    want_scale = np.array([0.1, 0.5, 1.0, 1.0])
    np.testing.assert_allclose(np.asarray(R.speed_scale(v, 10.0, 0.1)), want_scale, rtol=1e-6)
    plain = np.asarray(R.perturb_velocity(key, v, 6, sigma=(1.5, 0.75)))
    scaled = np.asarray(R.perturb_velocity(key, v, 6, sigma=(1.5, 0.75), full_speed=10.0, min_scale=0.1))
    np.testing.assert_allclose(scaled - np.asarray(v)[:, None], (plain - np.asarray(v)[:, None])
                               * want_scale[:, None, None], rtol=1e-5, atol=1e-6)
    jitted = jax.jit(R.perturb_velocity, static_argnums=(2,), static_argnames=("full_speed", "min_scale"))
    np.testing.assert_allclose(np.asarray(jitted(key, v, 6, sigma=(1.5, 0.75), full_speed=10.0)), scaled,
                               atol=1e-6)
    # Off (the default, 0) is the paper's constant sigma, bit for bit.
    np.testing.assert_array_equal(np.asarray(R.perturb_velocity(key, v, 6, sigma=(1.5, 0.75), full_speed=0.0)),
                                  plain)


def test_make_references_use_the_speed_relative_sigma():
    import dataclasses

    from configs import resad_tiny
    from resad_jax.model import resad

    c = resad_tiny.get_config()
    on = dataclasses.replace(c, residual=dataclasses.replace(c.residual, sigma_full_speed=8.0, sigma_min_scale=0.25))
    ego = jnp.zeros((2, 8)).at[0, 4].set(0.0).at[1, 4].set(16.0)  # stopped, 16 m/s
    key = jax.random.PRNGKey(0)
    base = np.asarray(resad.make_references(c, ego, key, 4))
    rel = np.asarray(resad.make_references(on, ego, key, 4))
    cv = np.asarray(R.inertial_reference(ego[:, None, 4:6].repeat(4, 1)))
    np.testing.assert_allclose(rel[0] - cv[0], 0.25 * (base[0] - cv[0]), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(rel[1], base[1], atol=1e-6)


def random_residuals(seed, n=500):
    rng = np.random.default_rng(seed)
    scale = np.linspace(0.2, 6.0, 8)[:, None] * np.array([1.0, 0.4])  # far points larger
    return (rng.normal(0, 1, (n, 8, 2)) * scale + rng.normal(0, 0.3, (1, 8, 2))).astype(np.float32)


@pytest.mark.parametrize("granularity", ["per_point", "per_axis"])
@pytest.mark.parametrize("seed", [0, 1])
def test_prnorm_fit_bounds_and_inverse(granularity, seed):
    r = random_residuals(seed)
    stats = R.fit_prnorm(r, gamma=1.0, granularity=granularity)
    r_min, r_max = np.asarray(stats.r_min), np.asarray(stats.r_max)
    if granularity == "per_point":
        np.testing.assert_allclose(r_min, r.min(0))
        np.testing.assert_allclose(r_max, r.max(0))
    else:
        np.testing.assert_allclose(r_min, np.broadcast_to(r.reshape(-1, 2).min(0), (8, 2)))
        np.testing.assert_allclose(r_max, np.broadcast_to(r.reshape(-1, 2).max(0), (8, 2)))
    assert np.all(r_min <= r) and np.all(r <= r_max)
    z = np.asarray(R.normalize(jnp.asarray(r), stats))
    assert z.min() >= -1.0 - 1e-6 and z.max() <= 1.0 + 1e-6
    # float64 reference of the paper's equation
    want = 2 * 1.0 * (r.astype(np.float64) - r_min) / (r_max - r_min + 1e-6) - 1.0
    np.testing.assert_allclose(z, want, atol=1e-5)
    back = np.asarray(R.denormalize(jnp.asarray(z), stats))
    np.testing.assert_allclose(back, r, atol=1e-4, rtol=1e-5)
    # gamma scales the output interval
    s2 = R.fit_prnorm(r, gamma=2.5, granularity=granularity)
    z2 = np.asarray(R.normalize(jnp.asarray(r), s2))
    assert z2.min() >= -2.5 - 1e-5 and z2.max() <= 2.5 + 1e-5 and z2.max() > 2.4
    # rank-polymorphic, jit == eager
    zb = np.asarray(jax.jit(R.normalize)(jnp.asarray(r.reshape(5, 100, 8, 2)), stats))
    np.testing.assert_allclose(zb.reshape(z.shape), z, atol=1e-6)


@pytest.mark.parametrize("granularity", ["per_point", "per_axis"])
def test_streaming_fit_equals_one_shot(granularity):
    r = random_residuals(3, n=333)
    fitter = R.PRNormFitter(gamma=1.0, granularity=granularity)
    for i in range(0, 333, 50):
        fitter.update(r[i:i + 50])
    stream = fitter.result()
    once = R.fit_prnorm(r, granularity=granularity)
    np.testing.assert_array_equal(np.asarray(stream.r_min), np.asarray(once.r_min))
    np.testing.assert_array_equal(np.asarray(stream.r_max), np.asarray(once.r_max))
    assert fitter.count == 333


def test_prnorm_errors_and_serialisation():
    with pytest.raises(ValueError, match="granularity"):
        R.fit_prnorm(random_residuals(0), granularity="per_scene")
    with pytest.raises(ValueError, match="no residuals"):
        R.PRNormFitter().result()
    with pytest.raises(ValueError, match="NaN"):
        R.PRNormFitter().update(np.full((2, 8, 2), np.nan))
    stats = R.fit_prnorm(random_residuals(0))
    again = R.PRNormStats.from_dict(stats.to_dict())
    np.testing.assert_allclose(np.asarray(again.r_min), np.asarray(stats.r_min))
    assert again.gamma == stats.gamma and again.eps == stats.eps
    # a pytree: leaves are the bounds, gamma/eps static
    leaves = jax.tree_util.tree_leaves(stats)
    assert len(leaves) == 2
    ident = R.PRNormStats.identity()
    x = jnp.linspace(-1, 1, 16).reshape(8, 2)
    np.testing.assert_allclose(np.asarray(R.normalize(x, ident)), np.asarray(x), atol=1e-6)
