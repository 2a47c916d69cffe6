"""jnp PDM score (v1): primitives vs float64 numpy references, hand-built metric cases, batching /
jit consistency, and the agreement bar on the public NAVSIM fixtures."""

import copy
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pdm_np_reference as R
from resad_jax.config import ScoringConfig
from resad_jax.pdm import metrics as M
from resad_jax.pdm import simulate as S
from resad_jax.pdm.batch import stack_scenes
from resad_jax.pdm.build import candidate_arrays, scene_from_json
from resad_jax.pdm.scene import SceneError
from resad_jax.pdm.__main__ import PAD_CANDIDATES, _pad
from resad_jax.pdm.score import score_trajectories, score_trajectories_jit

CFG = ScoringConfig()
_lqr = jax.jit(S.lqr_command)
_bicycle = jax.jit(S.bicycle_step)
_fit = jax.jit(S.fit_velocity_curvature)
_interp = jax.jit(S.interpolate_trajectory)
_comfort = jax.jit(M.comfort_v1)


@jax.jit
def _areas_dac_prog(scene, states):
    coords = M.ego_coords(states)
    areas = M.ego_areas(scene, coords)
    return areas, M.drivable_area_compliance(areas), M.raw_progress(scene, coords)


@jax.jit
def _ttc(scene, states):
    coords = M.ego_coords(states)
    areas = M.ego_areas(scene, coords)
    return M.time_to_collision(scene, states, areas, M.rear_axle_in_intersection(scene, states))


# --------------------------------------------------------------------------
# A hand-built straight road: 2 lanes (y in [-3.5, 0] and [0, 3.5]) along +x, one roadblock
# --------------------------------------------------------------------------


def _road(agents=(), ego_v=10.0, extra_map=None):
    rect = lambda x0, x1, y0, y1: [[x0, y0], [x1, y0], [x1, y1], [x0, y1]]
    d = {
        "name": "hand",
        "map": {
            "roadblocks": [{"id": "rb", "polygon": rect(-50, 150, -3.5, 3.5)}],
            "lanes": [
                {"id": "l0", "roadblock": "rb", "polygon": rect(-50, 150, -3.5, 0.0),
                 "centerline": [[-50, -1.75], [50, -1.75], [150, -1.75]], "successors": [], "speed_limit_mps": 15.0},
                {"id": "l1", "roadblock": "rb", "polygon": rect(-50, 150, 0.0, 3.5),
                 "centerline": [[-50, 1.75], [50, 1.75], [150, 1.75]], "successors": [], "speed_limit_mps": 15.0},
            ],
        },
        "route_roadblock_ids": ["rb"],
        "ego": {"x": 0.0, "y": -1.75, "heading": 0.0, "vx": ego_v, "vy": 0.0, "ax": 0.0, "ay": 0.0},
        "agents": list(agents),
        "trajectories": [],
    }
    if extra_map:
        d["map"].update(extra_map)
    return d


def _agent(token, kind, x, y, h=0.0, vx=0.0, vy=0.0, length=4.5, width=2.0):
    return {"token": token, "type": kind, "length": length, "width": width, "height": 1.5,
            "states": [[x + vx * 0.5 * j, y + vy * 0.5 * j, h, vx, vy] for j in range(11)]}


def _straight(v, n=8, y=0.0):
    t = np.arange(1, n + 1) * 0.5
    return np.stack([v * t, np.full(n, y), np.zeros(n)], -1).astype(np.float32)


# --------------------------------------------------------------------------
# Primitives vs float64 numpy
# --------------------------------------------------------------------------


def test_interpolation_matches_numpy():
    rng = np.random.default_rng(0)
    for _ in range(5):
        poses = np.cumsum(rng.normal(size=(8, 3)) * [2.0, 0.5, 0.6], 0)
        init = rng.normal(size=3) * [0.1, 0.1, 0.3]
        want = R.interpolate(poses, init)
        got = np.asarray(_interp(poses[None].astype(np.float32), init.astype(np.float32)))[0]
        np.testing.assert_allclose(got[:, :2], want[:, :2], atol=1e-4)
        np.testing.assert_allclose(np.angle(np.exp(1j * (got[:, 2] - want[:, 2]))), 0.0, atol=1e-5)


