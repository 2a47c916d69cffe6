"""The planner lab's in-memory data source (resad_jax.benchmarks.planner_lab)."""

from configs import resad_tiny
from resad_jax.benchmarks import planner_lab


def test_memory_source_over_a_val_only_pickle():
    """`analyze` reads a `build --splits val` pickle: no train split is needed for that (it raised
    KeyError 'train' before); with one, the train size is its token count."""
    config = resad_tiny.get_config()
    val_only = planner_lab.MemorySource(config, {"val": {"tokens": ["a", "b"], "arrays": {}}})
    assert val_only.num_train_samples == 0
    both = planner_lab.MemorySource(config, {"val": {"tokens": ["a"]}, "train": {"tokens": ["x", "y", "z"]}})
    assert both.num_train_samples == 3


def test_body_rows_and_pdms_imitation():
    """`lab.body_only` keeps a cached row's first K (the body's) candidates and renormalises their
    imitation targets (uniform where the vocabulary held all of the mass); `lab.imitation_pdms=T` is
    softmax(PDMS / T) of the row's cached sub-scores, PDMS = NC DAC (5 EP + 5 TTC + 2 C) / 12."""
    import numpy as np
    import pytest

    cache = {"context": {"x": np.zeros((2, 1))}, "candidates": np.arange(2 * 4 * 8 * 3, dtype=np.float32).reshape(2, 4, 8, 3),
             "imitation": np.array([[0.1, 0.3, 0.6, 0.0], [0.0, 0.0, 1.0, 0.0]], np.float32),
             "targets": {m: np.ones((2, 4), np.float32) for m in ("nc", "dac", "ep", "ttc", "c")}}
    body = planner_lab.body_rows(cache, 2)
    assert body["candidates"].shape == (2, 2, 8, 3) and np.array_equal(body["candidates"], cache["candidates"][:, :2])
    np.testing.assert_allclose(body["imitation"], [[0.25, 0.75], [0.5, 0.5]], rtol=1e-6)
    assert body["targets"]["nc"].shape == (2, 2) and body["context"] is cache["context"]
    t = {m: np.ones((1, 3)) for m in ("nc", "dac", "ttc", "c")}
    t["ep"] = np.array([[1.0, 0.4, 1.0]])
    t["nc"] = np.array([[1.0, 1.0, 0.5]])
    pdms = np.array([1.0, (5 * 0.4 + 7) / 12, 0.5])
    want = np.exp(pdms / 0.1) / np.exp(pdms / 0.1).sum()
    np.testing.assert_allclose(planner_lab.pdms_imitation(t, 0.1)[0], want, rtol=1e-6)
    assert planner_lab.pdms_imitation(t, 0.1).sum() == pytest.approx(1.0)


def test_vocabulary_weights():
    """`lab.vocab_skip=ep`: EP's BCE weighs the body's first k candidates 1 and the vocabulary 0."""
    import numpy as np
    import pytest

    w = planner_lab.vocabulary_weights({"ep": np.zeros((2, 5)), "nc": np.zeros((2, 5))}, ["ep"], 3)
    assert set(w) == {"ep"} and np.array_equal(w["ep"], np.array([[1, 1, 1, 0, 0]] * 2, np.float32))
    with pytest.raises(ValueError, match="no cached target 'ttc'"):
        planner_lab.vocabulary_weights({"ep": np.zeros((1, 2))}, ["ttc"], 1)


def test_log_folds_keep_a_log_in_one_fold():
    """`lab.cross_fit=F`: the val scenes' logs (sorted names) go to folds round-robin; every scene of a
    log lands in its log's fold; a pickle without log names, a count mismatch or too many folds is refused."""
    import numpy as np
    import pytest

    logs = ["b", "b", "a", "c", "c", "c", "a"]
    data = {"val": {"logs": logs}}
    f = planner_lab.log_folds(data, 7, 2)
    np.testing.assert_array_equal(f, [1, 1, 0, 0, 0, 0, 0])  # a -> 0, b -> 1, c -> 0
    np.testing.assert_array_equal(planner_lab.log_folds(data, 7, 3), [1, 1, 0, 2, 2, 2, 0])
    with pytest.raises(ValueError, match="rebuild"):
        planner_lab.log_folds({"val": {"tokens": ["x"]}}, 1, 2)
    with pytest.raises(ValueError, match="holds 6"):
        planner_lab.log_folds(data, 6, 2)
    with pytest.raises(ValueError, match="2 to 3 folds"):
        planner_lab.log_folds(data, 7, 4)


def test_validation_rows_take_the_expert_or_the_pdms_imitation_target():
    """The cross-fit's training rows: the validation cache's candidates and sub-scores with the imitation
    target of the config (expert: softmax of minus the squared distance to the logged trajectory)."""
    import dataclasses

    import numpy as np

    config = resad_tiny.get_config()
    t = np.arange(1, 9, dtype=np.float32)
    gt = np.stack([t, np.zeros(8), np.zeros(8)], -1)[None]  # [1, 8, 3]
    cand = np.stack([gt[0], gt[0] + np.array([0.0, 1.0, 0.0]), gt[0] + np.array([0.0, 2.0, 0.0])])[None]
    targets = {m: np.ones((1, 3), np.float32) for m in ("nc", "dac", "ep", "ttc", "c")}
    targets["nc"] = np.array([[0.0, 1.0, 1.0]], np.float32)
    val = {"context": {"x": np.zeros((1, 2))}, "candidates": cand.astype(np.float32), "targets": targets}
    data = {"val": {"arrays": {"trajectory": gt}}}
    rows = planner_lab.validation_rows(val, data, config)
    d2 = np.array([0.0, 8.0, 32.0])  # 8 poses at 0, 1 and 2 m
    np.testing.assert_allclose(rows["imitation"][0], np.exp(-d2) / np.exp(-d2).sum(), rtol=1e-5)
    assert rows["candidates"].shape == (1, 3, 8, 3) and rows["context"] is val["context"]
    pdms_cfg = dataclasses.replace(config, ranker=dataclasses.replace(config.ranker, imitation_target="pdms"))
    rows = planner_lab.validation_rows(val, data, pdms_cfg)
    np.testing.assert_allclose(rows["imitation"], planner_lab.pdms_imitation(targets, config.ranker.imitation_temperature))
    assert rows["imitation"][0, 0] < rows["imitation"][0, 1]  # the colliding candidate gets the least mass


