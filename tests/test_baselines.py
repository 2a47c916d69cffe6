"""The non-learned baselines (resad_jax.baselines) on hand-built scenes: each score equals the value
derived by hand from the PDM rules; the batched program equals scoring each trajectory alone."""

import copy
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from resad_jax import baselines as B
from resad_jax.pdm.__main__ import _pad
from resad_jax.pdm.batch import stack_scenes
from resad_jax.pdm.build import scene_from_json
from resad_jax.pdm.score import score_trajectories_jit
from test_pdm_v1 import _agent, _road


def _with_human(d, traj):
    d = copy.deepcopy(d)
    d["human_trajectory"] = np.asarray(traj, float).tolist()
    return d


def _red_light_road(ego_x=0.0, ego_v=0.0):
    """Lane l0 (y in [-3.5, 0]) ends at x = 10; a red lane connector c0 from x = 10 to 30 (its own
    roadblock), then lane l2 to x = 150; the route runs through all three."""
    rect = lambda x0, x1, y0, y1: [[x0, y0], [x1, y0], [x1, y1], [x0, y1]]  # noqa: E731
    d = _road(ego_v=ego_v)
    d["map"] = {
        "roadblocks": [{"id": "rb0", "polygon": rect(-50, 10, -3.5, 0.0)},
                       {"id": "rbc", "polygon": rect(10, 30, -3.5, 0.0), "is_connector": True},
                       {"id": "rb2", "polygon": rect(30, 150, -3.5, 0.0)}],
        "lanes": [
            {"id": "l0", "roadblock": "rb0", "polygon": rect(-50, 10, -3.5, 0.0),
             "centerline": [[-50, -1.75], [10, -1.75]], "successors": ["c0"], "speed_limit_mps": 15.0},
            {"id": "c0", "roadblock": "rbc", "polygon": rect(10, 30, -3.5, 0.0),
             "centerline": [[10, -1.75], [30, -1.75]], "successors": ["l2"], "speed_limit_mps": 15.0},
            {"id": "l2", "roadblock": "rb2", "polygon": rect(30, 150, -3.5, 0.0),
             "centerline": [[30, -1.75], [150, -1.75]], "successors": [], "speed_limit_mps": 15.0},
        ],
    }
    d["route_roadblock_ids"] = ["rb0", "rbc", "rb2"]
    d["traffic_lights"] = [{"lane_connector_id": "c0", "red": True}]
    d["ego"]["x"] = ego_x
    return d


@pytest.fixture(scope="module")
def scored():
    """Three hand-built scenes scored in one batch (one compile)."""
    stopped = _road([_agent("parked", "vehicle", 40.0, -1.75)], ego_v=10.0)  # a stopped car 40 m ahead
    free = _road(ego_v=0.0)  # an empty road, the ego at rest
    red = _red_light_road(ego_x=5.0, ego_v=0.0)  # at rest, front bumper ~4 m past the connector start - 5 m
    dicts = {"stopped_car": _with_human(stopped, np.stack([np.linspace(1.2, 8.0, 8), np.zeros(8), np.zeros(8)], -1)),
             "free_road": _with_human(free, np.zeros((8, 3))),
             "red_light": _with_human(red, np.zeros((8, 3)))}
    scenes = {k: scene_from_json(v) for k, v in dicts.items()}
    names = list(scenes)
    out = B.score_baselines(stack_scenes([scenes[n] for n in names]), "v1")
    return {n: {m: out[m][i] for m in out} for i, n in enumerate(names)}, scenes


def col(res, name):
    return B.NAMES.index(name)


def test_constant_velocity_into_a_stopped_car_scores_zero(scored):
    res, _ = scored
    r = res["stopped_car"]
    j = col(r, "constant_velocity")
    # 10 m/s for 4 s along the lane: the front bumper reaches the stopped car (rear at 37.75 m) -> at-fault
    # collision with a stopped vehicle: NC = 0, so PDMS = 0 whatever the rest.
    assert r["nc"][j] == 0.0 and r["pdms"][j] == 0.0
    assert r["pdms"][col(r, "constant_velocity_heading")] == 0.0  # vy = 0: the same trajectory
    # PDM-Closed brakes for it (its IDM sees the car): no collision
    assert r["nc"][col(r, "pdm_closed")] == 1.0


def test_stand_still_on_a_free_road_is_seven_twelfths(scored):
    res, _ = scored
    r = res["free_road"]
    j = col(r, "stand_still")
    # at rest and staying: NC = DAC = TTC = C = 1; PDM-Closed accelerates (IDM, > 5 m in 4 s), so
    # EP = 0 m / its progress = 0 -> PDMS = (5 * 0 + 5 * 1 + 2 * 1) / 12
    assert [r[m][j] for m in ("nc", "dac", "ttc", "c")] == [1.0, 1.0, 1.0, 1.0]
    assert r["ep"][j] == 0.0
    assert r["pdms"][j] == pytest.approx(7.0 / 12.0, abs=1e-6)
    # constant velocity at 0 m/s is standing still; the expert here also stays (zeros)
    assert r["pdms"][col(r, "constant_velocity")] == pytest.approx(7.0 / 12.0, abs=1e-6)
    assert r["pdms"][col(r, "expert")] == pytest.approx(7.0 / 12.0, abs=1e-6)
    assert r["pdms"][col(r, "pdm_closed")] > 0.9