def test_heading_interpolation_across_pi():
    poses = np.zeros((8, 3), np.float32)
    poses[:, 0] = np.arange(1, 9)
    poses[:, 2] = np.where(np.arange(8) % 2 == 0, 3.1, -3.1)  # oscillates across +-pi
    got = np.asarray(_interp(poses[None], np.array([0, 0, 3.1], np.float32)))[0]
    want = R.interpolate(poses.astype(np.float64), np.array([0, 0, 3.1]))
    np.testing.assert_allclose(np.abs(got[:, 2]), np.abs(want[:, 2]), atol=1e-5)
    assert np.all(np.abs(got[:, 2]) > 3.0)  # never swings through 0


def _random_poses41(rng):
    v = 8 + rng.normal() * 3
    curv = rng.normal() * 0.02
    t = np.arange(41) * 0.1
    s = v * t + 0.5 * rng.normal() * t**2
    h = curv * s
    x = np.cumsum(np.r_[0, np.diff(s) * np.cos(h[:-1])])
    y = np.cumsum(np.r_[0, np.diff(s) * np.sin(h[:-1])])
    return np.stack([x, y, h], -1)


def test_velocity_curvature_fit_matches_numpy():
    rng = np.random.default_rng(1)
    for _ in range(4):
        p = _random_poses41(rng)
        v_ref, k_ref = R.fit_profiles(p)
        v, k = _fit(p[None].astype(np.float32))
        np.testing.assert_allclose(np.asarray(v)[0], v_ref, atol=2e-3)
        np.testing.assert_allclose(np.asarray(k)[0], k_ref, atol=2e-4)


def test_tridiagonal_solve_matches_float64_batched_and_jit():
    """The curvature fit's tridiagonal SPD solver: float64 numpy dense solve on systems like the
    fit's (v from creeping to fast), batched == looped, jit == eager, a hand-derived 2x2, and the
    batched fit runs no LAPACK custom call (batched getrf deadlocks XLA:CPU, pdm/README.md)."""
    rng = np.random.default_rng(3)
    M, dt = 40, 0.1
    col = np.r_[dt, np.full(M - 1, dt**2)]
    q = np.full(M, S.CURVATURE_RATE_PENALTY)
    q[0] = S.INITIAL_CURVATURE_PENALTY
    w = q / col**2
    w_next = np.r_[w[1:], 0.0]
    offs, diags, rhss, dense = [], [], [], []
    for v in (0.05, 0.5, 3.0, 8.0, 15.0, 25.0):
        vel = np.clip(v + 0.05 * rng.normal(0, 0.3 * v + 0.01, M).cumsum(), 0, None)
        diag, off = vel**2 + w + w_next, -w_next[:-1]
        offs.append(off), diags.append(diag), rhss.append(vel * rng.normal(0, 0.02, M))
        dense.append(np.diag(diag) + np.diag(off, 1) + np.diag(off, -1))
    offs, diags, rhss = np.stack(offs), np.stack(diags), np.stack(rhss)
    want = np.linalg.solve(np.stack(dense), rhss[..., None])[..., 0]
    f32 = lambda *xs: [jnp.asarray(x, jnp.float32) for x in xs]
    solve = jax.jit(S.tridiagonal_spd_solve)
    got = np.asarray(solve(*f32(offs, diags, rhss)))
    scale = np.abs(want).max(-1, keepdims=True)
    assert np.max(np.abs(got - want) / scale) < 2e-3
    looped = np.stack([np.asarray(solve(*f32(o, d, r))) for o, d, r in zip(offs, diags, rhss)])
    np.testing.assert_allclose(got, looped, rtol=1e-6, atol=1e-7 * scale.max())
    # eager (op by op, no fusion) rounds differently; the slowest system (v ~ 0.05 m/s) is the
    # worst conditioned, so compare per system relative to its own scale
    eager = np.stack([np.asarray(S.tridiagonal_spd_solve(*f32(o, d, r))) for o, d, r in zip(offs, diags, rhss)])
    assert np.max(np.abs(eager - got) / scale) < 1e-4
    # hand-derived 2x2: [[2, 1], [1, 2]] x = [3, 3] -> x = [1, 1]
    np.testing.assert_allclose(np.asarray(S.tridiagonal_spd_solve(*f32([1.0], [2.0, 2.0], [3.0, 3.0]))),
                               [1.0, 1.0], rtol=1e-6)
    hlo = jax.jit(jax.vmap(S.fit_velocity_curvature)).lower(jnp.zeros((3, 4, 41, 3))).as_text()
    assert "lapack" not in hlo and "custom_call" not in hlo


