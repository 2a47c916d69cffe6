"""The persistent scoring-scene cache (resad_jax/data/scoring.py) and the data hot loop: cached and
fresh ScoringScenes score identically; a changed scoring config / touched log / truncated entry is
rebuilt (with a warning naming the file); parallel builds equal in-process ones; a log is read once
per process; the diffusion stage reads no scoring scene, the ranker stage reads them."""

import dataclasses
import json
import os
import sys
import warnings
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

from configs import resad_tiny
from resad_jax import experiment
from resad_jax.pdm import score as pdm_score
from resad_jax.data import navsim, toy
from resad_jax.data import scoring as S
from resad_jax.data.navsim import SceneFilter, SceneLoader

sys.path.insert(0, str(Path(__file__).parent))
from train_helpers import FakeModel, tiny_config, fake_references  # noqa: E402

LOGS = [("2021.06.03.14.10.45_veh-35_00001_00100", 15, {"seed": 0}),
        ("2021.06.04.10.00.00_veh-36_00200_00300", 15, {"seed": 1})]  # 2 + 2 scenes (frame_interval 1)


@pytest.fixture()
def root(tmp_path):
    toy.write_toy_dataset(tmp_path / "ds", split="train", logs=LOGS, full_size_log=None)
    return tmp_path / "ds"


def _cfg(root, cache, **scoring):
    c = resad_tiny.get_config()
    return dataclasses.replace(c, data=dataclasses.replace(c.data, data_root=str(root), cache_dir=str(cache),
                                                           frame_interval=1),
                               scoring=dataclasses.replace(c.scoring, **scoring))


def _loader(root):
    return SceneLoader(root, "train", SceneFilter(frame_interval=1))


def _assert_same(a, b):
    for f in dataclasses.fields(a):
        if f.name == "pdm_closed":  # the cached reference (tests/test_reference_cache.py)
            continue
        x, y = np.asarray(getattr(a, f.name)), np.asarray(getattr(b, f.name))
        assert x.dtype == y.dtype and x.shape == y.shape, f.name
        np.testing.assert_array_equal(x, y, err_msg=f.name)


def test_cached_equals_fresh(root, tmp_path):
    """Bitwise the same arrays, dtypes and shapes: the jnp scorer then scores them identically (the
    slow test below runs it)."""
    cfg = _cfg(root, tmp_path / "cache")
    loader = _loader(root)
    tok = loader.tokens[0]
    rep = S.build_scoring_cache(cfg, loader=loader, workers=0, progress=False)
    assert rep.built == len(loader.tokens) == 4 and rep.reused == 0
    cached, status = S.ScoringCache(tmp_path / "cache", cfg).load(tok, loader._index[tok][0])
    assert status == "valid"
    fresh = S.build_scoring_scene(loader.load(tok), cfg, version=cfg.scoring.version)
    _assert_same(cached, S.to_numpy(fresh))
    # The entry records the scene's padded sizes.
    assert S.ScoringCache(tmp_path / "cache", cfg).sizes(tok) == S.scene_sizes(cached)
    # A second build reuses everything.
    assert S.build_scoring_cache(cfg, loader=loader, workers=0, progress=False).reused == 4


@pytest.mark.slow  # ~3 min on 2 cores: one XLA compile of the full v1 scorer
def test_cached_and_fresh_score_identically(root, tmp_path):
    from resad_jax.pdm.score import score_trajectories_jit

    cfg = _cfg(root, tmp_path / "cache")
    loader = _loader(root)
    tok = loader.tokens[0]
    cached = S.ScoringStore(cfg).get(loader, tok)  # built and written, then re-read from disk below
    cached, _ = S.ScoringCache(tmp_path / "cache", cfg).load(tok)
    fresh = S.build_scoring_scene(loader.load(tok), cfg, version=cfg.scoring.version)
    t = np.arange(1, 9, dtype=np.float32) * 0.5
    cands = np.stack([np.stack([v * t, 0.3 * i * t, np.zeros_like(t)], -1) for i, v in enumerate((2.0, 6.0))])
    a = score_trajectories_jit(cached, cands, version="v1")
    b = score_trajectories_jit(fresh, cands, version="v1")
    for k in a:
        np.testing.assert_array_equal(np.asarray(a[k]), np.asarray(b[k]), err_msg=k)


