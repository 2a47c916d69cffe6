"""PDM-Closed's reference, cached with the scoring scenes (resad_jax/data/scoring.py, #16).

PDM-Closed does not depend on the model, so the scoring store computes its poses once per scene and
metric version and stores them beside the scene entry; the scorer then reads them from the scene
(`ScoringScene.pdm_closed`) instead of simulating PDM-Closed inside every scoring program. Checked
here: the cache logic with a stand-in program (which scene gets which poses, reuse, stale and
corrupt entries, mixed stacks), that the scorer's program with a cached reference is the program
with the same poses passed explicitly and contains no PDM-Closed, and (slow) that the real reference
program gives PDM-Closed's poses. The batched PDM-Closed program itself is checked against the
official NAVSIM outputs in tests/test_pdm_closed.py."""

import dataclasses
import os
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from configs import resad_tiny
from resad_jax.data import scoring as S
from resad_jax.data import toy
from resad_jax.data.navsim import SceneFilter, SceneLoader
from resad_jax.pdm import pdm_closed
from resad_jax.pdm import score as score_lib
from resad_jax.pdm.batch import stack_scenes, with_pdm_closed

sys.path.insert(0, str(Path(__file__).parent))
from train_helpers import fake_references  # noqa: E402

LOGS = [("2021.06.03.14.10.45_veh-35_00001_00100", 15, {"seed": 0}),
        ("2021.06.04.10.00.00_veh-36_00200_00300", 15, {"seed": 1})]  # 2 + 2 scenes


@pytest.fixture()
def root(tmp_path):
    toy.write_toy_dataset(tmp_path / "ds", split="train", logs=LOGS, full_size_log=None)
    return tmp_path / "ds"


def _cfg(root, cache, eval_version="v1"):
    c = resad_tiny.get_config()
    return dataclasses.replace(c, data=dataclasses.replace(c.data, data_root=str(root), cache_dir=str(cache),
                                                           frame_interval=1),
                               evaluation=dataclasses.replace(c.evaluation, version=eval_version))


def _loader(root):
    return SceneLoader(root, "train", SceneFilter(frame_interval=1))


def _expected(scene, version):
    """What the stand-in program (train_helpers.fake_reference_program) gives a scene."""
    return np.broadcast_to(np.asarray(scene.origin, np.float32) + (1.0 if version == "v2" else 0.0), (41, 3))


def test_store_caches_references_per_scene_and_version(root, tmp_path, monkeypatch):
    fake_references(monkeypatch)
    cfg = _cfg(root, tmp_path / "cache", eval_version="v2")
    assert S.reference_versions(cfg) == ("v1", "v2")
    loader = _loader(root)
    store = S.ScoringStore(cfg, workers=0, progress=False)
    store.ensure(loader)
    for tok in loader.tokens:
        for v in ("v1", "v2"):
            assert store.cache.reference_path(tok, v).is_file()
        sc = store.get(loader, tok)
        assert set(sc.pdm_closed) == {"v1", "v2"}
        for v in ("v1", "v2"):  # each scene its own poses: chunking and padding keep the order
            np.testing.assert_array_equal(sc.pdm_closed[v], _expected(sc, v))
    # A batch with a padding row (None repeats a real scene) stacks the references in row order.
    toks = [loader.tokens[2], None, loader.tokens[0]]
    batch = store.stack(loader, toks)
    assert batch.pdm_closed["v1"].shape == (3, 41, 3)
    for i, t in enumerate([loader.tokens[2], loader.tokens[2], loader.tokens[0]]):
        np.testing.assert_array_equal(batch.pdm_closed["v2"][i], _expected(store.get(loader, t), "v2"))
    # A second run reuses every reference.
    rep = S.build_references(S.ScoringCache(tmp_path / "cache", cfg), loader.tokens, ("v1", "v2"), progress=False)
    assert (rep.reused, rep.built, rep.rebuilt) == (8, 0, 0)
    # Without references the store hands out plain scenes.
    plain = S.ScoringStore(cfg, workers=0, progress=False, references=False).get(loader, loader.tokens[0])
    assert plain.pdm_closed is None