def test_curvature_fit_of_a_standing_ego_is_zero():
    """All 41 poses equal (a standstill proposal): the fit's system is singular to float32 (only
    the 1e-10 initial-curvature penalty); the floored pivots give curvature 0 as float64 does,
    not NaN (a NaN here made DAC 0 on the fixture's stand_still candidate)."""
    poses = np.zeros((2, 41, 3))
    poses[1, :, 2] = -0.0216
    v_ref, k_ref = R.fit_profiles(poses[1])
    v, k = _fit(poses.astype(np.float32))
    assert np.all(np.isfinite(np.asarray(k)))
    np.testing.assert_allclose(np.asarray(v), 0.0, atol=1e-6)
    np.testing.assert_allclose(np.asarray(k), 0.0, atol=1e-6)
    np.testing.assert_allclose(k_ref, 0.0, atol=1e-9)


def test_lqr_step_matches_numpy():
    rng = np.random.default_rng(2)
    for _ in range(20):
        state = np.zeros(11)
        state[:3] = rng.normal(size=3) * [0.5, 0.5, 0.1]
        state[3] = abs(rng.normal() * 6)
        state[7] = rng.normal() * 0.05
        ref_pose = rng.normal(size=3) * [0.5, 0.5, 0.1]
        ref_v = abs(rng.normal() * 6) if rng.random() > 0.2 else 0.1
        if rng.random() < 0.2:
            state[3] = 0.1
        kappa = rng.normal(size=10) * 0.02
        a_ref, sr_ref = R.lqr(state, ref_pose, ref_v, kappa)
        a, sr = _lqr(jnp.asarray(state, jnp.float32), jnp.asarray(ref_pose, jnp.float32),
                              jnp.float32(ref_v), jnp.asarray(kappa, jnp.float32))
        np.testing.assert_allclose(float(a), a_ref, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(float(sr), sr_ref, rtol=1e-4, atol=1e-5)


def test_bicycle_step_matches_numpy():
    rng = np.random.default_rng(3)
    for _ in range(20):
        state = rng.normal(size=11) * [1, 1, 1, 5, 0, 1, 0, 0.3, 0.1, 0.1, 0.1]
        a_cmd, sr_cmd = rng.normal() * 2, rng.normal() * 5  # big steering rates hit the +-pi/3 clip
        want = R.bicycle(state, a_cmd, sr_cmd)
        got = np.asarray(_bicycle(jnp.asarray(state, jnp.float32), jnp.float32(a_cmd), jnp.float32(sr_cmd)))
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)


def test_simulation_matches_numpy_on_fixture_candidates(fixtures_dir):
    f = fixtures_dir / "pdm_reference" / "scenarios" / "pub_009_curved.json"
    scene = scene_from_json(f)
    names, poses, _, _ = candidate_arrays(f)
    s0 = np.asarray(scene.ego_state, np.float64)
    states = np.asarray(jax.jit(S.simulate_trajectories)(poses, scene.ego_state))
    for k in range(len(names)):
        want = R.simulate(R.interpolate(poses[k].astype(np.float64), s0[:3]), s0)
        np.testing.assert_allclose(states[k, :, :2], want[:, :2], atol=2e-3)
        np.testing.assert_allclose(states[k, :, 3], want[:, 3], atol=2e-3)


@pytest.mark.parametrize(
    "n,window,poly,deriv",
    [(41, 41, 2, 0), (41, 8, 2, 0), (41, 41, 2, 1), (41, 5, 2, 1), (41, 5, 3, 2), (55, 15, 2, 1), (55, 8, 2, 0), (36, 5, 2, 2)],
)
def test_savgol_matches_scipy(n, window, poly, deriv):
    signal = pytest.importorskip("scipy.signal")
    rng = np.random.default_rng(n + window + deriv)
    x = np.cumsum(rng.normal(size=(3, n)), -1)
    want = signal.savgol_filter(x, window_length=window, polyorder=poly, deriv=deriv, delta=0.1, axis=-1)
    S_mat = M.savgol_matrix(n, window, poly, deriv, 0.1)
    np.testing.assert_allclose(x @ S_mat.T, want, rtol=1e-9, atol=1e-8)
    got = np.asarray(M.savgol(jnp.asarray(x, jnp.float32), window, poly, deriv, 0.1))
    np.testing.assert_allclose(got, want, rtol=1e-3, atol=1e-3 * (10 ** deriv))


