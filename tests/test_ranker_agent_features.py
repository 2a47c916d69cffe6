"""The ranker's per-waypoint agent features (resad_jax.model.ranker.agent_distance_features)."""


def test_agent_distance_features_per_waypoint_against_a_float64_loop():
    """`agent_distance_features` with agents per waypoint [B, T, A, 5] matches a float64 loop (nearest
    agent by centre distance - half diagonal + 50 (1 - p)); static agents [B, A, 5] equal the same
    agents repeated at every waypoint; mismatched shapes are refused."""
    import jax.numpy as jnp
    import numpy as np
    import pytest

    from resad_jax.model.ranker import agent_distance_features

    rng = np.random.default_rng(1)
    b, k, t, a = 2, 3, 4, 5
    pts = rng.normal(scale=10, size=(b, k, t, 2))
    states = np.concatenate([rng.normal(scale=10, size=(b, t, a, 3)), rng.uniform(1, 5, size=(b, t, a, 2))], -1)
    logits = rng.normal(scale=3, size=(b, t, a))
    got = np.asarray(agent_distance_features(jnp.asarray(pts, jnp.float32), jnp.asarray(states, jnp.float32),
                                             jnp.asarray(logits, jnp.float32)))
    want = np.zeros((b, k, t, 4))
    for bi in range(b):
        for ki in range(k):
            for ti in range(t):
                p = 1 / (1 + np.exp(-logits[bi, ti]))
                off = states[bi, ti, :, :2] - pts[bi, ki, ti]
                d = np.hypot(off[:, 0], off[:, 1]) - 0.5 * np.hypot(states[bi, ti, :, 3], states[bi, ti, :, 4]) + 50 * (1 - p)
                j = int(np.argmin(d))
                want[bi, ki, ti] = [np.log1p(np.clip(d[j], 0, 100)), p[j], off[j, 0] / 10, off[j, 1] / 10]
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-5)
    static = np.asarray(agent_distance_features(jnp.asarray(pts, jnp.float32), jnp.asarray(states[:, 0], jnp.float32),
                                                jnp.asarray(logits[:, 0], jnp.float32)))
    rep = np.asarray(agent_distance_features(jnp.asarray(pts, jnp.float32),
                                             jnp.asarray(np.repeat(states[:, :1], t, 1), jnp.float32),
                                             jnp.asarray(np.repeat(logits[:, :1], t, 1), jnp.float32)))
    np.testing.assert_array_equal(static, rep)
    with pytest.raises(ValueError, match="expected"):
        agent_distance_features(jnp.asarray(pts), jnp.asarray(states), jnp.asarray(logits[:, 0]))
    with pytest.raises(ValueError, match="waypoints"):
        agent_distance_features(jnp.asarray(pts), jnp.asarray(states[:, :3]), jnp.asarray(logits[:, :3]))
