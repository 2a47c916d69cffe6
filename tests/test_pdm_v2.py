"""EPDMS v2 (resad_jax/pdm/metrics_v2.py), result tables and P_m (resad_jax/pdm/tables.py)."""

import dataclasses
import functools
import json
import math
from pathlib import Path

import numpy as np
import pytest

import jax
import jax.numpy as jnp

from resad_jax.pdm import metrics as M
from resad_jax.pdm import metrics_v2 as M2
from resad_jax.pdm import score as PS
from resad_jax.pdm import tables
from resad_jax.pdm.simulate import ANG_ACC, ANG_VEL, AX, HEADING, VX, X, Y

# ------------------------------------------------------------------ hand-built scene


def _rect(x0, x1, y0, y1):
    return [[x1, y1], [x0, y1], [x0, y0], [x1, y0]]


def _scene_dict(red=False, human=None, intersection=False):
    """A straight road along +x: two lanes in the ego's direction (y in [-2, 2] ego lane, [2, 6] left
    lane), one oncoming lane (y in [6, 10]); a lane connector 40..60 m (red light optional)."""
    lanes, roadblocks = [], []
    for j, (x0, x1) in enumerate(((-50.0, 40.0), (40.0, 60.0), (60.0, 200.0))):
        rb = f"rb{j}"
        roadblocks.append({"id": rb, "polygon": _rect(x0, x1, -2.0, 6.0), "is_connector": j == 1})
        for k, (y0, y1) in enumerate(((-2.0, 2.0), (2.0, 6.0))):
            yc = 0.5 * (y0 + y1)
            succ = [f"rb{j + 1}_l{k}"] if j < 2 else []
            lanes.append({"id": f"rb{j}_l{k}", "roadblock": rb, "polygon": _rect(x0, x1, y0, y1),
                          "centerline": [[x, yc] for x in np.linspace(x0, x1, 6).tolist()],
                          "successors": succ, "speed_limit_mps": 10.0})
    roadblocks.append({"id": "onc", "polygon": _rect(-50.0, 200.0, 6.0, 10.0)})
    lanes.append({"id": "onc_l0", "roadblock": "onc", "polygon": _rect(-50.0, 200.0, 6.0, 10.0),
                  "centerline": [[x, 8.0] for x in np.linspace(200.0, -50.0, 6).tolist()],
                  "successors": [], "speed_limit_mps": 10.0})
    m = {"roadblocks": roadblocks, "lanes": lanes}
    if intersection:
        m["intersections"] = [{"id": "isec", "polygon": _rect(40.0, 60.0, -2.0, 10.0)}]
    d = {
        "name": "hand",
        "map": m,
        "route_roadblock_ids": ["rb0", "rb1", "rb2"],
        "ego": {"x": 0.0, "y": 0.0, "heading": 0.0, "vx": 8.0, "vy": 0.0, "ax": 0.0, "ay": 0.0},
        "agents": [],
        "traffic_lights": [{"lane_connector_id": "rb1_l0", "red": bool(red)}],
    }
    if human is not None:
        d["human_trajectory"] = np.asarray(human).tolist()
    return d


def _straight(v=8.0, y_end=0.0, t_lc=(1.0, 3.0)):
    """8 poses at 0.5 ... 4 s: constant speed, optional smooth lateral move to y_end."""
    t = np.arange(1, 9) * 0.5
    x = v * t
    s = np.clip((t - t_lc[0]) / (t_lc[1] - t_lc[0]), 0, 1)
    y = y_end * (3 * s**2 - 2 * s**3)
    h = np.arctan2(np.gradient(y, x), 1.0)
    return np.stack([x, y, h], -1).astype(np.float32)


@pytest.fixture(scope="module")
def hand():
    from resad_jax.pdm.build import scene_from_json

    return dict(
        plain=scene_from_json(_scene_dict(), version="v2"),
        red=scene_from_json(_scene_dict(red=True), version="v2"),
        isec=scene_from_json(_scene_dict(intersection=True), version="v2"),
    )


def _sim(scene, traj):
    from resad_jax.pdm.simulate import simulate_trajectories

    return simulate_trajectories(jnp.asarray(traj), scene.ego_state)