def test_changed_config_or_touched_log_rebuilds(root, tmp_path):
    cfg = _cfg(root, tmp_path / "cache")
    loader = _loader(root)
    S.build_scoring_cache(cfg, loader=loader, workers=0, progress=False)
    # Another padding cap: another key (folder), everything is built again, the first folder is untouched.
    cfg2 = _cfg(root, tmp_path / "cache", max_agents=32)
    assert S.ScoringCache(tmp_path / "cache", cfg2).key != S.ScoringCache(tmp_path / "cache", cfg).key
    rep = S.build_scoring_cache(cfg2, loader=loader, workers=0, progress=False)
    assert rep.built == 4 and rep.reused == 0
    assert np.shape(S.ScoringStore(cfg2, references=False).get(loader, loader.tokens[0]).agent_boxes)[-2] == 32
    # A touched log: its scenes are stale (warning names the entry), the other log's are reused.
    log = loader._index[loader.tokens[0]][0]
    st = os.stat(log)
    os.utime(log, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    stale = [t for t in loader.tokens if loader._index[t][0] == log]
    with pytest.warns(S.ScoringCacheWarning, match=str(S.ScoringCache(tmp_path / "cache", cfg).path(stale[0]))):
        rep = S.build_scoring_cache(cfg, loader=loader, workers=0, progress=False)
    assert rep.rebuilt == len(stale) == 2 and rep.reused == 2 and rep.built == 0
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert S.build_scoring_cache(cfg, loader=loader, workers=0, progress=False).reused == 4


def test_truncated_entry_is_rebuilt_with_a_warning(root, tmp_path):
    cfg = _cfg(root, tmp_path / "cache")
    loader = _loader(root)
    S.build_scoring_cache(cfg, loader=loader, workers=0, progress=False)
    cache = S.ScoringCache(tmp_path / "cache", cfg)
    tok = loader.tokens[1]
    good = S.ScoringStore(cfg, references=False).get(loader, tok)
    p = cache.path(tok)
    p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])
    assert cache.check(tok)[0] == "corrupt"
    store = S.ScoringStore(cfg, references=False)
    with pytest.warns(S.ScoringCacheWarning, match=f"{p}.*corrupt"):
        again = store.get(loader, tok)
    _assert_same(again, good)
    assert cache.check(tok)[0] == "valid"  # rewritten
    # No temporary files are left behind by the atomic writes.
    assert not [f for f in cache.dir.iterdir() if f.suffix == ".tmp"]


def test_parallel_build_equals_in_process_and_reads_each_log_once(root, tmp_path):
    cfg = _cfg(root, tmp_path / "par")
    loader = _loader(root)
    rep = S.build_scoring_cache(cfg, loader=loader, workers=2, progress=False)
    assert rep.built == 4 and rep.workers == 2
    navsim._LOG_CACHE.clear()
    navsim.LOG_READS.clear()
    cfg_seq = _cfg(root, tmp_path / "seq")
    S.build_scoring_cache(cfg_seq, loader=loader, workers=0, progress=False)
    assert sorted(navsim.LOG_READS.values()) == [1, 1]  # two logs, each read once for its 2 scenes
    par, seq = S.ScoringStore(cfg, references=False), S.ScoringStore(cfg_seq, references=False)
    for tok in loader.tokens:
        _assert_same(par.get(loader, tok), seq.get(loader, tok))


def _fake_scores(scoring, cands, version):
    ep = jnp.clip(cands[..., -1, 0] / 30.0, 0.0, 1.0) + 0.0 * jnp.sum(scoring.ego_state)
    out = {m: jnp.ones_like(ep) for m in ("nc", "dac", "ddc", "ep", "ttc", "c")}
    out["ep"] = out["pdms"] = ep
    return out


def test_diffusion_stage_reads_no_scoring_scene(root, tmp_path, monkeypatch):
    """2 diffusion steps then 1 ranker step (batch 2) with the real data source: only the ranker
    step's 2 rows are read (before the fix every batch carried its scoring scenes: 6 reads)."""
    ranker_steps = 1
    from resad_jax.data import source as _src
    from resad_jax.data.source import NavsimSource

    monkeypatch.setattr(pdm_score, "score_candidates", _fake_scores)
    fake_references(monkeypatch)  # no PDM-Closed compile for the cached references either
    base = tiny_config(max_steps=2, checkpoint_every_steps=10, eval_every_steps=0, ranker_steps=ranker_steps)
    config = dataclasses.replace(
        base, data=dataclasses.replace(base.data, data_root=str(root), batch_size=2, train_split="train",
                                       frame_interval=1, cache_dir=str(tmp_path / "cache")),
        ranker=dataclasses.replace(base.ranker, enabled=True))
    data = NavsimSource(config, scoring_workers=0, progress=False)
    reads, at_switch = [], []
    get = data.scoring.get
    monkeypatch.setattr(data.scoring, "get", lambda loader, tok: reads.append(tok) or get(loader, tok))
    set_stage = _src._TrainIterator.set_stage

    def spy(self, stage):
        at_switch.append((stage, len(reads)))
        set_stage(self, stage)

    monkeypatch.setattr(_src._TrainIterator, "set_stage", spy)
    res = experiment.train_and_evaluate(config, tmp_path / "run", model=FakeModel(config), data=data, progress=False)
    assert res["step"] == 2 + ranker_steps
    assert at_switch == [("diffusion", 0), ("ranker", 0)]  # nothing read while the diffusion stage ran
    assert len(reads) >= 2  # the ranker step read its batch's scenes (+ maybe the look-ahead's)
    entries = [p for p in (tmp_path / "cache" / "scoring").glob("*/*.npz") if ".pdm_closed_" not in p.name]
    assert len(entries) == 4  # the first ranker batch builds the whole split's entries once
    # Compile time per program is logged on the stage's first metrics record.
    recs = [json.loads(x) for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in recs] == [2, 3]
    assert recs[0]["compile_s/train_step/diffusion"] > 0 and recs[1]["compile_s/train_step/ranker"] > 0