def test_phase_unwrap_matches_navsim():
    h = np.array([3.0, -3.1, 3.05, -3.0, 0.1, 6.4])
    adj = np.zeros_like(h)
    adj[1:] = np.cumsum(np.round(np.diff(h) / (2 * np.pi)))
    want = h - 2 * np.pi * adj
    np.testing.assert_allclose(np.asarray(M.phase_unwrap(jnp.asarray(h, jnp.float32))), want, atol=1e-5)


def test_comfort_bounds_hand_built():
    st = np.zeros((2, 41, 11), np.float32)
    st[:, :, 3] = 10.0
    st[1, :, 5] = -5.0  # lon acc below -4.05
    c = np.asarray(_comfort(jnp.asarray(st)))
    assert c.tolist() == [1.0, 0.0]
    st2 = np.zeros((1, 41, 11), np.float32)
    st2[0, :, 2] = np.arange(41) * 0.1 * 1.0  # yaw rate 1.0 rad/s > 0.95
    assert float(_comfort(jnp.asarray(st2))[0]) == 0.0
    st2[0, :, 2] = np.arange(41) * 0.1 * 0.9
    assert float(_comfort(jnp.asarray(st2))[0]) == 1.0


# --------------------------------------------------------------------------
# Hand-built metric cases
# --------------------------------------------------------------------------


def _states_at(poses_xyh, speed):
    """Constant-speed states [1, T, 11] at the given rear-axle poses."""
    p = np.asarray(poses_xyh, np.float32)
    st = np.zeros((1, len(p), 11), np.float32)
    st[0, :, :3] = p
    st[0, :, 3] = speed
    return jnp.asarray(st)


@jax.jit
def _nc_jit(scene, states):
    coords = M.ego_coords(states)
    areas = M.ego_areas(scene, coords)
    return M.no_at_fault_collision(scene, states, coords, areas)


def _nc(scene, states):
    return float(_nc_jit(scene, states)[0])


def _line(x0, v, y=0.0, h=0.0, T=41):
    t = np.arange(T) * 0.1
    return np.stack([x0 + v * t * np.cos(h), y + v * t * np.sin(h), np.full(T, h)], -1)


def test_collision_classes_hand_built():
    # ego in lane l0 (local y = 0 is the lane centre), driving +x at 10 m/s
    # 1. rear-ending a moving vehicle ahead (front bumper): at fault -> 0
    sc = scene_from_json(_road([_agent("lead", "vehicle", 20.0, -1.75, vx=2.0)]))
    assert _nc(sc, _states_at(_line(0, 10), 10.0)) == 0.0
    # 2. static object ahead: stopped track -> 0.5
    sc = scene_from_json(_road([_agent("cone", "traffic_cone", 12.0, -1.75, length=0.5, width=0.5)]))
    assert _nc(sc, _states_at(_line(0, 10), 10.0)) == 0.5
    # 3. a vehicle hitting the ego from behind: rear -> not at fault
    sc = scene_from_json(_road([_agent("rear", "vehicle", -8.0, -1.75, vx=20.0)]))
    assert _nc(sc, _states_at(_line(0, 5), 5.0)) == 1.0
    # 4. ego stopped, hit by a moving vehicle from the side: stopped ego -> not at fault
    sc = scene_from_json(_road([_agent("side", "vehicle", 1.5, 6.0, h=-np.pi / 2, vy=-3.0)]))
    assert _nc(sc, _states_at(_line(0, 0), 0.0)) == 1.0
    # 5. lateral hit while staying in its lane: not at fault; while straddling lanes: at fault
    side = _agent("side", "vehicle", 0.0, 2.6, vx=10.0, vy=-0.6)  # beside the ego, behind its bumper
    sc = scene_from_json(_road([side]))
    in_lane = _states_at(_line(0, 10), 10.0)  # ego centre y = 0 (lane l0 centre in local frame)
    assert _nc(sc, in_lane) == 1.0
    straddle = _states_at(_line(0, 10, y=1.2), 10.0)
    assert _nc(sc, straddle) == 0.0
    # 6. stopped vehicle (agent at <= 0.05 m/s) is a stopped track: at fault
    sc = scene_from_json(_road([_agent("parked", "vehicle", 15.0, -1.75, vx=0.0)]))
    assert _nc(sc, _states_at(_line(0, 10), 10.0)) == 0.0


