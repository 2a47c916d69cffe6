"""How well a trained encoder's agent head detects the agents of a split: recall per annotation class
and distance zone, and the share of detections near a real box.

    python -m resad_jax.benchmarks.detection --checkpoint runs/x [--split val] [--classes vehicle,pedestrian]
        [--radii 1,2,4] [--near 20,10] [--threshold 0.5] [--max-scenes N] [--data-root D] [--out table.md]

The ranker's "perception" context (`ranker.context`) reads the agent head's boxes: the distance of
each waypoint to the nearest detection. Whether those boxes are where the agents are is what this
measures. For every scene of the split (never `test` by default: the checkpoint's choices are made on
val), the ground truth is the current frame's annotated boxes of each class in `--classes` with centre
in the LiDAR range (`data.features.agent_targets` with that one class, so the class comes from the
annotation name, whatever `data.agent_classes` the model was trained with); the detections are the
agent head's boxes with sigmoid(logit) > `--threshold`. A box counts as found at radius r when the
nearest detection centre is within r metres of its centre. "near" boxes have |x| < near_x and
|y| < near_y in the ego frame (what a plan of the next 4 s can hit), the others are "far". The
precision column is the share of detections within r of a box of any listed class.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import jax
import numpy as np

from resad_jax.checkpoint import load_for_inference
from resad_jax.data import features as F
from resad_jax.data import pipeline
from resad_jax.model.factory import default_model
from resad_jax.progress import ProgressLine

MAX_BOXES = 512  # ground-truth boxes per class and scene (real NAVSIM scenes hold up to a few hundred)


def match_scene(det_xy: np.ndarray, gt_xy: np.ndarray, radii) -> tuple[np.ndarray, np.ndarray]:
    """(found [G, R] bool: the nearest detection of each box is within r; near_gt [D, R] bool: some box
    is within r of each detection) for detection centres [D, 2] and box centres [G, 2] (metres)."""
    det_xy = np.asarray(det_xy, np.float64).reshape(-1, 2)
    gt_xy = np.asarray(gt_xy, np.float64).reshape(-1, 2)
    r = np.asarray(radii, np.float64)
    if len(det_xy) == 0 or len(gt_xy) == 0:
        return np.zeros((len(gt_xy), len(r)), bool), np.zeros((len(det_xy), len(r)), bool)
    d = np.linalg.norm(gt_xy[:, None] - det_xy[None], axis=-1)  # [G, D]
    return d.min(1)[:, None] < r, d.min(0)[:, None] < r


class DetectionTally:
    """Counts over scenes: per (class, zone) the boxes and those found at each radius; the detections
    and those near a box."""

    def __init__(self, classes, radii, near=(20.0, 10.0)):
        self.classes, self.radii, self.near = tuple(classes), tuple(float(x) for x in radii), tuple(near)
        self.found = {(c, z): np.zeros(len(self.radii)) for c in self.classes for z in ("near", "far")}
        self.boxes = {k: 0 for k in self.found}
        self.det_near = np.zeros(len(self.radii))
        self.detections = 0
        self.scenes = 0

    def add(self, det_xy: np.ndarray, gt_by_class: dict) -> None:
        """One scene: detection centres [D, 2]; {class: box centres [G, 2]} (ego frame)."""
        self.scenes += 1
        all_gt = np.concatenate([np.asarray(gt_by_class[c], np.float64).reshape(-1, 2) for c in self.classes])
        _, det_ok = match_scene(det_xy, all_gt, self.radii)
        self.det_near += det_ok.sum(0)
        self.detections += len(det_ok)
        for c in self.classes:
            gt = np.asarray(gt_by_class[c], np.float64).reshape(-1, 2)
            found, _ = match_scene(det_xy, gt, self.radii)
            near = (np.abs(gt[:, 0]) < self.near[0]) & (np.abs(gt[:, 1]) < self.near[1])
            for zone, sel in (("near", near), ("far", ~near)):
                self.found[(c, zone)] += found[sel].sum(0)
                self.boxes[(c, zone)] += int(sel.sum())

    def rows(self) -> list[dict]:
        out = []
        for (c, zone), f in self.found.items():
            n = self.boxes[(c, zone)]
            out.append({"class": c, "zone": zone, "boxes": n,
                        "recall": [float(x / n) if n else float("nan") for x in f]})
        return out

    def precision(self) -> list[float]:
        return [float(x / self.detections) if self.detections else float("nan") for x in self.det_near]

    def markdown(self) -> str:
        rs = "/".join(f"{r:g}" for r in self.radii)
        lines = [f"| class | zone | boxes | recall @ {rs} m |", "|---|---|---|---|"]
        for row in self.rows():
            lines.append(f"| {row['class']} | {row['zone']} | {row['boxes']} | "
                         + " / ".join(f"{x:.2f}" for x in row["recall"]) + " |")
        lines.append(f"\n{self.scenes} scenes, {self.detections / max(self.scenes, 1):.2f} detections per scene; "
                     f"share within {rs} m of a box: " + " / ".join(f"{x:.2f}" for x in self.precision()))
        return "\n".join(lines)


def class_boxes(annotations, classes, range_m: float) -> dict:
    """{class: box centres [G, 2]} of one frame's annotations within the LiDAR range."""
    out = {}
    for c in classes:
        states, labels = F.agent_targets(annotations.boxes, annotations.names, MAX_BOXES, range_m, (c,))
        out[c] = states[labels, :2]
    return out