def test_compile_cache_folder_and_timer(monkeypatch, tmp_path):
    import jax

    from resad_jax import compile_cache

    monkeypatch.setenv("RESAD_COMPILE_CACHE", str(tmp_path / "cc"))
    assert compile_cache.cache_dir() == tmp_path / "cc"
    monkeypatch.setenv("RESAD_COMPILE_CACHE", "off")
    assert compile_cache.cache_dir() is None and compile_cache.enable() is None
    monkeypatch.delenv("RESAD_COMPILE_CACHE")
    monkeypatch.setenv("RESAD_CACHE_DIR", str(tmp_path / "root"))
    folder = jax.config.jax_compilation_cache_dir  # the test session sets one (conftest)
    if folder:  # a folder the user set through JAX wins
        assert compile_cache.cache_dir() == Path(folder)
    try:  # without one: the default under the cache root
        jax.config.update("jax_compilation_cache_dir", None)
        assert compile_cache.cache_dir() == tmp_path / "root" / "jax_compile"
    finally:
        jax.config.update("jax_compilation_cache_dir", folder)
    timer = compile_cache.CompileTimer()
    f = jax.jit(lambda x: jnp.sin(x) * 3.0 + 1.0)
    with timer.measure() as first:
        f(jnp.ones(7)).block_until_ready()
    with timer.measure() as second:
        f(jnp.ones(7)).block_until_ready()
    assert first.seconds > 0 and second.seconds == 0


def test_the_same_log_through_a_symlinked_root_reuses_the_cache(root, tmp_path):
    """A cache built from one path of the dataset is valid for the same files reached through a
    symlink (two checkouts sharing a cache); another log's entry is still stale."""
    cfg = _cfg(root, tmp_path / "cache")
    S.build_scoring_cache(cfg, loader=_loader(root), workers=0, progress=False)
    link = tmp_path / "link"
    link.symlink_to(root, target_is_directory=True)
    linked = _loader(link)
    cache = S.ScoringCache(tmp_path / "cache", cfg)
    assert all(cache.check(t, linked._index[t][0])[0] == "valid" for t in linked.tokens)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no rebuild warning
        assert S.build_scoring_cache(_cfg(link, tmp_path / "cache"), loader=linked, workers=0,
                                     progress=False).reused == 4
    other = {linked._index[t][0] for t in linked.tokens}
    tok = linked.tokens[0]
    wrong = next(p for p in other if p != linked._index[tok][0])
    assert cache.check(tok, wrong) == ("stale", f"built from another log than {wrong}")



def test_a_relative_data_root_is_valid_from_another_working_directory(root, tmp_path, monkeypatch):
    """Entries record real paths: a cache filled through a relative data root (`--data-root
    data/...` from one directory) is valid when the same files are read through an absolute path
    from elsewhere; before, every entry was rebuilt as "built from another log" (the scoring cache)
    or silently (the feature cache)."""
    from resad_jax.data import pipeline as P

    monkeypatch.chdir(root.parent)
    rel = Path(root.name)
    cfg = _cfg(rel, tmp_path / "cache")
    S.build_scoring_cache(cfg, loader=_loader(rel), workers=0, progress=False)
    P.build_cache(cfg, "train", loader=_loader(rel), cache_dir=tmp_path / "feat", verbose=False)
    monkeypatch.chdir(tmp_path)  # elsewhere, the dataset by its absolute path
    absolute = _loader(root)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no rebuild warning
        rep = S.build_scoring_cache(_cfg(root, tmp_path / "cache"), loader=absolute, workers=0, progress=False)
    assert rep.reused == 4 and rep.built == rep.rebuilt == 0
    frep = P.build_cache(_cfg(root, tmp_path / "cache"), "train", loader=absolute, cache_dir=tmp_path / "feat",
                         verbose=False)
    assert frep.reused == 4 and frep.built == frep.rebuilt == 0