def _states(x0, v, y=0.0, n=41):
    """Hand-built states [41, 11]: constant speed v along +x from x0 at lateral offset y (array ok)."""
    st = np.zeros((n, 11), np.float32)
    st[:, X] = x0 + v * 0.1 * np.arange(n)
    st[:, Y] = y
    st[:, VX] = v
    return st


_tlc = jax.jit(lambda sc, st: M2.traffic_light_compliance(sc, M.ego_coords(st)))


def test_tlc_zero_and_one(hand):
    trajs = jnp.asarray(np.stack([_states(20.0, 8.0), _states(0.0, 2.0)]))  # enters x >= 40 / stays out
    for key, expect in (("red", [0.0, 1.0]), ("plain", [1.0, 1.0])):
        sc = hand[key]
        np.testing.assert_array_equal(np.asarray(_tlc(sc, trajs)), expect)
    # red only from step 20 on: the slow plan (front bumper past 40 m only late) depends on timing
    sc = hand["red"]
    lane_red = np.asarray(sc.lane_red).copy()
    on = lane_red.any(1)
    lane_red[on, :30] = False
    sc_late = dataclasses.replace(sc, lane_red=jnp.asarray(lane_red))
    early = jnp.asarray(_states(34.0, 2.0)[None])  # front bumper 38.0 -> 46.0, inside from ~step 5
    stopped = jnp.asarray(_states(40.0, 0.0, n=41)[None])  # standing in the connector all the time
    assert float(_tlc(sc_late, jnp.concatenate([stopped, stopped]))[0]) == 0.0
    assert float(_tlc(sc_late, jnp.concatenate([early, early]))[0]) == 0.0
    before = jnp.asarray(_states(20.0, 1.0)[None])  # front bumper 24 -> 28 m: never reaches 40 m
    assert float(_tlc(sc_late, jnp.concatenate([before, before]))[0]) == 1.0


@jax.jit
def _ddc_jit(sc, st):
    coords = M.ego_coords(st)
    areas = M.ego_areas(sc, coords)
    return M.driving_direction_compliance(coords, areas, M2.centre_in_intersection(sc, coords))


def _ddc(sc, st):
    st = np.asarray(st)
    pad = np.concatenate([st, np.repeat(st[-1:], 4 - len(st), 0)], 0)  # one compiled shape
    return np.asarray(_ddc_jit(sc, jnp.asarray(pad)))[: len(st)]


def test_ddc_one_half_zero(hand):
    sc = hand["plain"]
    # rear axle at y = 8 - 0 (centre in the oncoming lane y in [6, 10]): distance per 1 s window
    own = _states(0.0, 8.0, y=0.0)
    fast_onc = _states(0.0, 8.0, y=8.0)  # 8 m per window -> 0
    slow_onc = _states(0.0, 3.0, y=8.0)  # 3 m per window -> 0.5
    creep_onc = _states(0.0, 1.5, y=8.0)  # 1.5 m per window -> 1
    np.testing.assert_array_equal(_ddc(sc, np.stack([own, fast_onc, slow_onc, creep_onc])), [1.0, 0.0, 0.5, 1.0])
    # v2: steps with the centre inside an intersection add nothing (x in [40, 60])
    in_isec = _states(40.0, 1.0, y=8.0)  # centre x 41.5 -> 45.5, always inside
    assert _ddc(hand["plain"], np.stack([_states(40.0, 8.0, y=8.0)]))[0] == 0.0
    np.testing.assert_array_equal(_ddc(hand["isec"], np.stack([in_isec, _states(40.0, 8.0, y=8.0)])), [1.0, 0.0])