def test_dac_progress_and_areas_hand_built():
    sc = scene_from_json(_road())
    areas, dac, prog = _areas_dac_prog(sc, _states_at(_line(0, 10, y=0.0), 10.0))
    assert float(dac[0]) == 1.0
    assert not bool(areas["multiple_lanes"].any())
    np.testing.assert_allclose(float(prog[0]), 40.0, atol=1e-3)
    # drifting off the road to the right: DAC 0
    _, dac, _ = _areas_dac_prog(sc, _states_at(_line(0, 10, h=-0.1), 10.0))
    assert float(dac[0]) == 0.0
    # on the lane boundary: multiple lanes; backing up: progress clipped to 0
    areas, _, _ = _areas_dac_prog(sc, _states_at(_line(0, 10, y=1.75), 10.0))
    assert bool(areas["multiple_lanes"].all())
    _, _, prog = _areas_dac_prog(sc, _states_at(_line(0, -3), -3.0))
    assert float(prog[0]) == 0.0


def test_ttc_hand_built():
    sc = scene_from_json(_road([_agent("lead", "vehicle", 30.0, -1.75, vx=0.5)]))
    t = np.arange(41) * 0.1

    def braking(decel):
        v = np.maximum(10 - decel * t, 0.0)
        st = np.zeros((1, 41, 11), np.float32)
        st[0, :, 0] = np.cumsum(np.r_[0, v[:-1] * 0.1])
        st[0, :, 3] = v
        return jnp.asarray(st)

    # 4 m/s^2: stops after 12.5 m, front bumper ~17 m; the car creeps from 27.75 m: no TTC violation
    assert float(_ttc(sc, braking(4.0))[0]) == 1.0
    # 2 m/s^2: the 0.9 s projection at speed reaches the car ahead: TTC 0
    assert float(_ttc(sc, braking(2.0))[0]) == 0.0


def test_ep_normalisation_rules():
    prog = jnp.array([10.0, 3.0, 20.0, 4.0])
    mult = jnp.array([1.0, 1.0, 0.0, 0.0])
    ep = np.asarray(M.ego_progress_v1(prog, mult, jnp.float32(20.0), jnp.float32(1.0)))
    np.testing.assert_allclose(ep, [0.5, 0.15, 0.0, 0.0])
    ep = np.asarray(M.ego_progress_v1(prog, mult, jnp.float32(4.0), jnp.float32(1.0)))  # max 10 > 5
    np.testing.assert_allclose(ep, [1.0, 1.0, 0.0, 0.0])  # pairwise: max(3, 4) <= 5 -> 1
    ep = np.asarray(M.ego_progress_v1(jnp.array([3.0, 2.0]), jnp.array([1.0, 0.0]), jnp.float32(4.0), jnp.float32(1.0)))
    np.testing.assert_allclose(ep, [1.0, 0.0])  # max <= 5 m: 1, 0 when failing


# --------------------------------------------------------------------------
# Scene building
# --------------------------------------------------------------------------


def test_scene_padding_errors_name_the_size():
    d = _road([_agent(f"a{i}", "vehicle", 20.0 + 6 * i, 1.75, vx=5.0) for i in range(5)])
    with pytest.raises(SceneError, match="max_agents"):
        scene_from_json(d, ScoringConfig(max_agents=4))
    with pytest.raises(SceneError, match="max_lanes"):
        scene_from_json(d, ScoringConfig(max_lanes=1))
    with pytest.raises(SceneError, match="max_centerline_points"):
        scene_from_json(d, ScoringConfig(max_centerline_points=2))
    bad = copy.deepcopy(d)
    bad["agents"][0]["type"] = "spaceship"
    with pytest.raises(SceneError, match=r"agents\[0\]\.type"):
        scene_from_json(bad)
    bad = copy.deepcopy(d)
    del bad["ego"]
    with pytest.raises(SceneError, match="ego"):
        scene_from_json(bad)


