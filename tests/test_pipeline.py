"""grain pipeline: determinism, sharding, resume, eval padding, feature cache, bad scenes."""

import gc
import os
import sys
from pathlib import Path

import numpy as np
import pytest

from configs import resad_tiny
from resad_jax.data import features as F
from resad_jax.data import pipeline as P
from resad_jax.data import toy

LOGS = [("2021.06.03.14.10.45_veh-35_00001_00100", 18, {"seed": 0}),
        ("2021.06.04.10.00.00_veh-36_00200_00300", 18, {"seed": 1})]  # 5 + 5 scenes (frame_interval 1)


def _write(root):
    toy.write_toy_dataset(root, logs=LOGS, full_size_log=None)
    return root


def _loader(root):
    from resad_jax.data.navsim import SceneFilter, SceneLoader

    return SceneLoader(root, "test", SceneFilter(frame_interval=1))


@pytest.fixture(scope="module")
def cfg():
    return resad_tiny.get_config()


@pytest.fixture(scope="module")
def loader(tmp_path_factory):
    return _loader(_write(tmp_path_factory.mktemp("toy")))


def _pipe(cfg, loader, **kw):
    kw.setdefault("train", True)
    kw.setdefault("num_workers", 0)
    kw.setdefault("process_index", 0)
    kw.setdefault("process_count", 1)
    return P.make_pipeline(cfg, "test", loader=loader, **kw)


def _indices(pipe, n):
    it = iter(pipe)
    return [next(it)["index"].tolist() for _ in range(n)]


def test_dataset_has_ten_scenes(loader):
    assert len(loader.tokens) == 10


def test_batch_layout_and_values(cfg, loader):
    b = next(iter(_pipe(cfg, loader, batch_size=2)))
    d = cfg.data
    assert b["camera"].shape == (2, d.camera_height, d.camera_width, 3) and b["camera"].dtype == np.float32
    assert b["lidar_bev"].shape == (2, d.lidar_resolution, d.lidar_resolution, 1)
    assert b["ego_status"].shape == (2, 8) and b["trajectory"].shape == (2, 8, 3)
    assert b["agent_states"].shape == (2, d.num_agents, 5) and b["agent_labels"].dtype == bool
    assert b["bev_semantic"].shape == (2, d.bev_height, d.bev_width) and b["bev_semantic"].dtype == np.int32
    assert b["mask"].tolist() == [True, True]
    ref = F.build_sample(loader.load(loader.tokens[int(b["index"][0])]), d)
    for k, v in ref.items():
        np.testing.assert_array_equal(b[k][0], v, err_msg=k)


def test_same_seed_same_order_and_epochs(cfg, loader):
    a = _indices(_pipe(cfg, loader, batch_size=2, seed=3), 10)
    b = _indices(_pipe(cfg, loader, batch_size=2, seed=3), 10)
    c = _indices(_pipe(cfg, loader, batch_size=2, seed=4), 10)
    assert a == b and a != c
    flat = sum(a, [])
    assert sorted(flat[:10]) == list(range(10)) and sorted(flat[10:]) == list(range(10))  # epochs
    assert flat[:10] != flat[10:]  # reshuffled per epoch


def test_two_shards_partition(cfg, loader):
    h0 = sum(_indices(_pipe(cfg, loader, batch_size=2, seed=1, process_index=0, process_count=2), 5), [])
    h1 = sum(_indices(_pipe(cfg, loader, batch_size=2, seed=1, process_index=1, process_count=2), 5), [])
    assert not set(h0) & set(h1) and sorted(h0 + h1) == list(range(10))
    # and the global order interleaves: host h holds global positions h, h + 2, ...
    glob = sum(_indices(_pipe(cfg, loader, batch_size=1, seed=1), 10), [])
    assert h0 == glob[0::2] and h1 == glob[1::2]


def test_eval_padding_and_mask(cfg, loader):
    seen = []
    for h in range(2):
        pipe = _pipe(cfg, loader, train=False, batch_size=4, process_index=h, process_count=2)
        batches = list(pipe)
        assert len(pipe) == 3 and len(batches) == 3  # ceil(10 / 2) = 5 -> 3 batches of 2
        idx = np.concatenate([b["index"] for b in batches])
        mask = np.concatenate([b["mask"] for b in batches])
        assert mask.tolist() == [True] * 5 + [False] and idx[-1] == -1
        assert (batches[-1]["camera"][1] == 0).all() and not batches[-1]["agent_labels"][1].any()
        seen += idx[mask].tolist()
    assert sorted(seen) == list(range(10))
    eval_ = list(_pipe(cfg, loader, train=False, batch_size=3))
    assert [b["index"].tolist() for b in eval_] == [[0, 1, 2], [3, 4, 5], [6, 7, 8], [9, -1, -1]]