def test_lane_keeping_zero_one_and_intersection(hand):
    sc = hand["plain"]
    stay = _states(0.0, 8.0, y=0.0)
    off = _states(0.0, 8.0, y=0.8)  # 0.8 m off the centerline for all 41 steps
    y = np.zeros(41)
    y[5:24] = 0.8  # 19 consecutive steps off: not enough
    brief = _states(0.0, 8.0, y=y)
    y2 = np.zeros(41)
    y2[5:25] = 0.8  # 20 consecutive steps: fails
    exact = _states(0.0, 8.0, y=y2)
    trajs = jnp.asarray(np.stack([stay, off, brief, exact]))
    coords = M.ego_coords(trajs)
    lk = np.asarray(M2.lane_keeping(sc, coords, M2.centre_in_intersection(sc, coords)))
    np.testing.assert_array_equal(lk, [1.0, 0.0, 1.0, 0.0])
    # intersection steps neither count nor reset: 10 off, 5 in an intersection, 10 off -> 20 -> LK 0
    isec = np.zeros((1, 41), bool)
    isec[0, 15:20] = True
    y3 = np.zeros(41)
    y3[5:30] = 0.8
    c3 = M.ego_coords(jnp.asarray(_states(0.0, 8.0, y=y3)[None]))
    assert float(M2.lane_keeping(sc, c3, jnp.asarray(isec))[0]) == 0.0
    y4 = np.zeros(41)
    y4[5:29] = 0.8  # 24 off, 5 of them in the intersection -> 19 counted
    c4 = M.ego_coords(jnp.asarray(_states(0.0, 8.0, y=y4)[None]))
    assert float(M2.lane_keeping(sc, c4, jnp.asarray(isec))[0]) == 1.0
    assert float(M2.lane_keeping(sc, coords[1:2], jnp.ones((1, 41), bool))[0]) == 1.0


def test_lane_keeping_closed_form_equals_the_counter_rule():
    """LK's closed form against NAVSIM's counter, stated step by step (random far / intersection steps)."""
    rng = np.random.default_rng(0)
    far = rng.random((64, 41)) < rng.uniform(0.5, 1.0, (64, 1))
    isec = rng.random((64, 41)) < rng.uniform(0.0, 0.4, (64, 1))
    dist = np.where(far, 1.0, 0.0)
    coords = jnp.zeros((64, 41, 5, 2))
    got = np.asarray(M2.lane_keeping(None, coords, jnp.asarray(isec), distance=lambda scene, pts: jnp.asarray(dist)))
    want = []
    for f, i in zip(far, isec):
        count, fail = 0, False
        for f_t, i_t in zip(f, i):
            count = count if i_t else (count + 1 if f_t else 0)
            fail |= count >= M2.LK_STEPS
        want.append(0.0 if fail else 1.0)
    np.testing.assert_array_equal(got, want)
    assert 0 < np.sum(got) < len(got)


def test_centre_acceleration_and_history_comfort(hand):
    sc = hand["plain"]
    st = np.zeros((1, 41, 11), np.float32)
    st[0, :, ANG_VEL] = 0.5
    st[0, :, ANG_ACC] = 0.2
    st[0, :, AX] = 1.0
    ax_c, ay_c = M2.centre_acceleration(jnp.asarray(st))
    np.testing.assert_allclose(np.asarray(ax_c), 1.0 + 1.461 * (0.25 + 0.2), rtol=1e-6)
    states = jnp.asarray(np.stack([_states(0.0, 8.0)]))
    hc = jax.jit(M2.history_comfort)
    assert float(hc(sc, states)[0]) == 1.0  # constant speed, history at constant speed
    # an uncomfortable history (braking at 6 m/s^2 until t = -0.2 s) fails HC for the same plan
    hist = np.asarray(sc.ego_history_10hz).copy()
    hist[:, AX] = -6.0
    sc_bad = dataclasses.replace(sc, ego_history_10hz=jnp.asarray(hist))
    assert float(hc(sc_bad, states)[0]) == 0.0
    # signals vs scipy savgol on a random signal (windows 8 / 15, poly 2)
    scipy_signal = pytest.importorskip("scipy.signal")
    rng = np.random.default_rng(0)
    x = rng.normal(size=(2, 55, 11))
    sig = M2.history_comfort_signals(jnp.asarray(x, jnp.float32))
    axc = x[..., AX] + 1.461 * (x[..., ANG_VEL] ** 2 + x[..., ANG_ACC])
    np.testing.assert_allclose(np.asarray(sig["lon_accel"]), scipy_signal.savgol_filter(axc, 8, 2, axis=-1),
                               atol=1e-4)
    lj = scipy_signal.savgol_filter(scipy_signal.savgol_filter(axc, 8, 2, axis=-1), 15, 2, deriv=1, delta=0.1, axis=-1)
    np.testing.assert_allclose(np.asarray(sig["lon_jerk"]), lj, atol=2e-3)
    ya = scipy_signal.savgol_filter(np.unwrap(x[..., HEADING]), 5, 3, deriv=2, delta=0.1, axis=-1)
    unwrapped = np.asarray(M.phase_unwrap(jnp.asarray(x[..., HEADING], jnp.float32)))
    ya = scipy_signal.savgol_filter(unwrapped, 5, 3, deriv=2, delta=0.1, axis=-1)
    np.testing.assert_allclose(np.asarray(sig["yaw_accel"]), ya, atol=5e-3)