def test_agent_presence_rules():
    ag = _agent("x", "vehicle", 10.0, 1.75, vx=2.0)
    ag["states"] = [None, None, ag["states"][2], None, ag["states"][4]] + [None] * 6
    single = _agent("s", "vehicle", 30.0, 1.75)
    single["states"] = [None] * 9 + [single["states"][9], None]  # only t = 4.5 s
    sc = scene_from_json(_road([ag, single]), version="v1")
    valid = np.asarray(sc.agent_valid)
    assert valid[:, 0].tolist() == [t >= 10 and t <= 20 for t in range(51)]  # steps 10..20, gap bridged
    np.testing.assert_allclose(np.asarray(sc.agent_boxes)[15, 0, 0], 10.0 + 2.0 * 1.5, atol=1e-4)
    assert valid[:, 1].all()  # exactly one entry: static at every step
    sc2 = scene_from_json(_road([ag, single]), version="v2")
    assert not np.asarray(sc2.agent_valid)[:, 1].any()  # v2 reads t <= 4 s only


def test_route_correction_prepends_backward_roadblocks(fixtures_dir):
    d = json.loads((fixtures_dir / "pdm_reference" / "scenarios" / "pub_002_intersection.json").read_text())
    d["route_roadblock_ids"] = ["rbc_WS", "S_out"]  # ego sits on W_in, off the given route
    _, info = scene_from_json(d, return_info=True)
    assert info["route"][:2] == ["W_in", "rbc_WS"]
    assert info["centerline_lanes"] == ["W_in_l1", "c_WS_l1", "S_out_l1"]


# --------------------------------------------------------------------------
# score_trajectories: batching and jit
# --------------------------------------------------------------------------


@pytest.fixture(scope="module")
def two_scenes(fixtures_dir):
    ref = json.loads((fixtures_dir / "pdm_reference" / "reference_v1.json").read_text())["scenarios"]
    out = []
    for name in ("pub_001_curved", "pub_007_carpark"):
        f = fixtures_dir / "pdm_reference" / "scenarios" / f"{name}.json"
        names, poses, _, _ = candidate_arrays(f)
        out.append((scene_from_json(f), _pad(poses, len(poses)), np.asarray(ref[name]["pdm_closed"]["poses_10hz"], np.float32)))
    return out


def test_batched_equals_looped_and_jit_equals_eager(two_scenes):
    # K = 16 (the CLI's padding) so the compiled scorer is shared with the fixture test
    fn = lambda s, t, p: score_trajectories_jit(s, t, pdm_closed_states=p)
    scenes = stack_scenes([s for s, _, _ in two_scenes])
    trajs = jnp.stack([t for _, t, _ in two_scenes])
    pdms = jnp.stack([p for _, _, p in two_scenes])
    batched = jax.jit(jax.vmap(lambda s, t, p: score_trajectories(s, t, pdm_closed_states=p)))(scenes, trajs, pdms)
    keys = ("nc", "dac", "ep", "ttc", "c", "pdms")
    perm = np.random.default_rng(0).permutation(PAD_CANDIDATES)
    for i, (s, t, p) in enumerate(two_scenes):
        looped = fn(s, t, p)
        for key in keys:
            np.testing.assert_allclose(np.asarray(batched[key][i]), np.asarray(looped[key]), atol=1e-5)
        # candidates are scored independently: permuting them permutes the scores
        permuted = fn(s, t[perm], p)
        for key in keys:
            np.testing.assert_allclose(np.asarray(permuted[key]), np.asarray(looped[key])[perm], atol=1e-5)


def test_jit_equals_eager_pieces(two_scenes):
    """jit == eager for the scorer's stages (the whole scorer eager is slow: see the slow test)."""
    s, t, p = two_scenes[1]
    st = jax.jit(S.simulate_trajectories)(t[:2], s.ego_state)
    pieces = lambda x: (M.comfort_v1(x), M.ego_areas(s, M.ego_coords(x))["non_drivable"],
                        M.raw_progress(s, M.ego_coords(x)))
    ev = pieces(st)
    jv = jax.jit(pieces)(st)
    for a, b in zip(ev, jv):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-4)


@pytest.mark.slow
def test_jit_equals_eager_full_scorer(two_scenes):
    s, t, p = two_scenes[1]
    eager = score_trajectories(s, t[:4], pdm_closed_states=p)
    jitted = jax.jit(lambda a, b, c: score_trajectories(a, b, pdm_closed_states=c))(s, t[:4], p)
    for key in ("nc", "dac", "ep", "ttc", "c", "pdms"):
        np.testing.assert_allclose(np.asarray(eager[key]), np.asarray(jitted[key]), atol=1e-4)