def test_logged_agents_replace_the_detections():
    """`lab.gt_agents=1`: the context's agent_states become the pickle's logged agent targets and the
    logits +-8 by label; the rest of the context is kept; a shape mismatch is refused."""
    import numpy as np
    import pytest

    states = np.arange(2 * 3 * 5, dtype=np.float32).reshape(2, 3, 5)
    labels = np.array([[True, False, True], [False, False, True]])
    ctx = {"agent_states": np.zeros((2, 3, 5), np.float32), "agent_logits": np.zeros((2, 3), np.float32),
           "scene_tokens": np.ones((2, 4, 8), np.float32)}
    data = {"val": {"arrays": {"agent_states": states, "agent_labels": labels}}}
    out = planner_lab.logged_agents(ctx, data)
    np.testing.assert_array_equal(out["agent_states"], states)
    np.testing.assert_array_equal(out["agent_logits"], np.where(labels, 8.0, -8.0))
    assert out["scene_tokens"] is ctx["scene_tokens"] and ctx["agent_logits"].sum() == 0  # input untouched
    with pytest.raises(ValueError, match="against the context"):
        planner_lab.logged_agents(dict(ctx, agent_states=np.zeros((2, 4, 5))), data)


def test_scene_agents_per_waypoint():
    """`lab.gt_agents=now|cv|future`: the ScoringScenes' objects per waypoint (0.5 s = 5 log steps):
    "future" the logged boxes at steps 5, 10, ..., "now" the t = 0 boxes repeated, "cv" the t = 0 boxes
    moved by the t = 0 velocity times the waypoint's time; logits +-8 by validity at that time."""
    import types

    import numpy as np
    import pytest

    s, t, a = 2, 51, 3
    rng = np.random.default_rng(0)
    boxes = rng.normal(size=(s, t, a, 5)).astype(np.float32)
    valid = rng.random((s, t, a)) > 0.3
    vel = rng.normal(size=(s, t, a, 2)).astype(np.float32)
    data = {"val": {"scoring": types.SimpleNamespace(agent_boxes=boxes, agent_valid=valid, agent_velocity=vel)}}
    ctx = {"agent_states": np.zeros((s, 30, 5), np.float32), "agent_logits": np.zeros((s, 30), np.float32)}
    fut = planner_lab.scene_agents(ctx, data, "future", 8, 0.5)
    assert fut["agent_states"].shape == (s, 8, a, 5) and fut["agent_logits"].shape == (s, 8, a)
    np.testing.assert_array_equal(fut["agent_states"][:, 2], boxes[:, 15])
    np.testing.assert_array_equal(fut["agent_logits"][:, 7], np.where(valid[:, 40], 8.0, -8.0))
    now = planner_lab.scene_agents(ctx, data, "now", 8, 0.5)
    np.testing.assert_array_equal(now["agent_states"][:, 5], boxes[:, 0])
    np.testing.assert_array_equal(now["agent_logits"][:, 3], np.where(valid[:, 0], 8.0, -8.0))
    cv = planner_lab.scene_agents(ctx, data, "cv", 8, 0.5)
    np.testing.assert_allclose(cv["agent_states"][1, 3, 2, :2], boxes[1, 0, 2, :2] + 2.0 * vel[1, 0, 2], rtol=1e-6)
    np.testing.assert_array_equal(cv["agent_states"][..., 2:], now["agent_states"][..., 2:])
    assert boxes[1, 0, 2, 0] == data["val"]["scoring"].agent_boxes[1, 0, 2, 0]  # input untouched
    with pytest.raises(ValueError, match="expected one of"):
        planner_lab.scene_agents(ctx, data, "past", 8, 0.5)
    with pytest.raises(ValueError, match="log steps"):
        planner_lab.scene_agents(ctx, data, "future", 12, 0.5)


def test_conditional_weights_keep_the_candidates_that_pass_nc_and_dac():
    """`lab.conditional=ep+ttc`: weight 1 where NC * DAC > 0 (NC 0.5 counts as passing), 0 elsewhere, for
    each named metric; merged with the vocabulary weights by product; a missing target is refused."""
    import numpy as np
    import pytest

    t = {"nc": np.array([[1.0, 0.0, 0.5, 1.0]]), "dac": np.array([[1.0, 1.0, 1.0, 0.0]]),
         "ep": np.ones((1, 4)), "ttc": np.ones((1, 4))}
    w = planner_lab.conditional_weights(t, ["ep", "ttc"])
    assert sorted(w) == ["ep", "ttc"]
    np.testing.assert_array_equal(w["ep"], [[1.0, 0.0, 1.0, 0.0]])
    merged = planner_lab._merge_weights(planner_lab.vocabulary_weights(t, ["ep"], 2), w)
    np.testing.assert_array_equal(merged["ep"], [[1.0, 0.0, 0.0, 0.0]])
    np.testing.assert_array_equal(merged["ttc"], w["ttc"])
    with pytest.raises(ValueError, match="no cached target 'c'"):
        planner_lab.conditional_weights(t, ["c"])