_REF = np.stack([np.arange(41) * 0.8, np.zeros(41), np.zeros(41)], -1).astype(np.float32)


@jax.jit
def _score(sc, trajs, prev, mask):
    """One compiled score_v2 (K = 2, previous frame given, fixed reference) for all hand-built tests."""
    return PS.score_v2(sc, trajs, prev, mask, reference_poses=jnp.asarray(_REF))


def test_extended_comfort_with_and_without_previous(hand):
    sc = hand["plain"]
    traj = _straight(8.0)
    # the same constant-speed plan seen 0.5 s earlier (from previous_ego, in its frame) -> EC 1;
    # a plan that brakes hard in the previous frame -> EC 0
    brake_prev = _straight(8.0) * np.array([0.4, 1, 1], np.float32)
    trajs = jnp.asarray(np.stack([traj, traj]))
    prev = jnp.asarray(np.stack([_straight(8.0), brake_prev]))
    out = _score(sc, trajs, prev, jnp.array([True, True]))
    np.testing.assert_array_equal(np.asarray(out["ec"]), [1.0, 0.0])
    d = {k: np.asarray(v) for k, v in out.items()}
    w = 5 * d["ep"] + 5 * d["ttc"] + 2 * d["lk"] + 2 * d["hc"]
    mult = d["nc"] * d["dac"] * d["ddc"] * d["tlc"]
    np.testing.assert_allclose(d["epdms"], mult * (w + 2 * d["ec"]) / 16, rtol=1e-6)  # /16 with EC
    # without a previous frame: EC NaN and EPDMS drops EC and its weight (/14)
    o2 = _score(sc, trajs, prev, jnp.array([False, True]))
    assert np.isnan(float(o2["ec"][0])) and float(o2["ec"][1]) == 0.0
    np.testing.assert_allclose(float(o2["epdms"][0]), mult[0] * w[0] / 14, rtol=1e-6)
    # EC features on a constant-speed straight: zero differences -> EC 1 directly
    st = jnp.asarray(np.stack([_states(0.0, 8.0)]))
    assert float(M2.two_frame_extended_comfort(st, st)[0]) == 1.0
    nan_ec = {k: jnp.ones(1) for k in ("nc", "dac", "ddc", "tlc", "ep", "ttc", "lk", "hc")}
    nan_ec["ec"] = jnp.array([jnp.nan])
    assert float(PS.epdms(nan_ec)[0]) == pytest.approx(1.0)
    nan_ec["ec"] = jnp.array([0.0])
    assert float(PS.epdms(nan_ec)[0]) == pytest.approx(14 / 16)


def test_ep_v2_unmasked_numerator():
    prog = jnp.array([10.0, 20.0, 3.0])
    mult = jnp.array([1.0, 0.0, 1.0])
    ep = np.asarray(M2.ego_progress_v2(prog, mult, jnp.asarray(15.0), jnp.asarray(1.0)))
    np.testing.assert_allclose(ep, [10 / 15, 1.0, 3 / 15], rtol=1e-6)  # failing candidate keeps EP (clipped)
    ep_small = np.asarray(M2.ego_progress_v2(jnp.array([2.0]), jnp.array([0.0]), jnp.asarray(4.0), jnp.asarray(1.0)))
    assert ep_small[0] == 1.0  # max masked progress <= 5 m -> 1


