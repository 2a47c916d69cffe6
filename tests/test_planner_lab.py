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
