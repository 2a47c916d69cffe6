"""The benchmark protocol: train / val / test from disjoint logs (and tokens), stratified scenario
types, and no training-side code path (fit, train iterator, validation, checkpoint pick) opens the
test split."""

import collections
import json
import sys
from pathlib import Path

import pytest

from resad_jax.config import DataConfig
from resad_jax.data import synthetic as S

sys.path.insert(0, str(Path(__file__).parent))


def test_default_val_split_is_not_test():
    d = DataConfig()
    assert d.val_split == "val" and d.val_split != d.test_split
    from resad_jax.config import load_config

    for cfg in ("resad_tiny.py", "resad_navsim.py", "ego_status_mlp.py"):
        c = load_config(Path(__file__).resolve().parent.parent / "configs" / cfg)
        assert c.data.val_split != c.data.test_split, cfg


def test_stratified_scenarios_cover_every_type():
    for n in (7, 20, 60):
        got = S.stratified_scenarios(n, 1, "test")
        cnt = collections.Counter(got)
        assert len(got) == n and set(cnt) == set(S.SCENARIOS), n
        # proportional to the weights (largest remainder) on top of one each
        w = dict(zip(S.SCENARIOS, S.SCENARIO_WEIGHTS))
        for k, c in cnt.items():
            assert abs(c - (1 + (n - 7) * w[k] / sum(S.SCENARIO_WEIGHTS))) < 1.0, (n, k, c)
    assert S.stratified_scenarios(20, 1, "val") == S.stratified_scenarios(20, 1, "val")  # deterministic
    assert S.stratified_scenarios(20, 1, "val") != S.stratified_scenarios(20, 1, "test")
    assert len(set(S.stratified_scenarios(5, 0, "test"))) == 5


@pytest.fixture(scope="module")
def three_splits(tmp_path_factory):
    root = tmp_path_factory.mktemp("splits") / "ds"
    S.generate(root, train_logs=1, val_logs=1, test_logs=1, seed=0, image_size=(32, 18), num_frames=15, workers=1,
               progress=False, stratify=("val",), lidar_cfg=dict(beams=4, azimuth_steps=36))
    return root


def test_splits_are_disjoint_by_log_and_token(three_splits):
    from resad_jax.data.navsim import read_log

    root = three_splits
    logs, tokens, filt = {}, {}, {}
    for split, name in (("train", "navtrain"), ("val", "navval"), ("test", "navtest")):
        files = sorted((root / "navsim_logs" / split).glob("*.pkl"))
        assert len(files) == 1, split
        logs[split] = {f.stem for f in files}
        tokens[split] = {fr["token"] for f in files for fr in read_log(f)}
        text = (root / "scene_filters" / f"{name}.yaml").read_text()
        filt[split] = text
        assert all(lg in text for lg in logs[split]), split
    for a in logs:
        for b in logs:
            if a < b:
                assert not logs[a] & logs[b] and not tokens[a] & tokens[b], (a, b)
                assert not any(lg in filt[a] for lg in logs[b]), (a, b)


def test_stratified_split_gets_its_scenario_and_the_draw_stream_is_kept(three_splits, tmp_path):
    root = three_splits
    meta = {s: json.loads(next((root / "synthetic_meta" / s).glob("*.json")).read_text()) for s in ("val", "test")}
    assert meta["val"]["scenario"] == S.stratified_scenarios(1, 0, "val")[0]
    # forcing a log's drawn scenario changes nothing: the random stream does not depend on it, so
    # splits that are not stratified are byte-identical to what the generator wrote before
    lidar = dict(beams=4, azimuth_steps=36, max_range=80.0, noise_m=0.02)
    S.generate_log((str(tmp_path), "test", 0, 0, 32, 18, 15, False, lidar, False, 90, meta["test"]["scenario"]))
    name = meta["test"]["log_name"]
    assert (tmp_path / "navsim_logs" / "test" / f"{name}.pkl").read_bytes() == \
        (root / "navsim_logs" / "test" / f"{name}.pkl").read_bytes()