def measure(checkpoint, *, split: str = "val", classes=("vehicle", "pedestrian"), radii=(1.0, 2.0, 4.0),
            near=(20.0, 10.0), threshold: float = 0.5, max_scenes: int = 0, data_root: str | None = None,
            batch_size: int = 16, progress: bool = True, model_factory=None) -> DetectionTally:
    """The tally of `checkpoint`'s agent head on `split` (see the module docstring)."""
    config, variables, _, _ = load_for_inference(checkpoint, model_factory)
    if data_root:
        config = dataclasses.replace(config, data=dataclasses.replace(config.data, data_root=str(data_root)))
    for c in classes:
        if c not in F.ANNOTATION_NAMES:
            raise ValueError(f"--classes: {c!r} is not a NAVSIM annotation name ({', '.join(F.ANNOTATION_NAMES)})")
    model = (model_factory or default_model)(config)
    loader = pipeline.make_loader(config, split, train=False)
    tokens = list(loader.tokens)[:max_scenes] if max_scenes else list(loader.tokens)
    pipe = pipeline.make_pipeline(config, split, train=False, loader=loader, tokens=tokens, batch_size=batch_size)
    tally = DetectionTally(classes, radii, near)
    bar = ProgressLine(len(tokens), "scenes", progress)
    for batch in pipe:
        mask = np.asarray(batch["mask"], bool)
        if not mask.any():
            continue
        feats = {k: batch[k] for k in ("camera", "lidar_bev", "ego_status")}
        ctx, _ = model.encode(variables, feats)
        probs = np.asarray(jax.nn.sigmoid(ctx["agent_logits"]))
        states = np.asarray(ctx["agent_states"])
        index = np.asarray(batch["index"])
        for b in np.flatnonzero(mask):
            scene = loader.load(pipe.tokens[int(index[b])])
            ann = scene.frames[scene.current_index].annotations
            tally.add(states[b][probs[b] > threshold, :2], class_boxes(ann, classes, config.data.lidar_range_m))
        bar.show(tally.scenes, "detection ")
    bar.close()
    return tally


def _floats(text: str) -> tuple[float, ...]:
    return tuple(float(x) for x in text.split(",") if x.strip())


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m resad_jax.benchmarks.detection", description=__doc__.split("\n")[0])
    p.add_argument("--checkpoint", required=True, help="an export or a training workdir")
    p.add_argument("--split", default="val")
    p.add_argument("--classes", default="vehicle,pedestrian")
    p.add_argument("--radii", default="1,2,4")
    p.add_argument("--near", default="20,10", help="near zone: |x| < a and |y| < b metres")
    p.add_argument("--threshold", type=float, default=0.5)
    p.add_argument("--max-scenes", type=int, default=0)
    p.add_argument("--data-root", default=None)
    p.add_argument("--out", default=None, help="also write the table to this markdown file (never overwritten)")
    a = p.parse_args(argv)
    near = _floats(a.near)
    if len(near) != 2:
        p.error(f"--near needs two values, got {a.near!r}")
    if a.out and Path(a.out).exists():
        p.error(f"--out {a.out} exists; choose another file")
    tally = measure(a.checkpoint, split=a.split, classes=tuple(c.strip() for c in a.classes.split(",") if c.strip()),
                    radii=_floats(a.radii), near=near, threshold=a.threshold, max_scenes=a.max_scenes,
                    data_root=a.data_root)
    text = f"Agent detection of {a.checkpoint} on {a.split} (p > {a.threshold:g})\n\n{tally.markdown()}\n"
    print(text)
    if a.out:
        Path(a.out).write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
