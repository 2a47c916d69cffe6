"""`benchmarks.detection`: agent-head recall per class and zone, hand values and on official scenes."""

import dataclasses
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from configs import resad_tiny  # noqa: E402
from resad_jax.benchmarks import detection as D  # noqa: E402


def test_match_scene_hand_values():
    det = np.array([[10.5, 0.0], [5.0, 5.0]])
    gt = np.array([[10.0, 0.0], [5.0, 2.0], [-30.0, 0.0]])
    found, near = D.match_scene(det, gt, (1.0, 4.0))
    assert found.tolist() == [[True, True], [False, True], [False, False]]  # 0.5 m, 3 m, 30.4 m
    assert near.tolist() == [[True, True], [False, True]]
    f0, n0 = D.match_scene(np.zeros((0, 2)), gt, (1.0,))
    assert f0.shape == (3, 1) and not f0.any() and n0.shape == (0, 1)


def test_tally_zones_classes_and_precision():
    t = D.DetectionTally(("vehicle", "pedestrian"), (1.0, 4.0), near=(20.0, 10.0))
    t.add(np.array([[10.5, 0.0], [5.0, 5.0], [0.0, -25.0]]),
          {"vehicle": np.array([[10.0, 0.0], [-30.0, 0.0]]), "pedestrian": np.array([[5.0, 2.0]])})
    t.add(np.zeros((0, 2)), {"vehicle": np.array([[3.0, 1.0]]), "pedestrian": np.zeros((0, 2))})
    rows = {(r["class"], r["zone"]): r for r in t.rows()}
    assert rows[("vehicle", "near")]["boxes"] == 2 and rows[("vehicle", "near")]["recall"] == [0.5, 0.5]
    assert rows[("vehicle", "far")]["boxes"] == 1 and rows[("vehicle", "far")]["recall"] == [0.0, 0.0]
    assert rows[("pedestrian", "near")]["recall"] == [0.0, 1.0]
    assert rows[("pedestrian", "far")]["boxes"] == 0 and np.isnan(rows[("pedestrian", "far")]["recall"][0])
    # 3 detections: the first is 0.5 m from a vehicle, the second 3 m from the pedestrian, the third far.
    assert t.precision() == [pytest.approx(1 / 3), pytest.approx(2 / 3)]
    assert t.scenes == 2 and "| vehicle | near | 2 | 0.50 / 0.50 |" in t.markdown()


def test_measure_counts_every_annotated_box_of_the_split(fixtures_dir, tmp_path):
    """On the official fixture scenes, with an untrained tiny model: every scene is read once and the
    ground truth per class is the in-range annotations of that name (whatever the model trained on)."""
    from resad_jax import checkpoint
    from resad_jax.data.navsim import SceneFilter, SceneLoader
    from resad_jax.model import resad

    root = fixtures_dir / "navsim_mini" / "dataset"
    c = resad_tiny.get_config()
    c = dataclasses.replace(c, data=dataclasses.replace(c.data, data_root=str(root), test_split="test",
                                                        val_split="test", feature_cache=False))
    v = resad.placeholder_variables(c, seed=0)
    checkpoint.export(tmp_path / "m", c, v["params"], v["batch_stats"], resad.default_prnorm(c), step=1)
    t = D.measure(tmp_path / "m", split="test", radii=(2.0,), progress=False, batch_size=4)
    loader = SceneLoader(root, "test", SceneFilter(frame_interval=1))
    want = {"vehicle": 0, "pedestrian": 0}
    for tok in loader.tokens:
        s = loader.load(tok)
        a = s.frames[s.current_index].annotations
        b = np.asarray(a.boxes).reshape(-1, 7)
        inside = (np.abs(b[:, 0]) <= 32.0) & (np.abs(b[:, 1]) <= 32.0)
        for k in want:
            want[k] += int(((np.asarray(a.names) == k) & inside).sum())
    assert t.scenes == len(loader.tokens) == 14
    got = {k: t.boxes[(k, "near")] + t.boxes[(k, "far")] for k in want}
    assert got == want and want["pedestrian"] > 0
    with pytest.raises(ValueError, match="annotation name"):
        D.measure(tmp_path / "m", split="test", classes=("car",), progress=False)