def test_training_never_opens_the_test_split(tmp_path, monkeypatch):
    """Train (PRNorm fit, both stages, validation on the default val split, best-checkpoint pick)
    with the loader factory patched to raise on the test split."""
    import dataclasses

    from resad_jax import evaluation, experiment
    from resad_jax.pdm import score as pdm_score
    from resad_jax.config import RankerConfig
    from resad_jax.data import navsim, toy
    from resad_jax.data_source import NavsimSource
    from test_evaluate import fake_scores
    from train_helpers import FakeModel, tiny_config, fake_references

    root = tmp_path / "toy"
    for i, split in enumerate(("train", "val", "test")):
        toy.write_toy_dataset(root, split=split, full_size_log=None, overwrite=i > 0)
    opened = []
    real_init = navsim.SceneLoader.__init__

    def guarded(self, data_root, split, *a, **k):
        opened.append(split)
        if split == "test":
            raise AssertionError("a training-side code path opened the test split")
        real_init(self, data_root, split, *a, **k)

    monkeypatch.setattr(navsim.SceneLoader, "__init__", guarded)
    monkeypatch.setattr(pdm_score, "score_candidates", fake_scores)
    fake_references(monkeypatch)  # no PDM-Closed compile for the cached references either
    config = tiny_config(max_steps=2, checkpoint_every_steps=2, eval_every_steps=1, ranker_steps=1)
    config = dataclasses.replace(config, data=dataclasses.replace(config.data, data_root=str(root), batch_size=2),
                                 ranker=RankerConfig(enabled=True),
                                 evaluation=dataclasses.replace(config.evaluation, batch_size=2))
    assert config.data.val_split == "val"  # the default
    res = experiment.train_and_evaluate(
        config, tmp_path / "run", model=FakeModel(config), data=NavsimSource(config), progress=False,
        validate_fn=lambda c, v, p, d: evaluation.validate(c, v, p, d, model=FakeModel(c)))
    assert res["step"] == 3 and res["validation"]["scenes"] > 0
    assert set(opened) == {"train", "val"}
    # the guard itself works: evaluating on test is refused here
    with pytest.raises(AssertionError, match="test split"):
        NavsimSource(config).num_scenes("test")


def test_resume_rewrites_only_unfinished_logs(three_splits, tmp_path):
    import shutil

    root = tmp_path / "copy"
    shutil.copytree(three_splits, root)
    meta = next((root / "synthetic_meta" / "test").glob("*.json"))
    pkl = root / "navsim_logs" / "test" / f"{meta.stem}.pkl"
    want = pkl.read_bytes()
    filt = (root / "scene_filters" / "navtest.yaml").read_text()
    meta.unlink()  # as if interrupted before the log finished
    kept = {p: p.stat().st_mtime_ns for p in (root / "navsim_logs").rglob("*.pkl") if p != pkl}
    kw = dict(train_logs=1, val_logs=1, test_logs=1, seed=0, image_size=(32, 18), num_frames=15, workers=1,
              progress=False, stratify=("val",), lidar_cfg=dict(beams=4, azimuth_steps=36))
    with pytest.raises(FileExistsError, match="--resume"):
        S.generate(root, **kw)
    S.generate(root, resume=True, **kw)
    assert pkl.read_bytes() == want and meta.is_file()
    assert (root / "scene_filters" / "navtest.yaml").read_text() == filt
    assert all(p.stat().st_mtime_ns == t for p, t in kept.items())  # finished logs untouched


def test_first_log_gives_new_logs_of_the_same_world(three_splits, tmp_path):
    """first_log=1: the test split's log is the second log of a 2-log split (same bytes), none of the
    first_log=0 dataset's logs or tokens, and the map is the same (what `--preset benchmark_dev` uses to
    draw a larger val beside the benchmark)."""
    from resad_jax.data.navsim import read_log

    kw = dict(val_logs=0, seed=0, image_size=(32, 18), num_frames=15, workers=1, progress=False,
              lidar_cfg=dict(beams=4, azimuth_steps=36))
    two, later = tmp_path / "two", tmp_path / "later"
    S.generate(two, train_logs=0, test_logs=2, **kw)
    S.generate(later, train_logs=0, test_logs=1, first_log=1, **kw)
    got = sorted((later / "navsim_logs" / "test").glob("*.pkl"))
    assert len(got) == 1
    assert got[0].read_bytes() == (two / "navsim_logs" / "test" / got[0].name).read_bytes()
    first = sorted((three_splits / "navsim_logs" / "test").glob("*.pkl"))  # log 0 of the same seed
    assert got[0].name not in {f.name for f in first}
    assert not {fr["token"] for fr in read_log(got[0])} & {fr["token"] for f in first for fr in read_log(f)}
    maps = lambda root: sorted((p.relative_to(root), p.read_bytes()) for p in (root / "maps").rglob("*.gpkg"))  # noqa: E731
    assert maps(later) == maps(three_splits)
    with pytest.raises(ValueError, match="first_log"):
        S.generate(tmp_path / "bad", train_logs=0, test_logs=1, first_log=-1, **kw)