def test_stand_still_on_a_red_light_scores_one(scored):
    res, _ = scored
    r = res["red_light"]
    j = col(r, "stand_still")
    # at rest before the red connector: PDM-Closed is held by the light too (progress < 5 m), so
    # EP = 1 by NAVSIM's rule (every progress below 5 m -> 1); all other sub-scores 1 -> PDMS 1.
    assert [r[m][j] for m in ("nc", "dac", "ep", "ttc", "c", "pdms")] == [1.0] * 6


def test_batched_equals_scoring_each_trajectory_alone(scored):
    res, scenes = scored
    sc = scenes["stopped_car"]
    from resad_jax.pdm.pdm_closed import pdm_closed_poses

    ref = np.asarray(jax.jit(pdm_closed_poses)(sc))
    trajs = np.asarray(jax.jit(B.baseline_trajectories)(sc, ref))
    np.testing.assert_allclose(trajs[0], 0.0)
    np.testing.assert_allclose(trajs[1][:, 0], 10.0 * 0.5 * np.arange(1, 9), rtol=1e-6)
    np.testing.assert_allclose(trajs[3], np.asarray(sc.human_trajectory), atol=1e-6)
    np.testing.assert_allclose(trajs[4], ref[5::5], atol=1e-6)
    # Scored alone against the same PDM-Closed poses (what score_scene passes as the EP reference),
    # padded to 16 candidates: the scorer program test_pdm_v1 / test_pdm_scene_build compile too.
    alone = score_trajectories_jit(sc, jnp.asarray(_pad(trajs, len(trajs))), pdm_closed_states=jnp.asarray(ref))
    for m in ("nc", "dac", "ep", "ttc", "c", "pdms"):
        np.testing.assert_allclose(res["stopped_car"][m], np.asarray(alone[m])[:len(trajs)], atol=1e-5, err_msg=m)


def test_bootstrap_interval_covers_and_clusters():
    rng = np.random.default_rng(0)
    v = rng.normal(0.5, 0.1, 400)
    m, lo, hi = B.bootstrap_mean_ci(v, n_boot=2000)
    se = 0.1 / np.sqrt(400)
    assert lo < m < hi and hi - lo == pytest.approx(2 * 1.96 * se, rel=0.15)
    # 40 groups of 10 identical values: the cluster interval is ~sqrt(10) times wider
    g = np.repeat(np.arange(40), 10)
    w = np.repeat(rng.normal(0.5, 0.1, 40), 10)
    _, lo1, hi1 = B.bootstrap_mean_ci(w)
    _, lo2, hi2 = B.bootstrap_mean_ci(w, groups=g)
    assert (hi2 - lo2) / (hi1 - lo1) == pytest.approx(np.sqrt(10), rel=0.25)


def test_split_cache_and_subset(tmp_path, monkeypatch):
    """split_baselines writes its cache once and reads it back; a changed log file changes the key."""
    from resad_jax.config import Config

    calls = []

    def fake_batch(scenes, version):
        n = np.asarray(scenes.ego_state).shape[0]
        calls.append(n)
        v = np.asarray(scenes.ego_state)[:, 3]
        return {m: np.repeat(v[:, None], 5, 1) for m in ("nc", "dac", "ep", "ttc", "c", "pdms")}

    monkeypatch.setattr(B, "_score_batch", fake_batch)
    root = tmp_path / "ds"
    (root / "navsim_logs" / "test").mkdir(parents=True)
    (root / "navsim_logs" / "test" / "a.pkl").write_bytes(b"x")
    scenes = {f"t{i}": scene_from_json(_road(ego_v=float(i))) for i in range(3)}
    monkeypatch.setattr(B, "scoring_scenes", lambda r, s, c, tokens=None, references=True: (list(scenes), iter(scenes.values())))
    cfg = Config()
    res = B.split_baselines(root, "test", cfg, "v1", batch_size=2)
    assert not res["cached"] and res["tokens"] == ["t0", "t1", "t2"] and calls == [2, 2]
    assert res["scores"]["expert"]["pdms"] == [0.0, 1.0, 2.0]
    again = B.split_baselines(root, "test", cfg, "v1", batch_size=2)
    assert again["cached"] and calls == [2, 2] and again["summary"] == json.loads(json.dumps(res["summary"]))
    assert B.subset_summary(again, ["t2", "t0"])["stand_still"]["pdms"] == pytest.approx(1.0)
    with pytest.raises(KeyError, match="t9"):
        B.subset_summary(again, ["t9"])
    (root / "navsim_logs" / "test" / "a.pkl").write_bytes(b"xy")  # the data changed: recomputed
    B.split_baselines(root, "test", cfg, "v1", batch_size=2)
    assert calls == [2, 2, 2, 2]


def test_stratified_log_bootstrap_removes_between_type_variance():
    rng = np.random.default_rng(1)
    logs = np.repeat(np.arange(40), 5)
    strata = logs % 2  # two scenario types, 20 logs each, very different means
    v = np.where(strata == 0, 0.9, 0.3) + np.repeat(rng.normal(0, 0.02, 40), 5)
    _, lo1, hi1 = B.bootstrap_mean_ci(v, groups=logs)
    m, lo2, hi2 = B.bootstrap_mean_ci(v, groups=logs, strata=strata)
    assert lo2 < m < hi2 and (hi2 - lo2) < 0.2 * (hi1 - lo1)


def test_the_baselines_command_lives_in_benchmarks(capsys):
    """`python -m resad_jax.benchmarks.baselines` parses the arguments; the library module parses none (#15)."""
    from resad_jax import baselines
    from resad_jax.benchmarks import baselines as cli

    with pytest.raises(SystemExit) as exit_info:
        cli.main(["--help"])
    assert exit_info.value.code == 0 and "--bootstrap" in capsys.readouterr().out
    assert not hasattr(baselines, "main")
