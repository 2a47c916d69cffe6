"""The train-step benchmark's loop reads the subset it says it reads (benchmarks/train_step.py)."""

from pathlib import Path

import numpy as np
import pytest

from resad_jax import config as C

REPO = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    from resad_jax.data import synthetic

    root = tmp_path_factory.mktemp("bench_ts") / "ds"
    synthetic.generate(root, train_logs=2, test_logs=1, seed=0, image_size=(32, 18), num_frames=15, workers=1,
                       progress=False)
    return root


def test_source_subset_reaches_the_iterator(root, tmp_path):
    from resad_jax.benchmarks import train_step as B

    config = C.load_config(REPO / "configs" / "resad_tiny.py", [
        f"data.data_root={root}", "data.batch_size=2", "ranker.enabled=false", f"data.cache_dir={tmp_path}"])
    src = B._source(config, 3)
    subset = src.train_loader.tokens
    assert len(subset) == 3 and src.train_tokens == subset and src.num_train_samples == 3
    it = src.train_iterator(2, 0, 0, 1)
    try:
        it.set_stage("diffusion")
        seen = set()
        for _ in range(6):  # four epochs of the 3-scene subset
            seen.update(int(i) for i in np.asarray(next(it)["index"]))
    finally:
        it.close()
    assert seen == {0, 1, 2}  # positions in the 3-token list, not in the whole split
    assert it._pool is None  # closed: no look-ahead thread left writing into the cache folder


def test_source_subset_reaches_the_eval_loader(root, tmp_path):
    """The ranker cache of the benchmark's cached stage is drawn from `eval_batches`: the subset too."""
    from resad_jax.benchmarks import train_step as B

    config = C.load_config(REPO / "configs" / "resad_tiny.py", [
        f"data.data_root={root}", "data.batch_size=2", "ranker.enabled=false", f"data.cache_dir={tmp_path}"])
    src = B._source(config, 3)
    assert src.loader(config.data.train_split, train=False).tokens == src.train_loader.tokens
    assert src.num_scenes(config.data.train_split) == 3


def test_cached_loop_reads_the_minibatches_the_training_reads():
    """The cached ranker loop's steps get the rows of minibatch i = 1..steps (minibatch 0 is the
    step-alone batch), as `train_and_evaluate` passes them to its device-gather step; the rows are
    those `cached_ranker_batch(cache, i)` gathers; the ratio is step-alone over loop."""
    import dataclasses

    import jax
    from resad_jax import training as T
    from resad_jax.benchmarks import train_step as B

    config = C.load_config(REPO / "configs" / "resad_tiny.py", [])
    config = dataclasses.replace(config, data=dataclasses.replace(config.data, batch_size=2))
    cache = {"candidates": np.arange(7 * 3, dtype=np.float32).reshape(7, 3), "context": {"x": np.arange(7.0)}}
    seen = []

    def fake_step(state, rows):  # what make_cached_ranker_device_step's step gathers on the device
        seen.append(cache["context"]["x"][np.asarray(rows)].tolist())
        return state + 1, {"loss": jax.numpy.float32(0.0)}

    mesh = T.make_mesh(1, jax.devices()[:1])
    out = B._time_cached_loop(config, cache, fake_step, 0, mesh, 4)
    want = [np.asarray(T.cached_ranker_batch(cache, i, 2, config.training.seed)["context"]["x"]).tolist()
            for i in (0, 0, 0, 0, 0, 1, 2, 3, 4)]
    assert seen == want  # compile call + 4 alone on minibatch 0, then minibatches 1..4
    assert out["alone_sps"] > 0 and out["loop_sps"] > 0
    np.testing.assert_allclose(out["ratio"], out["loop_sps"] / out["alone_sps"], rtol=1e-9)


def test_uncached_loop_has_no_feature_cache(root, tmp_path, monkeypatch):
    """The loop "without a feature cache" builds every sample from the raw files: no cache folder,
    neither data.cache_dir nor data.feature_cache, and a second pass re-reads the logs."""
    from resad_jax.benchmarks import train_step as B
    from resad_jax.data import navsim, pipeline

    monkeypatch.setenv("RESAD_CACHE_DIR", str(tmp_path / "root"))
    config = C.load_config(REPO / "configs" / "resad_tiny.py", [f"data.data_root={root}", "ranker.enabled=false"])
    assert config.data.feature_cache  # the tiny config caches features by default
    none = B._sub_config(config, 2, None)
    assert none.data.cache_dir == "" and not none.data.feature_cache and pipeline.feature_cache_dir(none.data) is None
    warm = B._sub_config(config, 2, tmp_path / "warm")
    assert pipeline.feature_cache_dir(warm.data) == str(tmp_path / "warm")
    src = B._source(none, 2)
    for _ in range(2):
        navsim._LOG_CACHE.clear()
        navsim.LOG_READS.clear()
        it = src.train_iterator(2, 0, 0, 1)
        try:
            it.set_stage("diffusion")
            next(it)
        finally:
            it.close()
        assert sum(navsim.LOG_READS.values()) >= 1  # built from the log every time
    assert not (tmp_path / "root" / "features").exists()
