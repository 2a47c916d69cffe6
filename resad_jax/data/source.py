"""The data side of training and evaluation: the grain pipeline (resad_jax.data.pipeline) plus the
PDM scoring scenes (resad_jax.data.scoring) the ranker targets and the validation need.

`NavsimSource(config)` offers what `experiment.train_and_evaluate` and `evaluation` use:

  num_train_samples            scenes the diffusion stage trains on: the train split (after the scene
                               filter) less the logs held out for the ranker (training.ranker_holdout)
  fit_batches()                one ordered pass over the train split: {"ego_status", "trajectory"}
                               (no sensors are read; for the PRNorm fit)
  train_iterator(local_bs, seed, process_index, process_count)
                               infinite shuffled batches of this process (get_state / set_state);
                               `set_stage(stage)` says which training stage the next batches feed:
                               only a stage that scores candidates (the ranker stage, or any stage
                               with ranker.stage == "joint") gets `scoring`, the stacked
                               ScoringScene of its rows; the diffusion stage reads none
  ranker_batches(batch_size)   eval-style batches over the held-out train logs the cached ranker stage
                               draws its candidates on (`num_ranker_scenes` of them); only when
                               training.ranker_holdout > 0
  eval_batches(split, batch_size, max_scenes=0)
                               (batch with `scoring`, tokens [B] (None on padding), mask [B]) in token
                               order over this process's share of the split

ScoringScenes come from the persistent scoring cache (`scoring.ScoringStore`, next to the feature
cache): the first batch that needs them builds the split's missing entries in parallel worker
processes (progress bar on stderr), later runs read them from disk. In memory only a bounded LRU of
scenes is kept.
"""

from __future__ import annotations

import concurrent.futures
import hashlib
from pathlib import Path
from typing import Iterator

import numpy as np

from resad_jax.data import features as F
from resad_jax.data import pipeline
from resad_jax.data.scoring import ScoringStore


def stage_needs_scoring(config, stage: str) -> bool:
    """Whether the training stage `stage` scores candidates (reads ScoringScenes)."""
    return bool(config.ranker.enabled) and (stage == "ranker" or config.ranker.stage == "joint")


def holdout_logs(loader, fraction: float) -> tuple[list, list]:
    """(train tokens, held-out tokens) of `loader`: the `fraction` of its logs (at least one, never all)
    first in the order of the SHA-256 of the log name, so the choice is fixed by the names alone and
    does not move when logs are added. Tokens keep the loader's order."""
    if not 0.0 <= fraction < 1.0:
        raise ValueError(f"training.ranker_holdout must be in [0, 1), got {fraction}")
    tokens = list(loader.tokens)
    if fraction == 0.0:
        return tokens, []
    log = {t: loader.log_of(t) for t in tokens}
    logs = sorted(set(log.values()), key=lambda n: hashlib.sha256(n.encode()).hexdigest())
    if len(logs) < 2:
        raise ValueError(f"training.ranker_holdout={fraction}: the train split has {len(logs)} log(s); holding "
                         "logs out for the ranker needs at least 2 (one for the body, one for the ranker)")
    held = set(logs[:min(max(round(fraction * len(logs)), 1), len(logs) - 1)])
    return [t for t in tokens if log[t] not in held], [t for t in tokens if log[t] in held]