def test_resume_yields_next_sample(cfg, loader):
    it = iter(_pipe(cfg, loader, batch_size=2, seed=5))
    for _ in range(3):
        next(it)
    state = it.get_state()
    expected = next(it)
    it2 = iter(_pipe(cfg, loader, batch_size=2, seed=5))
    it2.set_state(state)
    got = next(it2)
    assert got["index"].tolist() == expected["index"].tolist()
    np.testing.assert_array_equal(got["camera"], expected["camera"])


def test_multiprocess_workers_same_batches_and_resume(cfg, loader):
    ref = _indices(_pipe(cfg, loader, batch_size=2, seed=2), 4)
    it = iter(_pipe(cfg, loader, batch_size=2, seed=2, num_workers=2))
    got = [next(it)["index"].tolist() for _ in range(3)]
    state = it.get_state()
    it.close()
    it2 = iter(_pipe(cfg, loader, batch_size=2, seed=2, num_workers=2))
    it2.set_state(state)
    got.append(next(it2)["index"].tolist())
    it2.close()
    gc.collect()
    assert got == ref


def test_zero_scenes_is_an_error(cfg, loader):
    with pytest.raises(P.EmptyDatasetError, match="zero scenes"):
        _pipe(cfg, loader, tokens=[], batch_size=2)
    with pytest.raises(P.EmptyDatasetError, match="zero scenes"):
        P.build_cache(cfg, "test", loader=loader, tokens=[], cache_dir="/tmp/unused", verbose=False)