def test_stale_or_corrupt_references_are_recomputed_with_a_warning(root, tmp_path, monkeypatch):
    fake_references(monkeypatch)
    cfg = _cfg(root, tmp_path / "cache")
    loader = _loader(root)
    store = S.ScoringStore(cfg, workers=0, progress=False)
    store.ensure(loader)
    cache, tok = store.cache, loader.tokens[1]
    p = cache.reference_path(tok, "v1")
    # Truncated file.
    p.write_bytes(p.read_bytes()[:40])
    with pytest.warns(S.ScoringCacheWarning, match=f"{p}.*unreadable"):
        assert cache.load_reference(tok, "v1") is None
    with pytest.warns(S.ScoringCacheWarning):
        rep = S.build_references(cache, [tok], ("v1",), progress=False)
    assert rep.rebuilt == 1 and cache.load_reference(tok, "v1") is not None
    # The scene entry was rewritten (rebuilt from a changed log): its old reference is stale.
    sc, _ = cache.load(tok)
    cache.save(tok, [], sc)
    os.utime(cache.path(tok), ns=(1, 1))  # a different mtime even on coarse file systems
    with pytest.warns(S.ScoringCacheWarning, match="stale"):
        assert cache.load_reference(tok, "v1") is None
    # Another PDM code: every reference is stale.
    monkeypatch.setattr(S, "_PDM_CODE_HASH", ["another-code"])
    with pytest.warns(S.ScoringCacheWarning, match="stale"):
        assert cache.load_reference(loader.tokens[0], "v1") is None
    # The store recomputes a missing / stale reference on its own when a scene is asked for alone.
    with pytest.warns(S.ScoringCacheWarning):
        again = S.ScoringStore(cfg, workers=0, progress=False).get(loader, tok)
    np.testing.assert_array_equal(again.pdm_closed["v1"], _expected(again, "v1"))
    # Non-finite poses are refused, not cached.
    with pytest.raises(S.ScoringSceneError, match="non-finite"):
        cache.save_reference(tok, "v1", np.full((41, 3), np.nan))


def test_mixed_stack_drops_the_references(root, tmp_path, monkeypatch):
    fake_references(monkeypatch)
    cfg = _cfg(root, tmp_path / "cache")
    loader = _loader(root)
    store = S.ScoringStore(cfg, workers=0, progress=False)
    a, b = store.get(loader, loader.tokens[0]), store.get(loader, loader.tokens[1])
    assert stack_scenes([a, b]).pdm_closed["v1"].shape == (2, 41, 3)
    assert stack_scenes([a, with_pdm_closed(b, None)]).pdm_closed is None  # the scorer computes both


@pytest.mark.parametrize("version", ["v1", "v2"])
def test_scorer_reads_the_cached_reference_and_runs_no_pdm_closed(root, tmp_path, monkeypatch, version):
    """The scoring program of a scene carrying poses P is the program given P explicitly (same jaxpr),
    and it never traces PDM-Closed; a scene without them still gets PDM-Closed computed inline."""
    cfg = _cfg(root, tmp_path / "cache")
    loader = _loader(root)
    sc = S.ScoringStore(cfg, workers=0, progress=False, references=False).get(loader, loader.tokens[0])
    poses = np.cumsum(np.full((41, 3), 0.1, np.float32), 0)
    trajs = jnp.asarray(np.stack([poses[5::5], poses[5::5] * 0.5]))
    explicit = jax.make_jaxpr(lambda s, t: score_lib.score_trajectories(s, t, version=version,
                                                                        pdm_closed_states=poses))(sc, trajs)
    calls = []
    real = pdm_closed.pdm_closed_poses
    monkeypatch.setattr(pdm_closed, "pdm_closed_poses", lambda *a, **k: calls.append(1) or real(*a, **k))
    cached = jax.make_jaxpr(lambda s, t: score_lib.score_trajectories(s, t, version=version))(
        with_pdm_closed(sc, {version: poses}), trajs)
    assert not calls
    assert len(cached.jaxpr.eqns) == len(explicit.jaxpr.eqns)
    assert [e.primitive.name for e in cached.jaxpr.eqns] == [e.primitive.name for e in explicit.jaxpr.eqns]
    # The other version's entry is not used for this version: PDM-Closed is traced.
    other = "v2" if version == "v1" else "v1"
    jax.eval_shape(lambda s, t: score_lib.score_trajectories(s, t, version=version),
                   with_pdm_closed(sc, {other: poses}), trajs)
    assert calls


@pytest.mark.slow  # one compile of batched PDM-Closed (~2 min on 2 cores)
def test_real_reference_program_gives_pdm_closed_poses(root, tmp_path):
    cfg = _cfg(root, tmp_path / "cache")
    loader = _loader(root)
    store = S.ScoringStore(cfg, workers=0, progress=False)
    store.ensure(loader)
    sc = store.get(loader, loader.tokens[0])
    single = jax.jit(lambda s: pdm_closed.pdm_closed_poses(s, "v1"))(with_pdm_closed(sc, None))
    np.testing.assert_allclose(sc.pdm_closed["v1"], np.asarray(single), atol=1e-4)
