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