def test_human_filter(hand):
    from resad_jax.pdm.build import scene_from_json

    # the human changes lane (LK 0 for the human) -> LK := 1 for every candidate
    human = _straight(8.0, 4.0, (0.0, 1.0))
    sc = scene_from_json(_scene_dict(human=human), version="v2")
    offset = _straight(8.0, 1.0, (0.0, 0.5))
    trajs = jnp.asarray(np.stack([offset, _straight(8.0)]))
    prev = trajs
    mask = jnp.array([False, False])
    with_f = _score(sc, trajs, prev, mask)
    without = _score(dataclasses.replace(sc, has_human=jnp.asarray(False)), trajs, prev, mask)  # synthetic scene
    assert float(without["lk"][0]) == 0.0 and float(with_f["lk"][0]) == 1.0
    assert float(with_f["epdms"][0]) == pytest.approx(float(without["epdms"][0]) + 2.0 / 14, abs=1e-6)
    _, h = jax.jit(PS.human_penalty_filter)(sc, {k: with_f[k] for k in M2.FILTERED})
    assert float(h["lk"]) == 0.0 and float(h["nc"]) == 1.0 and float(h["dac"]) == 1.0
    np.testing.assert_array_equal(np.asarray(_score(hand["plain"], trajs, prev, mask)["lk"]), [0.0, 1.0])


# ------------------------------------------------------------------ fixture agreement (v2)


def test_v2_fixture_agreement(fixtures_dir):
    """The v2 agreement bar, all 24 public scenarios in one batched (vmapped over scenes) program."""
    check_v2_fixture_agreement(fixtures_dir)


V2_FIXTURE_K = 10  # candidates per scene in the batched v2 fixture program (the most any fixture has)

score_v2_batch = jax.jit(jax.vmap(lambda s, t, p, m, r: PS.score_v2(s, t, p, m, reference_poses=r)))


@functools.lru_cache(maxsize=1)
def v2_fixture_batch(fixtures_dir):
    """All public v2 scenarios scored in one batched (vmapped over scenes) program, once per session:
    dict(names, cands, scenes (one per scenario), inputs (poses, previous poses, previous mask,
    PDM-Closed poses; each [S, ...], candidates padded to V2_FIXTURE_K), ref, out {metric: [S, K]}).
    test_pdm_scene_build's padding test reuses it as the unpadded scores."""
    from resad_jax.pdm.batch import stack_scenes
    from resad_jax.pdm.build import candidate_arrays, scene_from_json

    d = Path(fixtures_dir) / "pdm_reference"
    ref = json.loads((d / "reference_v2.json").read_text())["scenarios"]
    names = sorted(ref)
    KP = V2_FIXTURE_K
    scenes, poses, prevs, masks, refs, cands = [], [], [], [], [], []
    for n in names:
        path = d / "scenarios" / f"{n}.json"
        scenes.append(scene_from_json(path, version="v2"))
        cn, p, pp, hp = candidate_arrays(path)
        K = len(cn)
        assert K <= KP
        pad = lambda a: np.concatenate([a, np.repeat(a[-1:], KP - K, 0)], 0)
        poses.append(pad(p)), prevs.append(pad(pp)), masks.append(pad(hp))
        refs.append(np.asarray(ref[n]["pdm_closed"]["poses_10hz"], np.float32))
        cands.append(cn)
    inputs = tuple(np.stack(x) for x in (poses, prevs, masks, refs))
    out = score_v2_batch(stack_scenes(scenes), *map(jnp.asarray, inputs))
    return dict(names=names, cands=cands, scenes=scenes, inputs=inputs, ref=ref,
                out={k: np.asarray(v) for k, v in out.items()})