class NavsimSource:
    def __init__(self, config, *, scoring_workers: int | None = None, progress: bool = True,
                 reference_versions=True):
        self.config = config
        root = Path(config.data.data_root)
        if not root.is_dir():
            raise FileNotFoundError(
                f"data.data_root {root} does not exist; generate the synthetic default with "
                f"`python -m resad_jax.data.synthetic --out {root}` or pass --data-root to a NAVSIM download")
        self._loaders = {}
        # PDM-Closed references of the metric versions this source's consumer scores with (True: those of
        # scoring.reference_versions(config), i.e. scoring.version and evaluation.version).
        self.scoring = ScoringStore(config, workers=scoring_workers, progress=progress,
                                    references=reference_versions)
        self.train_loader = self.loader(config.data.train_split, train=True)
        if not self.train_loader.tokens:
            raise pipeline.EmptyDatasetError(f"train split {config.data.train_split!r} under {root} has no scenes")
        # The logs held out of the diffusion stage (and the PRNorm fit): the cached ranker stage draws its
        # candidates there, on scenes the frozen body was never fit to (TRAINING.md, "A ranker that
        # trains on scenes the body has not seen").
        self.train_tokens, self.ranker_tokens = holdout_logs(self.train_loader, config.training.ranker_holdout)
        self.num_train_samples = len(self.train_tokens)
        self.num_ranker_scenes = len(self.ranker_tokens)

    def loader(self, split: str, train: bool = False):
        key = (split, train)
        if key not in self._loaders:
            self._loaders[key] = pipeline.make_loader(self.config, split, train=train)
        return self._loaders[key]

    # ---------------------------------------------------------------- PRNorm fit
    def fit_batches(self, batch_size: int = 256) -> Iterator[dict]:
        loader = self.train_loader
        statuses, trajs = [], []
        for token in self.train_tokens:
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
        """One ScoringScene; the first call per split builds the split's missing cache entries and
        PDM-Closed references in batches (rather than scene by scene)."""
        loader = self.loader(split, train)
        self.scoring.ensure(loader)
        return self.scoring.get(loader, token)

    def stack_scoring(self, split: str, tokens, train: bool = False):
        """Stacked ScoringScenes of `tokens` (None = padding row, repeats a real scene). The first call
        per split builds the split's missing cache entries (in parallel)."""
        loader = self.loader(split, train)
        self.scoring.ensure(loader)
        return self.scoring.stack(loader, tokens)

    # ---------------------------------------------------------------- iterators
    def train_iterator(self, local_bs: int, seed: int, process_index: int, process_count: int):
        pipe = pipeline.make_pipeline(self.config, self.config.data.train_split, train=True,
                                      loader=self.train_loader, tokens=self.train_tokens,
                                      batch_size=local_bs * process_count, seed=seed,
                                      process_index=process_index, process_count=process_count)
        return _TrainIterator(self, pipe, with_scoring=self.config.ranker.enabled)

    def ranker_batches(self, batch_size: int, process_index: int | None = None, process_count: int | None = None):
        """`eval_batches` over the held-out train logs (training.ranker_holdout > 0), read with the train
        split's scene filter."""
        if not self.ranker_tokens:
            raise ValueError("ranker_batches: no train logs are held out (training.ranker_holdout is 0)")
        return self._batches(self.config.data.train_split, self.train_loader, self.ranker_tokens, batch_size,
                             process_index, process_count)

    def eval_batches(self, split: str, batch_size: int, max_scenes: int = 0, process_index: int | None = None,
                     process_count: int | None = None):
        """Yields (batch incl. scoring, tokens list (None = padding), mask bool [B]) over this process's share."""
        loader = self.loader(split, train=False)
        tokens = list(loader.tokens)
        if max_scenes:
            tokens = tokens[:max_scenes]
        return self._batches(split, loader, tokens, batch_size, process_index, process_count)

    def _batches(self, split, loader, tokens, batch_size, process_index, process_count):
        pipe = pipeline.make_pipeline(self.config, split, train=False, loader=loader, tokens=tokens,
                                      batch_size=batch_size, process_index=process_index,
                                      process_count=process_count)
        self.scoring.ensure(loader, tokens)
        for batch in pipe:
            mask = np.asarray(batch["mask"], bool)
            toks = [pipe.tokens[i] if m else None for i, m in zip(np.asarray(batch["index"]), mask)]
            if not mask.any():
                continue
            batch = dict(batch)
            batch["scoring"] = self.scoring.stack(loader, toks)
            yield batch, toks, mask

    def num_scenes(self, split: str) -> int:
        return len(self.loader(split, train=False).tokens)


class _TrainIterator:
    """The pipeline iterator plus (for the stages that score) scoring scenes; forwards get_state /
    set_state. `set_stage(stage)` switches the scoring on or off for the following batches.

    One batch ahead is fetched in a background thread (grain batch + its stacked ScoringScenes from
    the cache) while the caller runs the step; `get_state` still returns the position after the
    last batch handed out, so a restored iterator yields the batch after it.
    """

    def __init__(self, source: NavsimSource, pipe, with_scoring: bool, lookahead: bool = True):
        self.source, self.pipe, self.with_scoring = source, pipe, with_scoring
        self.it = iter(pipe)
        self.lookahead = lookahead
        self._pool = None
        self._next = None  # future of (batch, iterator state after it)
        self._state = None  # state after the last batch handed out (None: use the pipeline's)

    def set_stage(self, stage: str) -> None:
        self.with_scoring = stage_needs_scoring(self.source.config, stage)

    def __iter__(self):
        return self

    def _fetch(self, with_scoring: bool):
        batch = dict(next(self.it))
        state = self.it.get_state()
        if with_scoring:
            batch["scoring"] = self._scoring(batch)
        batch.pop("mask", None)
        return batch, state

    def _scoring(self, batch):
        toks = [self.pipe.tokens[i] for i in np.asarray(batch["index"])]
        return self.source.stack_scoring(self.source.config.data.train_split, toks, train=True)

    def __next__(self):
        if not self.lookahead:
            batch, self._state = self._fetch(self.with_scoring)
            return batch
        if self._pool is None:
            self._pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="resad-data")
        if self._next is None:
            self._next = self._pool.submit(self._fetch, self.with_scoring)
        batch, self._state = self._next.result()
        if self.with_scoring and "scoring" not in batch:  # fetched before a stage switch
            batch["scoring"] = self._scoring(batch)
        elif not self.with_scoring:
            batch.pop("scoring", None)
        self._next = self._pool.submit(self._fetch, self.with_scoring)
        return batch

    def _drain(self):
        if self._next is not None:
            try:
                self._next.result()
            except Exception:  # noqa: BLE001 - a failed look-ahead is re-done after set_state
                pass
            self._next = None

    def get_state(self):
        return self._state if self._state is not None else self.it.get_state()

    def set_state(self, state):
        self._drain()
        self.it.set_state(state)
        self._state = None

    def close(self):
        self._drain()
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None