def test_bad_trajectory_shape_raises(two_scenes):
    s, _, p = two_scenes[0]
    with pytest.raises(ValueError, match="trajectories"):
        score_trajectories(s, np.zeros((3, 6, 3), np.float32), pdm_closed_states=p)


# --------------------------------------------------------------------------
# Agreement with the official NAVSIM v1.1 scorer
# --------------------------------------------------------------------------


def test_fixture_agreement_bar_v1(fixtures_dir):
    from resad_jax.pdm.__main__ import compare_reference

    res = compare_reference(fixtures_dir / "pdm_reference", "v1", reference_pdm_closed=True, verbose=False)
    st = res["stats"]
    for m in ("NC", "DAC", "TTC", "C"):
        assert st[m]["equal_frac"] >= 0.98, (m, st[m])
    assert st["EP"]["within_frac"] >= 0.95, st["EP"]
    assert st["PDMS"]["within_frac"] >= 0.95 and st["PDMS"]["mean_abs"] <= 0.01, st["PDMS"]
    assert res["passed"]


def _sequential_ignore_list(active, counts):
    """NAVSIM's loops, literally: events in order; skip ignored agents; an infraction scores 0,
    anything else puts the agent on the ignore list. Returns score [K]."""
    E, K, A = active.shape
    score = np.ones(K)
    for k in range(K):
        ignored = set()
        for e in range(E):
            for a in range(A):
                if not active[e, k, a] or a in ignored:
                    continue
                if counts[e, k, a]:
                    score[k] = 0.0
                else:
                    ignored.add(a)
    return score


def test_vectorised_ignore_lists_match_sequential_loops():
    rng = np.random.default_rng(7)
    for _ in range(20):
        active = rng.random((30, 5, 4)) < 0.15
        counts = rng.random((30, 5, 4)) < 0.3
        want = _sequential_ignore_list(active, counts)
        a, c = jnp.asarray(active), jnp.asarray(counts)
        order = jnp.arange(30)[:, None, None]
        first_count = jnp.min(jnp.where(a & c, order, 99), axis=0)
        first_skip = jnp.min(jnp.where(a & ~c, order, 99), axis=0)
        got = np.where(np.asarray(jnp.any(first_count < first_skip, axis=-1)), 0.0, 1.0)
        np.testing.assert_array_equal(got, want)


def test_ttc_and_nc_match_sequential_loops_on_fixture(fixtures_dir):
    """Scorer output == NAVSIM's sequential loops applied to our per-event geometry (a crowded scene)."""
    f = fixtures_dir / "pdm_reference" / "scenarios" / "pub_006_intersection.json"
    scene = scene_from_json(f)
    _, poses, _, _ = candidate_arrays(f)

    @jax.jit
    def run(sc, tr):
        st = S.simulate_trajectories(tr, sc.ego_state)
        co = M.ego_coords(st)
        ar = M.ego_areas(sc, co)
        inter = M.rear_axle_in_intersection(sc, st)
        return (M.ttc_events(sc, st, ar, inter), M.time_to_collision(sc, st, ar, inter),
                M.collision_events(sc, st, co, ar), M.no_at_fault_collision(sc, st, co, ar))

    (act, cnt), ttc, (ov, fault), nc = run(scene, poses)
    np.testing.assert_array_equal(np.asarray(ttc), _sequential_ignore_list(np.asarray(act), np.asarray(cnt)))
    ov, fault = np.asarray(ov), np.asarray(fault)
    pen = np.where(np.asarray(scene.agent_is_agent), 0.0, 0.5)
    want = np.ones(ov.shape[1])
    for k in range(ov.shape[1]):
        ignored = set()
        for t in range(ov.shape[0]):
            for a in range(ov.shape[2]):
                if ov[t, k, a] and a not in ignored:
                    if fault[t, k, a]:
                        want[k] = min(want[k], pen[a])  # at-fault hits are not ignored afterwards
                    else:
                        ignored.add(a)
    np.testing.assert_array_equal(np.asarray(nc), want)
    assert np.asarray(act).any() and (np.asarray(ttc) == 0).any()  # the scene exercises the logic
