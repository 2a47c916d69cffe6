"""The data side of training and evaluation: the grain pipeline (resad_jax.data.pipeline) plus the
PDM scoring scenes the ranker targets and the validation need.

`NavsimSource(config)` offers what `training.train_and_evaluate` and `evaluation` use:

  num_train_samples            scenes in the train split (after the scene filter)
  fit_batches()                one ordered pass over the train split: {"ego_status", "trajectory"}
                               (no sensors are read; for the PRNorm fit)
  train_iterator(local_bs, seed, process_index, process_count)
                               infinite shuffled batches of this process (get_state / set_state);
                               with the ranker enabled each batch also holds `scoring`, the stacked
                               ScoringScene of its rows
  eval_batches(split, batch_size, max_scenes=0)
                               (batch with `scoring`, tokens [B] (None on padding), mask [B]) in token
                               order over this process's share of the split

ScoringScenes are built on the host (`data.features.build_scoring_scene`) and cached in memory per
token. Known cost: on a large split the first epoch with the ranker pays the map queries once per
scene (a disk cache of scoring scenes is future work).
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterator

import numpy as np


class NavsimSource:
    def __init__(self, config):
        from resad_jax.data import pipeline

        self.config = config
        root = Path(config.data.data_root)
        if not root.is_dir():
            raise FileNotFoundError(
                f"data.data_root {root} does not exist; generate the synthetic default with "
                f"`python -m resad_jax.data.synthetic --out {root}` or pass --data-root to a NAVSIM download")
        self._loaders = {}
        self._scoring: dict[str, object] = {}
        self.train_loader = self.loader(config.data.train_split, train=True)
        self.num_train_samples = len(self.train_loader.tokens)
        if self.num_train_samples == 0:
            raise pipeline.EmptyDatasetError(f"train split {config.data.train_split!r} under {root} has no scenes")

    def loader(self, split: str, train: bool = False):
        from resad_jax.data import pipeline

        key = (split, train)
        if key not in self._loaders:
            self._loaders[key] = pipeline.make_loader(self.config, split, train=train)
        return self._loaders[key]

    # ---------------------------------------------------------------- PRNorm fit
    def fit_batches(self, batch_size: int = 256) -> Iterator[dict]:
        from resad_jax.data import features as F

        loader = self.train_loader
        statuses, trajs = [], []
        for token in loader.tokens:
            scene = loader.load(token)
            cur = scene.current_frame
            statuses.append(F.ego_status_feature(cur.driving_command, cur.ego_velocity, cur.ego_acceleration))
            trajs.append(F.trajectory_target(scene.global_ego_poses, scene.current_index,
                                             self.config.model.num_poses))
            if len(statuses) == batch_size:
                yield {"ego_status": np.stack(statuses).astype(np.float32), "trajectory": np.stack(trajs).astype(np.float32)}
                statuses, trajs = [], []
        if statuses:
            yield {"ego_status": np.stack(statuses).astype(np.float32), "trajectory": np.stack(trajs).astype(np.float32)}

    # ---------------------------------------------------------------- scoring scenes
    def scoring_scene(self, split: str, token: str, train: bool = False):
        from resad_jax.data.features import build_scoring_scene

        key = f"{split}/{token}"
        if key not in self._scoring:
            scene = self.loader(split, train).load(token)
            s = build_scoring_scene(scene, self.config, version=self.config.scoring.version)
            import jax

            self._scoring[key] = jax.tree.map(np.asarray, s)
        return self._scoring[key]

    def stack_scoring(self, split: str, tokens, train: bool = False):
        import jax

        scenes = []
        first = None
        for tok in tokens:
            if tok is None:
                scenes.append(None)
            else:
                s = self.scoring_scene(split, tok, train)
                first = first or s
                scenes.append(s)
        if first is None:
            raise ValueError("stack_scoring: a batch without any real scene")
        scenes = [first if s is None else s for s in scenes]  # padding rows repeat a real scene (masked)
        return jax.tree.map(lambda *xs: np.stack(xs), *scenes)

    # ---------------------------------------------------------------- iterators
    def train_iterator(self, local_bs: int, seed: int, process_index: int, process_count: int):
        from resad_jax.data import pipeline

        pipe = pipeline.make_pipeline(self.config, self.config.data.train_split, train=True,
                                      loader=self.train_loader, batch_size=local_bs * process_count, seed=seed,
                                      process_index=process_index, process_count=process_count)
        return _TrainIterator(self, pipe, with_scoring=self.config.ranker.enabled)

    def eval_batches(self, split: str, batch_size: int, max_scenes: int = 0, process_index: int | None = None,
                     process_count: int | None = None):
        """Yields (batch incl. scoring, tokens list (None = padding), mask bool [B]) over this process's share."""
        from resad_jax.data import pipeline

        loader = self.loader(split, train=False)
        tokens = list(loader.tokens)
        if max_scenes:
            tokens = tokens[:max_scenes]
        pipe = pipeline.make_pipeline(self.config, split, train=False, loader=loader, tokens=tokens,
                                      batch_size=batch_size, process_index=process_index,
                                      process_count=process_count)
        for batch in pipe:
            mask = np.asarray(batch["mask"], bool)
            toks = [pipe.tokens[i] if m else None for i, m in zip(np.asarray(batch["index"]), mask)]
            if not mask.any():
                continue
            batch = dict(batch)
            batch["scoring"] = self.stack_scoring(split, toks)
            yield batch, toks, mask

    def num_scenes(self, split: str) -> int:
        return len(self.loader(split, train=False).tokens)


class _TrainIterator:
    """The pipeline iterator plus scoring scenes; forwards get_state / set_state."""

    def __init__(self, source: NavsimSource, pipe, with_scoring: bool):
        self.source, self.pipe, self.with_scoring = source, pipe, with_scoring
        self.it = iter(pipe)

    def __iter__(self):
        return self

    def __next__(self):
        batch = dict(next(self.it))
        if self.with_scoring:
            toks = [self.pipe.tokens[i] for i in np.asarray(batch["index"])]
            batch["scoring"] = self.source.stack_scoring(self.source.config.data.train_split, toks, train=True)
        batch.pop("mask", None)
        return batch

    def get_state(self):
        return self.it.get_state()

    def set_state(self, state):
        self.it.set_state(state)