def check_v2_fixture_agreement(fixtures_dir):
    """The issue's bar: NC, DAC, DDC, TLC, TTC, LK, HC, EC equal on >= 98% of candidates; |dEPDMS| <= 0.02
    on >= 95%, mean <= 0.01 (reference EPDMS recomputed from the reference sub-metrics with EC dropped
    where `ec_assumed`). The fixture's PDM-Closed poses are used here; tests/test_pdm_closed.py checks
    that ours equal them."""
    batch = v2_fixture_batch(fixtures_dir)
    names, cands, ref, out = batch["names"], batch["cands"], batch["ref"], batch["out"]
    keys = ["nc", "dac", "ddc", "tlc", "ttc", "lk", "hc", "ec"]
    equal = {k: [] for k in keys}
    d_epdms, d_ep = [], []
    for i, n in enumerate(names):
        for j, c in enumerate(cands[i]):
            rc = ref[n]["candidates"][c]
            r = {k: (math.nan if rc[k.upper()] is None else float(rc[k.upper()])) for k in keys + ["ep"]}
            for k in keys:
                a, b = r[k], out[k][i, j]
                equal[k].append((math.isnan(a) and math.isnan(b)) or a == b)
            w = 5 * r["ep"] + 5 * r["ttc"] + 2 * r["lk"] + 2 * r["hc"]
            mult = r["nc"] * r["dac"] * r["ddc"] * r["tlc"]
            target = mult * w / 14 if rc["ec_assumed"] else rc["EPDMS"]
            d_epdms.append(abs(out["epdms"][i, j] - target))
            d_ep.append(abs(out["ep"][i, j] - r["ep"]))
    for k in keys:
        assert np.mean(equal[k]) >= 0.98, f"{k}: equal on {np.mean(equal[k]):.3f} of candidates"
    d_epdms = np.asarray(d_epdms)
    assert np.mean(d_epdms <= 0.02) >= 0.95 and d_epdms.mean() <= 0.01, (np.mean(d_epdms <= 0.02), d_epdms.mean())
    assert np.mean(np.asarray(d_ep) <= 0.02) >= 0.95


# ------------------------------------------------------------------ tables and P_m


def test_csv_round_trip(tmp_path):
    rows = [
        {"token": "a", "nc": 1.0, "dac": 1.0, "ddc": 0.5, "tlc": 1.0, "ep": 0.9517338356286039, "ttc": 1.0,
         "lk": 0.0, "hc": 1.0, "ec": float("nan"), "score": 0.7},
        {"token": "b", "nc": 0.5, "dac": 1.0, "ddc": 1.0, "tlc": 1.0, "ep": 1 / 3, "ttc": 0.0, "lk": 1.0,
         "hc": 1.0, "ec": 1.0, "score": 0.123456789012345},
        {"token": "failed", "nc": float("nan"), "dac": float("nan"), "ddc": float("nan"), "tlc": float("nan"),
         "ep": float("nan"), "ttc": float("nan"), "lk": float("nan"), "hc": float("nan"), "ec": float("nan"),
         "score": float("nan")},
    ]
    p = tmp_path / "res.csv"
    avg = tables.write_csv(p, rows, "v2", config_hash="abc123")
    with pytest.raises(FileExistsError):
        tables.write_csv(p, rows, "v2")
    back = tables.read_csv(p)
    assert back["version"] == "v2" and back["scenes"] == 3 and back["failed"] == 1
    assert back["config_hash"] == "abc123"
    for r, b in zip(rows, back["rows"]):
        for k, v in r.items():
            if k == "token":
                assert b[k] == v
            else:
                assert (math.isnan(v) and math.isnan(b[k])) or b[k] == v
    # average: failed scene excluded; NaN EC skipped
    assert back["average"]["score"] == pytest.approx((0.7 + 0.123456789012345) / 2)
    assert back["average"]["ec"] == 1.0 and back["average"]["nc"] == 0.75
    assert back["average"] == avg
    # v1 columns
    r1 = [{"token": "x", "nc": 1, "dac": 1, "ddc": 1, "ep": 0.5, "ttc": 1, "c": 1, "score": 0.79}]
    tables.write_csv(tmp_path / "v1.csv", r1, "v1")
    assert tables.read_csv(tmp_path / "v1.csv")["columns"] == ["token", "nc", "dac", "ddc", "ep", "ttc", "c", "score"]
    with pytest.raises(tables.TableError, match="missing"):
        tables.write_csv(tmp_path / "bad.csv", [{"token": "x"}], "v1")


def test_p_m():
    s = np.array([[1.0, 0.5, 0.0], [0.9, 0.9, 0.9]])
    r = tables.p_m(s)
    np.testing.assert_allclose(r["per_scene"], [0.5, 0.9])
    assert r["mean"] == pytest.approx(0.7)
    r2 = tables.p_m(s, valid=np.array([[1, 1, 0], [1, 0, 0]], bool))
    np.testing.assert_allclose(r2["per_scene"], [0.75, 0.9])
    r3 = tables.p_m([[1.0, 0.0], [0.5]])  # ragged
    np.testing.assert_allclose(r3["per_scene"], [0.5, 0.5])
    with pytest.raises(tables.TableError):
        tables.p_m(np.zeros(3))
