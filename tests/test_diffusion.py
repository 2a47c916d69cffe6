"""Noise schedule, q_sample and the DDIM sampler against float64 references and invariants."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from resad_jax import diffusion as D


def test_scaled_linear_schedule_matches_diffusers_formula():
    s = D.make_schedule(1000, "scaled_linear")
    betas = np.linspace(1e-4**0.5, 0.02**0.5, 1000, dtype=np.float64) ** 2
    ac = np.cumprod(1 - betas)
    np.testing.assert_allclose(np.asarray(s.betas), betas, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(s.alphas_cumprod), ac, rtol=1e-5)
    # values quoted in DIFFUSION_DECODER.md: a_500 = 0.331, a_999 = 0.0007
    assert abs(float(s.alphas_cumprod[500]) - 0.331) < 2e-3
    assert abs(float(s.alphas_cumprod[999]) - 0.0007) < 1e-4
    lin = D.make_schedule(10, "linear")
    np.testing.assert_allclose(np.asarray(lin.betas), np.linspace(1e-4, 0.02, 10), rtol=1e-6)
    cos = np.asarray(D.make_schedule(1000, "cosine").alphas_cumprod)
    assert np.all(np.diff(cos) < 0) and cos[0] > 0.999 and cos[-1] < 1e-3
    with pytest.raises(ValueError, match="unknown schedule"):
        D.make_schedule(10, "sigmoid")


def test_ddim_timesteps():
    np.testing.assert_array_equal(D.ddim_timesteps(2, 1000, "leading"), [500, 0])
    np.testing.assert_array_equal(D.ddim_timesteps(4, 1000, "leading"), [750, 500, 250, 0])
    np.testing.assert_array_equal(D.ddim_timesteps(2, 1000, "trailing"), [999, 499])
    np.testing.assert_array_equal(D.ddim_prev_timesteps(D.ddim_timesteps(2)), [0, -500])
    with pytest.raises(ValueError):
        D.ddim_timesteps(0)


def test_q_sample_against_numpy():
    s = D.make_schedule()
    rng = np.random.default_rng(0)
    x0 = rng.normal(size=(4, 3, 8, 2)).astype(np.float32)
    noise = rng.normal(size=x0.shape).astype(np.float32)
    t = np.array([[0, 10, 500], [999, 3, 250], [7, 7, 7], [100, 200, 300]])
    ac = np.asarray(s.alphas_cumprod, np.float64)[t][..., None, None]
    want = np.sqrt(ac) * x0 + np.sqrt(1 - ac) * noise
    got = np.asarray(D.q_sample(s, jnp.asarray(x0), jnp.asarray(t), jnp.asarray(noise)))
    np.testing.assert_allclose(got, want, atol=1e-5)
    scalar = np.asarray(D.q_sample(s, jnp.asarray(x0), 500, jnp.asarray(noise)))
    np.testing.assert_allclose(scalar, np.sqrt(ac.flat[2]) * x0 + np.sqrt(1 - ac.flat[2]) * noise, atol=1e-5)


def ref_ddim_step(ac, x_t, x0, t, t_prev):
    a_t = ac[t]
    a_p = ac[t_prev] if t_prev >= 0 else 1.0
    eps = (x_t - np.sqrt(a_t) * x0) / np.sqrt(1 - a_t)
    return np.sqrt(a_p) * x0 + np.sqrt(1 - a_p) * eps


def test_ddim_step_against_numpy():
    s = D.make_schedule()
    ac = np.asarray(s.alphas_cumprod, np.float64)
    rng = np.random.default_rng(1)
    x_t, x0 = rng.normal(size=(2, 5, 8, 2))
    for t, tp in [(500, 0), (0, -500), (999, 499), (250, 125)]:
        got = np.asarray(D.ddim_step(s, jnp.asarray(x_t, jnp.float32), jnp.asarray(x0, jnp.float32), t, tp))
        np.testing.assert_allclose(got, ref_ddim_step(ac, x_t, x0, t, tp), atol=1e-4)
    clipped = np.asarray(D.ddim_step(s, jnp.asarray(x_t), jnp.asarray(x0 * 10), 0, -1, clip=1.0))
    np.testing.assert_allclose(clipped, np.clip(x0 * 10, -1, 1), atol=1e-6)


def test_ddim_sample_perfect_predictor_returns_x0_and_counts_calls():
    s = D.make_schedule()
    target = jnp.asarray(np.random.default_rng(2).uniform(-1, 1, (5, 8, 2)), jnp.float32)
    calls = []

    def denoise(x_t, t):
        jax.debug.callback(lambda tt: calls.append(int(tt)), t)
        return target

    for steps, spacing in [(2, "leading"), (3, "trailing"), (1, "leading")]:
        calls.clear()
        out = jax.jit(lambda k: D.ddim_sample(denoise, k, target.shape, s, steps, spacing=spacing))(
            jax.random.PRNGKey(0))
        jax.effects_barrier()
        np.testing.assert_allclose(np.asarray(out), np.asarray(target), atol=1e-6)
        assert len(calls) == steps, calls
        np.testing.assert_array_equal(calls, D.ddim_timesteps(steps, 1000, spacing))


def test_ddim_sample_matches_manual_loop_and_vmap_over_modes():
    s = D.make_schedule()
    w = jnp.asarray(np.random.default_rng(3).normal(size=(8, 2)), jnp.float32)

    def denoise(x_t, t):  # a nonlinear, t-dependent "model", one mode at a time
        return jnp.tanh(x_t * w + t.astype(jnp.float32) / 1000.0)

    noise = jax.random.normal(jax.random.PRNGKey(1), (6, 8, 2))
    # manual numpy loop, float64
    ac = np.asarray(s.alphas_cumprod, np.float64)
    x = np.asarray(noise, np.float64)
    w64 = np.asarray(w, np.float64)
    for t, tp in [(500, 0), (0, -500)]:
        x0 = np.tanh(x * w64 + t / 1000.0)
        x0 = np.clip(x0, -1, 1)
        x = ref_ddim_step(ac, x, x0, t, tp)
    got = D.ddim_sample(denoise, None, noise.shape, s, 2, clip=1.0, noise=noise)
    np.testing.assert_allclose(np.asarray(got), x, atol=1e-5)
    # vmap over K modes == loop over modes
    per_mode = jax.vmap(lambda n: D.ddim_sample(denoise, None, n.shape, s, 2, clip=1.0, noise=n))(noise)
    looped = jnp.stack([D.ddim_sample(denoise, None, n.shape, s, 2, clip=1.0, noise=n) for n in noise])
    np.testing.assert_allclose(np.asarray(per_mode), np.asarray(looped), atol=1e-6)
    np.testing.assert_allclose(np.asarray(per_mode), np.asarray(got), atol=1e-6)