def test_cache_incremental_reuse_and_invalidation(cfg, loader, tmp_path, capsys):
    rep = P.build_cache(cfg, "test", loader=loader, tokens=loader.tokens[:4], cache_dir=tmp_path)
    assert (rep.built, rep.reused, rep.rebuilt) == (4, 0, 0)
    assert "4 built" in capsys.readouterr().out
    rep = P.build_cache(cfg, "test", loader=loader, cache_dir=tmp_path)  # incremental
    assert (rep.total, rep.built, rep.reused, rep.rebuilt) == (10, 6, 4, 0)
    # A changed source file (the current frame's point cloud) invalidates exactly that entry.
    tok = loader.tokens[2]
    pcd = loader.load(tok).current_frame.lidar_path
    st = os.stat(pcd)
    os.utime(pcd, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    rep = P.build_cache(cfg, "test", loader=loader, cache_dir=tmp_path, verbose=False)
    assert (rep.built, rep.reused, rep.rebuilt) == (0, 9, 1)
    # Another feature config gets its own cache directory.
    small = cfg.data.__class__(**{**cfg.data.__dict__, "camera_width": 128})
    assert P.feature_key(small) != P.feature_key(cfg.data)
    # data.agent_classes changes the targets, so the key; at its default (vehicle only, the features
    # before the field existed) it is left out of the key, and caches written before it stay valid.
    ped = cfg.data.__class__(**{**cfg.data.__dict__, "agent_classes": ("vehicle", "pedestrian")})
    assert P.feature_key(ped) != P.feature_key(cfg.data)
    import hashlib, json
    old = {k: getattr(cfg.data, k) for k in P._FEATURE_FIELDS}
    old["version"] = P.FEATURES_VERSION
    assert P.feature_key(cfg.data) == hashlib.sha256(json.dumps(old, sort_keys=True).encode()).hexdigest()[:16]
    # The cached pipeline returns exactly the uncached batches.
    a = next(iter(_pipe(cfg, loader, batch_size=2, seed=7, cache_dir=str(tmp_path))))
    b = next(iter(_pipe(cfg, loader, batch_size=2, seed=7)))
    for k in b:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_feature_cache_under_the_cache_root(cfg, loader, tmp_path, monkeypatch):
    """data.feature_cache without data.cache_dir caches under <cache root>/features: the second pass
    over the scenes reads the .npz entries and opens no log pickle; without it nothing is written."""
    import dataclasses as dc

    from resad_jax.data import navsim

    monkeypatch.setenv("RESAD_CACHE_DIR", str(tmp_path / "root"))
    off = dc.replace(cfg, data=dc.replace(cfg.data, cache_dir="", feature_cache=False))
    on = dc.replace(cfg, data=dc.replace(cfg.data, cache_dir="", feature_cache=True))
    assert P.feature_cache_dir(off.data) is None
    assert P.feature_cache_dir(on.data) == str(tmp_path / "root" / "features")
    assert P.feature_cache_dir(dc.replace(on.data, cache_dir=str(tmp_path / "x"))) == str(tmp_path / "x")
    n = len(loader.tokens)
    plain = [next(iter(_pipe(off, loader, batch_size=n, seed=3, train=False)))]
    assert not (tmp_path / "root").exists()
    navsim._LOG_CACHE.clear()
    first = next(iter(_pipe(on, loader, batch_size=n, seed=3, train=False)))
    entries = list((tmp_path / "root" / "features" / P.feature_key(on.data)).glob("*.npz"))
    assert len(entries) == n
    navsim._LOG_CACHE.clear()
    navsim.LOG_READS.clear()
    again = next(iter(_pipe(on, loader, batch_size=n, seed=3, train=False)))
    assert sum(navsim.LOG_READS.values()) == 0  # every sample from its .npz entry
    for k in plain[0]:
        np.testing.assert_array_equal(first[k], plain[0][k], err_msg=k)
        np.testing.assert_array_equal(again[k], plain[0][k], err_msg=k)


def test_bad_scene_names_token_and_skip(cfg, tmp_path, capfd):
    ld = _loader(_write(tmp_path / "ds"))
    tok = ld.tokens[4]
    jpg = ld.load(tok).current_frame.cameras["CAM_F0"].path
    with open(jpg, "wb") as f:
        f.write(b"not a jpeg at all")
    with pytest.raises(P.SceneDataError, match=f"scene {tok} .*log .*CAM_F0"):
        list(_pipe(cfg, ld, train=False, batch_size=10))
    batches = list(_pipe(cfg, ld, train=False, batch_size=3, skip_bad_scenes=True))
    idx = [i for b in batches for i, m in zip(b["index"].tolist(), b["mask"].tolist()) if m]
    assert sorted(idx) == [i for i in range(10) if i != 4]
    assert f"skipping bad scene {tok}" in capfd.readouterr().err
    rep = P.build_cache(cfg, "test", loader=ld, cache_dir=tmp_path / "c", skip_bad_scenes=True, verbose=False)
    assert (rep.built, rep.failed) == (9, 1) and rep.failures[0][0] == tok
    with pytest.raises(P.SceneDataError, match=tok):
        P.build_cache(cfg, "test", loader=ld, cache_dir=tmp_path / "c2", verbose=False)


def test_finite_epochs_equal_batches_per_host(cfg, loader):
    counts, seen = [], []
    for h in range(3):
        pipe = _pipe(cfg, loader, batch_size=3, seed=0, num_epochs=1, process_index=h, process_count=3)
        batches = list(pipe)
        counts.append((len(pipe), len(batches)))
        seen += [i for b in batches for i in b["index"].tolist()]
    assert counts == [(3, 3)] * 3  # floor(10 / 3) = 3 samples per host, batch 1 per host
    assert len(set(seen)) == 9


def test_process_defaults_from_jax(cfg, loader):
    pipe = P.make_pipeline(cfg, "test", train=False, loader=loader, batch_size=4, num_workers=0)
    assert len(pipe) == 3  # jax.process_index() = 0 of jax.process_count() = 1 on this host
    with pytest.raises(ValueError, match="process_index 2"):
        _pipe(cfg, loader, batch_size=2, process_index=2, process_count=2)
    with pytest.raises(ValueError, match="not divisible"):
        _pipe(cfg, loader, batch_size=3, process_index=0, process_count=2)


def test_cache_cli(loader, tmp_path, capsys, monkeypatch):
    sys.path.insert(0, str(Path(__file__).parent))
    from train_helpers import fake_references

    fake_references(monkeypatch)  # the CLI's PDM-Closed references, without compiling PDM-Closed
    root = loader.data_root
    cfg_file = str(Path(__file__).resolve().parents[1] / "configs" / "resad_tiny.py")
    args = ["--config", cfg_file, "--split", "test", "--cache-dir", str(tmp_path),
            f"data.data_root={root}"]
    assert P.main(args) == 0
    assert P.main(args) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    out = [x for x in lines if x.startswith("feature cache")]
    assert "10 built" in out[0] and "10 reused" in out[1]
    scoring = [x for x in lines if x.startswith("scoring cache")]  # the scoring scenes next to the features
    assert "10 built" in scoring[0] and "10 reused" in scoring[1] and str(tmp_path) in scoring[0]
    refs = [x for x in lines if x.startswith("PDM-Closed references")]  # and PDM-Closed's poses with them
    assert "10 computed" in refs[0] and "10 reused" in refs[1]
    assert P.main(["--config", cfg_file, "--split", "nope", f"data.data_root={root}",
                   "--cache-dir", str(tmp_path)]) == 1
