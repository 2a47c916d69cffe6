"""Proposal interpolation, NAVSIM's batch LQR tracker and kinematic bicycle model in jnp.

Conventions (NAVSIM `StateIndex`, `STATE_DIM` = 11): x, y, heading, vx, vy, ax, ay, steering
angle, steering rate, angular velocity, angular acceleration; rear-axle reference, frame = the
scene's (ego frame at t = 0). Sampling: 41 states, t = 0.0 ... 4.0 s, dt = 0.1 s.

* :func:`interpolate_trajectory`: 8 ego-frame poses at 0.5 ... 4.0 s, prefixed by the true
  initial state at t = 0 -> 41 poses at 10 Hz, linear in x, y and angle-aware (unwrapped) in
  heading, as nuPlan's `InterpolatedTrajectory` sampled by NAVSIM's `get_trajectory_as_array`.
* :func:`fit_velocity_curvature`: the regularised least-squares velocity / curvature profiles
  of `batch_lqr_utils.get_velocity_curvature_profiles_with_derivatives_from_poses`. The
  velocity problem's normal matrix does not depend on the headings (cos^2 + sin^2 = 1), so its
  pseudo-inverse is a constant precomputed in float64 on the host; the curvature problem,
  rewritten in the cumulative variable z = dt * curvature, has a tridiagonal SPD normal matrix
  and is solved per proposal in O(N) (:func:`tridiagonal_spd_solve`, same minimiser).
* :func:`lqr_command`: one step of `BatchLQRTracker.track_trajectory` (stopping P-controller,
  one-step longitudinal LQR, 10-step lateral LQR; the horizon's affine error dynamics are
  applied to the error directly instead of composing the matrices, the same numbers in exact
  arithmetic).
* :func:`bicycle_step`: `BatchKinematicBicycleModel.propagate_state` (Euler, first-order lags
  on acceleration (0.2 s) and steering (0.05 s), steering clipped to +-pi/3, vy = ay = 0).
* :func:`simulate_poses` / :func:`simulate_trajectories`: the whole closed loop as a `lax.scan`.

Deviation: float32 throughout (x64 stays off). Against the float64 numpy reference the
simulated poses agree to ~1e-4 m over 4 s (see tests/test_pdm_v1.py).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from resad_jax import geometry as geo
from resad_jax.pdm.constants import (  # noqa: F401  (StateIndex names re-exported)
    ANG_ACC,
    ANG_VEL,
    AX,
    AY,
    DT,
    EGO_WHEEL_BASE,
    HEADING,
    NUM_POSES,
    STATE_DIM,
    STEER,
    STEER_RATE,
    VX,
    VY,
    X,
    Y,
)

TRAJ_TIMES = np.arange(1, 9) * 0.5  # NAVSIM Trajectory sampling (8 poses at 0.5 s)

# BatchLQRTracker defaults
Q_LON, R_LON = 10.0, 1.0
Q_LAT = np.array([1.0, 10.0, 0.0])
R_LAT = 1.0
TRACKING_HORIZON = 10
JERK_PENALTY = 1e-4
CURVATURE_RATE_PENALTY = 1e-2
INITIAL_CURVATURE_PENALTY = 1e-10
STOPPING_GAIN = 0.5
STOPPING_VELOCITY = 0.2
# BatchKinematicBicycleModel defaults
MAX_STEERING = np.pi / 3
ACCEL_TAU = 0.2
STEER_TAU = 0.05


def wrap(a):
    """Principal value in [-pi, pi) (`geometry.wrap_angle`)."""
    return geo.wrap_angle(a, xp=jnp)


def _unwrap(h, axis=-1):
    """np.unwrap (period 2 pi) along `axis`."""
    d = jnp.diff(h, axis=axis)
    dd = wrap(d)
    # np.unwrap keeps +pi for a jump of exactly +pi
    dd = jnp.where((dd == -jnp.pi) & (d > 0), jnp.pi, dd)
    corr = jnp.where(jnp.abs(d) < jnp.pi, 0.0, dd - d)
    first = jax.lax.slice_in_dim(h, 0, 1, axis=axis)
    return jnp.concatenate([first, first + jnp.cumsum(d + corr, axis=axis)], axis=axis)


# --------------------------------------------------------------------------
# Interpolation
# --------------------------------------------------------------------------


def interpolate_trajectory(poses, initial_pose, times=None, num_states: int = NUM_POSES + 1, dt: float = DT):
    """Ego-frame proposal poses -> `[..., num_states, 3]` poses at t = 0, dt, ... (jnp).

    Args:
      poses: `[..., 8, 3]` (x, y, heading) at `times` (default 0.5 ... 4.0 s), in the scene frame
        (the ego frame at t = 0 for a `ScoringScene`).
      initial_pose: `[..., 3]` the true ego pose at t = 0 (broadcast).
    Returns:
      `[..., num_states, 3]`; sample times beyond the last pose are clamped to it (nuPlan clips).
    """
    poses = jnp.asarray(poses, jnp.float32)
    times = np.asarray(TRAJ_TIMES if times is None else times, np.float64)
    initial_pose = jnp.broadcast_to(jnp.asarray(initial_pose, jnp.float32), poses.shape[:-2] + (3,))
    knots = jnp.concatenate([initial_pose[..., None, :], poses], axis=-2)  # [..., 9, 3]
    heading = _unwrap(knots[..., 2], axis=-1)
    kt = np.concatenate([[0.0], times])
    t = np.clip(np.arange(num_states) * dt, kt[0], kt[-1])
    j = np.clip(np.searchsorted(kt, t, side="right") - 1, 0, len(kt) - 2)
    w = ((t - kt[j]) / (kt[j + 1] - kt[j])).astype(np.float32)
    a = knots[..., j, :]
    b = knots[..., j + 1, :]
    ha, hb = heading[..., j], heading[..., j + 1]
    xy = a[..., :2] + w[:, None] * (b[..., :2] - a[..., :2])
    h = wrap(ha + w * (hb - ha))
    return jnp.concatenate([xy, h[..., None]], axis=-1)


# --------------------------------------------------------------------------
# Velocity / curvature profile fit
# --------------------------------------------------------------------------


@functools.lru_cache(maxsize=8)
def _velocity_fit_matrix(num_displacements: int, dt: float) -> np.ndarray:
    """H [M, M] with x = H @ s, s_k = cos(h_k) dx_k + sin(h_k) dy_k; x = (v0, a_0 .. a_{M-2})."""
    M = num_displacements
    coef = np.zeros((M, M))
    coef[:, 0] = dt
    for k in range(M):
        coef[k, 1:k + 1] = dt**2
    ata = coef.T @ coef
    band = np.zeros((M - 2, M - 1))
    band[:, 1:] += np.eye(M - 2)
    band[:, :-1] -= np.eye(M - 2)
    R = np.concatenate([np.zeros((M - 2, 1)), band], axis=1)
    return np.linalg.pinv(ata + JERK_PENALTY * R.T @ R) @ coef.T


def tridiagonal_spd_solve(off, diag, rhs, rel_floor: float = 1e-6):
    """x with `T x = rhs` for a symmetric positive definite tridiagonal T: `diag [..., M]`,
    `off [..., M - 1]` (T[i, i + 1] = T[i + 1, i] = off[i]), `rhs [..., M]`.

    Thomas algorithm (forward elimination, back substitution; no pivoting, stable for SPD), as
    two unrolled sweeps of elementwise jnp ops. Deliberately no LAPACK: the batched
    `jnp.linalg.solve` (`lapack_sgetrf_ffi`, split by `ParallelBatchMap` over the intra-op pool)
    intermittently deadlocked XLA:CPU in jaxlib 0.10.2 (resad_jax/pdm/README.md, "Deadlock"). The pivots
    of an SPD matrix are positive; each is floored at `rel_floor * diag` so that a matrix that is
    singular to float32 (the curvature fit of a standing ego: v = 0, only the 1e-10 penalty on the
    initial curvature) gives finite numbers (0 for rhs = 0, as the float64 solve) instead of 0 / 0.
    """
    M = diag.shape[-1]
    pivot = lambda d, i: jnp.maximum(d, rel_floor * diag[..., i])
    c_prime, d_prime = [], []
    denom = pivot(diag[..., 0], 0)
    c_prime.append(off[..., 0] / denom if M > 1 else None)
    d_prime.append(rhs[..., 0] / denom)
    for i in range(1, M):
        denom = pivot(diag[..., i] - off[..., i - 1] * c_prime[i - 1], i)
        c_prime.append(off[..., i] / denom if i < M - 1 else None)
        d_prime.append((rhs[..., i] - off[..., i - 1] * d_prime[i - 1]) / denom)
    x = [None] * M
    x[M - 1] = d_prime[M - 1]
    for i in range(M - 2, -1, -1):
        x[i] = d_prime[i] - c_prime[i] * x[i + 1]
    return jnp.stack(x, axis=-1)


def fit_velocity_curvature(poses, dt: float = DT):
    """Least-squares velocity and curvature profiles from a pose sequence (NAVSIM batch_lqr_utils).

    Args:
      poses: `[..., N, 3]` (N = 41 for the tracker).
    Returns:
      velocity `[..., N-1]`, curvature `[..., N-1]`.
    """
    poses = jnp.asarray(poses, jnp.float32)
    N = poses.shape[-2]
    M = N - 1
    dxy = jnp.diff(poses[..., :2], axis=-2)
    dh = wrap(jnp.diff(poses[..., 2], axis=-1))
    h = poses[..., :-1, 2]
    s = jnp.cos(h) * dxy[..., 0] + jnp.sin(h) * dxy[..., 1]  # [..., M]
    H = jnp.asarray(_velocity_fit_matrix(M, float(dt)), jnp.float32)
    x = jnp.einsum("ij,...j->...i", H, s)
    v0, acc = x[..., 0], x[..., 1:]
    velocity = jnp.concatenate([v0[..., None], v0[..., None] + jnp.cumsum(acc * dt, axis=-1)], axis=-1)  # [..., M]

    # Curvature: NAVSIM solves min ||A x - dh||^2 + x' Q x with A[k, 0] = v_k dt and
    # A[k, j] = v_k dt^2 (1 <= j <= k), x = (kappa_0, kappa rates). In z_k = dt kappa_k (the
    # cumulative sum of col_j x_j) the same problem is sum_k (v_k z_k - dh_k)^2 + w_0 z_0^2 +
    # sum_{j >= 1} w_j (z_j - z_{j-1})^2 with w_j = Q_j / col_j^2: its normal matrix is symmetric
    # positive definite and tridiagonal, solved in O(M) (exactly the same minimiser).
    col = np.r_[dt, np.full(M - 1, dt**2)]
    Q = np.full(M, CURVATURE_RATE_PENALTY)
    Q[0] = INITIAL_CURVATURE_PENALTY
    w = Q / col**2
    w_next = np.r_[w[1:], 0.0]
    diag = velocity**2 + jnp.asarray(w + w_next, jnp.float32)
    off = jnp.broadcast_to(jnp.asarray(-w_next[:-1], jnp.float32), diag.shape[:-1] + (M - 1,))
    z = tridiagonal_spd_solve(off, diag, velocity * dh)
    curvature = z / dt
    return velocity, curvature


# --------------------------------------------------------------------------
# Tracker and motion model
# --------------------------------------------------------------------------


def lqr_command(state, ref_pose, ref_velocity, curvature_profile, dt: float = DT, wheel_base: float = EGO_WHEEL_BASE):
    """One `BatchLQRTracker.track_trajectory` step.

    Args:
      state: `[..., 11]` current simulated state.
      ref_pose: `[..., 3]` proposal pose at the current index.
      ref_velocity: `[...]` fitted velocity at min(index + 10, N - 2).
      curvature_profile: `[..., 10]` fitted curvature over the look-ahead.
    Returns:
      (acceleration command, steering-rate command), each `[...]`.
    """
    h_ref = ref_pose[..., 2]
    ex = state[..., X] - ref_pose[..., 0]
    ey = state[..., Y] - ref_pose[..., 1]
    lat_err = -ex * jnp.sin(h_ref) + ey * jnp.cos(h_ref)
    head_err = wrap(state[..., HEADING] - h_ref)
    v0 = state[..., VX]
    steer = state[..., STEER]

    stop = (ref_velocity <= STOPPING_VELOCITY) & (v0 <= STOPPING_VELOCITY)
    stop_accel = -STOPPING_GAIN * (v0 - ref_velocity)

    B_lon = TRACKING_HORIZON * dt
    lqr_accel = -1.0 / (B_lon * Q_LON * B_lon + R_LON) * B_lon * Q_LON * (v0 - ref_velocity)

    # Lateral: NAVSIM composes the affine error dynamics over the horizon (A, B, g with
    # e = A x0 + g); applying each step to the error itself gives the same e. Per step k, with
    # v_k = v0 + k dt a: e0 += v_k dt e1, e1 += v_k dt / L e2 - v_k kappa_k dt; B likewise, +dt on
    # its steering entry. Unrolled over the 10 steps, component-wise (one fused loop body).
    e0, e1, e2 = lat_err, head_err, steer
    b0 = b1 = jnp.zeros_like(v0)
    b2 = jnp.zeros_like(v0)
    for k in range(TRACKING_HORIZON):
        v = v0 + lqr_accel * (dt * k)
        a01 = v * dt
        a12 = v * dt / wheel_base
        e0, e1 = e0 + a01 * e1, e1 + a12 * e2 - v * curvature_profile[..., k] * dt
        b0, b1, b2 = b0 + a01 * b1, b1 + a12 * b2, b2 + dt
    e1, e2 = wrap(e1), wrap(e2)
    q0, q1, q2 = (float(x) for x in Q_LAT)
    inv = -1.0 / (q0 * b0 * b0 + q1 * b1 * b1 + q2 * b2 * b2 + R_LAT)
    steer_rate = inv * (q0 * b0 * e0 + q1 * b1 * e1 + q2 * b2 * e2)

    accel = jnp.where(stop, stop_accel, lqr_accel)
    steer_rate = jnp.where(stop, 0.0, steer_rate)
    return accel, steer_rate


def bicycle_step(state, accel_cmd, steer_rate_cmd, dt: float = DT, wheel_base: float = EGO_WHEEL_BASE):
    """`BatchKinematicBicycleModel.propagate_state` for `[..., 11]` states."""
    accel = state[..., AX]
    steer = state[..., STEER]
    v = state[..., VX]
    h = state[..., HEADING]
    new_accel = dt / (dt + ACCEL_TAU) * (accel_cmd - accel) + accel
    ideal_steer = dt * steer_rate_cmd + steer
    new_steer_rate = (dt / (dt + STEER_TAU) * (ideal_steer - steer)) / dt
    x = state[..., X] + v * jnp.cos(h) * dt
    y = state[..., Y] + v * jnp.sin(h) * dt
    heading = wrap(h + v * jnp.tan(steer) / wheel_base * dt)
    vx = v + new_accel * dt
    steer_new = jnp.clip(steer + new_steer_rate * dt, -MAX_STEERING, MAX_STEERING)
    ang_vel = vx * jnp.tan(steer_new) / wheel_base
    ang_acc = (ang_vel - state[..., ANG_VEL]) / dt
    zero = jnp.zeros_like(x)
    return jnp.stack([x, y, heading, vx, zero, new_accel, zero, steer_new, new_steer_rate, ang_vel, ang_acc], axis=-1)


def initial_state(ego_state):
    """The simulator's state at t = 0 from a scene's `ego_state` [11] (steering 0, as NAVSIM
    builds it from the EgoState; the fixture gives no angular velocity)."""
    return jnp.asarray(ego_state, jnp.float32)


def simulate_poses(poses, ego_state, dt: float = DT):
    """Tracks `[..., N, 3]` proposal poses (N = 41) from the true initial state.

    Args:
      poses: `[..., N, 3]` proposal poses at 10 Hz (pose 0 is the proposal's own t = 0 pose).
      ego_state: `[11]` or `[..., 11]` initial state.
    Returns:
      `[..., N, 11]` simulated states (state 0 = the initial state).
    """
    poses = jnp.asarray(poses, jnp.float32)
    N = poses.shape[-2]
    batch = poses.shape[:-2]
    s0 = jnp.broadcast_to(initial_state(ego_state), batch + (STATE_DIM,))
    velocity, curvature = fit_velocity_curvature(poses, dt)  # [..., N-1]
    M = N - 1
    idx = np.arange(N - 1)
    ref_idx = np.minimum(idx + TRACKING_HORIZON, M - 1)
    look = np.minimum(idx[:, None] + np.arange(TRACKING_HORIZON)[None], ref_idx[:, None])  # [N-1, 10]
    ref_v = jnp.moveaxis(velocity[..., ref_idx], -1, 0)  # [N-1, ...]
    curv = jnp.moveaxis(curvature[..., look], -2, 0)  # [N-1, ..., 10]
    ref_pose = jnp.moveaxis(poses[..., :-1, :], -2, 0)  # [N-1, ..., 3]

    def body(state, inp):
        pose, v_ref, k_prof = inp
        a, sr = lqr_command(state, pose, v_ref, k_prof, dt)
        nxt = bicycle_step(state, a, sr, dt)
        return nxt, nxt

    _, states = jax.lax.scan(body, s0, (ref_pose, ref_v, curv))
    return jnp.concatenate([s0[..., None, :], jnp.moveaxis(states, 0, -2)], axis=-2)


def simulate_trajectories(trajectories, ego_state):
    """`[..., 8, 3]` ego-frame candidate poses (0.5 ... 4.0 s) -> `[..., 41, 11]` simulated states."""
    s0 = jnp.asarray(ego_state, jnp.float32)
    poses = interpolate_trajectory(trajectories, s0[..., :3])
    return simulate_poses(poses, s0)
