"""Float64 numpy re-statements of NAVSIM's simulation pieces, written loop-by-loop after the
official code's structure (pinv-based least squares, per-step LQR), for testing the jnp port."""

import numpy as np

DT = 0.1
WB = 3.089


def wrap(a):
    return np.arctan2(np.sin(a), np.cos(a))


def interpolate(poses8, init_pose, dt=DT):
    """InterpolatedTrajectory([init] + 8 states at 0.5..4.0 s) sampled at 0..4 s (41)."""
    t_knots = np.r_[0.0, np.arange(1, 9) * 0.5]
    knots = np.concatenate([init_pose[None], poses8], 0)
    head = np.unwrap(knots[:, 2])
    t = np.arange(41) * dt
    out = np.zeros((41, 3))
    out[:, 0] = np.interp(t, t_knots, knots[:, 0])
    out[:, 1] = np.interp(t, t_knots, knots[:, 1])
    out[:, 2] = wrap(np.interp(t, t_knots, head))
    return out


def fit_profiles(poses, dt=DT, jerk_penalty=1e-4, curvature_rate_penalty=1e-2):
    """get_velocity_curvature_profiles_with_derivatives_from_poses for one [N, 3] sequence."""
    d = np.diff(poses, axis=0)
    dxy = d[:, :2]
    dh = wrap(d[:, 2])
    M = len(dxy)
    heads = poses[:-1, 2]
    y = dxy.reshape(-1)
    col = np.zeros(2 * M)
    col[0::2] = np.cos(heads)
    col[1::2] = np.sin(heads)
    A = np.repeat(col[:, None] * dt**2, M, axis=1)
    A[:, 0] = col * dt
    mask = np.repeat(np.triu(np.ones((M, M), bool), k=1), 2, axis=0)
    A[mask] = 0.0
    band = np.zeros((M - 2, M - 1))
    band[:, 1:] += np.eye(M - 2)
    band[:, :-1] -= np.eye(M - 2)
    R = np.concatenate([np.zeros((M - 2, 1)), band], 1)
    x = np.linalg.pinv(A.T @ A + jerk_penalty * R.T @ R) @ A.T @ y
    vel = x[0] + np.r_[0.0, np.cumsum(x[1:] * dt)]
    Ac = np.tri(M)
    Ac[:, 0] = vel * dt
    Ac[1:, 1:] *= (vel[1:] * dt**2)[:, None]
    Q = curvature_rate_penalty * np.eye(M)
    Q[0, 0] = 1e-10
    xc = np.linalg.pinv(Ac.T @ Ac + Q) @ Ac.T @ dh
    curv = xc[0] + np.r_[0.0, np.cumsum(xc[1:] * dt)]
    return vel, curv


def lqr(state, ref_pose, ref_v, kappa, dt=DT):
    ex, ey = state[0] - ref_pose[0], state[1] - ref_pose[1]
    h = ref_pose[2]
    lat = -ex * np.sin(h) + ey * np.cos(h)
    herr = wrap(state[2] - h)
    v0 = state[3]
    if ref_v <= 0.2 and v0 <= 0.2:
        return -0.5 * (v0 - ref_v), 0.0
    B = 10 * dt
    a = -1 / (B * 10 * B + 1) * B * 10 * (v0 - ref_v)
    vel = v0 + a * dt * np.arange(10)
    A = np.eye(3)
    Bm = np.zeros((3, 1))
    g = np.zeros(3)
    inm = np.zeros((3, 1))
    inm[2] = dt
    for k in range(10):
        Mk = np.eye(3)
        Mk[0, 1] = vel[k] * dt
        Mk[1, 2] = vel[k] * dt / WB
        aff = np.zeros(3)
        aff[1] = -vel[k] * kappa[k] * dt
        A = Mk @ A
        Bm = Mk @ Bm + inm
        g = Mk @ g + aff
    x0 = np.array([lat, herr, state[7]])
    e = A @ x0 + g
    e[1:] = np.arctan2(np.sin(e[1:]), np.cos(e[1:]))
    Q = np.diag([1.0, 10.0, 0.0])
    btq = Bm.T @ Q
    inv = -1 / (btq @ Bm + 1.0)
    return a, float(np.ravel(inv * (btq @ e))[0])


def bicycle(state, a_cmd, sr_cmd, dt=DT):
    s = state.copy()
    accel, steer = state[5], state[7]
    na = dt / (dt + 0.2) * (a_cmd - accel) + accel
    ideal = dt * sr_cmd + steer
    nsteer = dt / (dt + 0.05) * (ideal - steer) + steer
    nsr = (nsteer - steer) / dt
    v, h = state[3], state[2]
    out = state.copy()
    out[0] = s[0] + v * np.cos(h) * dt
    out[1] = s[1] + v * np.sin(h) * dt
    out[2] = wrap(h + v * np.tan(steer) / WB * dt)
    out[3] = v + na * dt
    out[4] = 0.0
    out[7] = np.clip(steer + nsr * dt, -np.pi / 3, np.pi / 3)
    out[9] = out[3] * np.tan(out[7]) / WB
    out[5], out[6] = na, 0.0
    out[10] = (out[9] - state[9]) / dt
    out[8] = nsr
    return out


def simulate(poses41, s0, dt=DT):
    vel, curv = fit_profiles(poses41, dt)
    N = len(poses41)
    states = np.zeros((N, 11))
    states[0] = s0
    for i in range(N - 1):
        ref_idx = min(i + 10, N - 2)
        kap = np.zeros(10)
        L = ref_idx - i
        kap[:L] = curv[i:ref_idx]
        kap[L:] = curv[ref_idx]
        a, sr = lqr(states[i], poses41[i], vel[ref_idx], kap, dt)
        states[i + 1] = bicycle(states[i], a, sr, dt)
    return states
