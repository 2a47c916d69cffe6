"""grain input pipeline: scene tokens -> seeded shuffle -> features -> batches -> worker prefetch.

    pipe = make_pipeline(config, "train")            # or "val" / "test" (eval: padded + masked)
    it = iter(pipe)
    batch = next(it)                                  # dict of numpy arrays [B_host, ...]
    state = it.get_state(); ...; it.set_state(state)  # resume on the next sample

Batches (per host, B_host = batch_size // process_count) hold the model keys of
resad_jax/data/features.py (`camera`, `lidar_bev`, `ego_status`, `trajectory`, `agent_states`,
`agent_labels`, `bev_semantic`) plus `mask` bool [B] (False on eval padding) and `index` int32 [B]
(position of the scene in `pipe.tokens`, -1 on padding). `pipe.tokens` maps an index to its token.

Order and sharding
- Train: an infinite (or `num_epochs`-long) stream of global positions p = 0, 1, 2, ...; position p
  is scene perm_e[p mod N] of epoch e = p // N, with perm_e a seeded permutation per epoch
  (numpy default_rng((seed, e))). Host h of P takes positions h, h + P, h + 2P, ... so the hosts
  partition every global batch; batches drop the remainder.
- Eval: scenes in token order; host h takes scenes h, h + P, ...; every host gets the same number of
  batches (ceil(N / P) rounded up to the batch size), missing slots are zero samples with mask False.
- Workers: grain `mp_prefetch` with `num_workers` processes (0 = in-process; either way each
  process reads with `read_threads` threads, which overlap JPEG decoding); each worker builds
  whole batches, so batches do not depend on the worker count (except with skip_bad_scenes, where
  skipping happens per element before batching). The iterator state (`get_state` / `set_state`)
  records the next position, so a restored iterator yields the batch after the last one consumed
  (restore with the same worker count).

Feature cache (`cache_dir`; with `data.feature_cache` and no cache_dir: `<cache root>/features`, see
`feature_cache_dir`): one `.npz` per scene under `<cache_dir>/<feature key>/`, where the key
hashes the feature-relevant config fields and FEATURES_VERSION; each entry stores its source files
(log pickle, camera JPEGs, point cloud, map) and a hash of their (path, size, mtime), and is rebuilt
when they change. A valid entry is read without opening the log pickle, so shuffled training from
the cache does not re-read logs (uncached shuffled reading loads a log pickle for most samples:
build the cache first for NAVSIM-scale data, as NAVSIM's own training does). Entries are written atomically when first built; `build_cache` fills a cache incrementally
and reports built / reused / rebuilt / failed counts.

Bad input: an error while loading or featurising raises `SceneDataError` naming the scene token,
its log file and the cause. With `skip_bad_scenes` the scene is skipped instead and a line with the
token and the running count (per process) is printed.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import os
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from resad_jax.config import load_config
from resad_jax.data import features as F
from resad_jax.data import scoring as S
from resad_jax.data.navsim import loader_from_config

FEATURES_VERSION = "transfuser-v1"  # bump when features.py changes its outputs

# DataConfig fields that change the stored features / targets.
_FEATURE_FIELDS = (
    "num_history_frames", "num_future_frames", "camera_height", "camera_width", "lidar_resolution",
    "lidar_range_m", "lidar_split_height_m", "lidar_max_height_m", "lidar_hist_max_per_pixel",
    "num_agents", "bev_height", "bev_width", "bev_num_classes", "bev_radius_m",
)
# Fields added to DataConfig after caches were written, with the default that reproduces the earlier
# features: at that default they are left out of the key, so the caches written before them stay valid.
_FEATURE_FIELDS_LATER = {"agent_classes": ("vehicle",)}


def _feature_fields(data_config) -> dict:
    d = {k: getattr(data_config, k) for k in _FEATURE_FIELDS if hasattr(data_config, k)}
    for k, default in _FEATURE_FIELDS_LATER.items():
        v = getattr(data_config, k, default)
        if tuple(v) != tuple(default):
            d[k] = list(v)
    return d


class SceneDataError(RuntimeError):
    """A scene could not be loaded or featurised; the message names the token and the log file."""


class EmptyDatasetError(ValueError):
    """The split / filter / shard selects zero scenes."""


# =============================================================================================
# Loading and cache
# =============================================================================================


def feature_key(data_config) -> str:
    """16-hex hash of the feature-relevant DataConfig fields and FEATURES_VERSION."""
    d = _feature_fields(data_config)
    d["version"] = FEATURES_VERSION
    return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:16]


def _scene_log_path(loader, token) -> Path | None:
    idx = getattr(loader, "_index", {})
    if token in idx:
        return Path(idx[token][0])
    return None


def scene_source_files(loader, scene) -> list:
    """The files a scene's sample is built from: log pickle, 3 camera JPEGs, point cloud, map."""
    files = []
    log = _scene_log_path(loader, scene.token)
    if log is not None:
        files.append(log)
    cur = scene.current_frame
    for name in ("CAM_L0", "CAM_F0", "CAM_R0"):
        cam = cur.cameras.get(name)
        if cam is not None and cam.path is not None:
            files.append(Path(cam.path))
    if cur.lidar_path is not None:
        files.append(Path(cur.lidar_path))
    mpath = getattr(scene.map_api, "path", None)
    if mpath is not None:
        files.append(Path(mpath))
    return files


def source_hash(files: Iterable) -> str:
    """Hash of (path, size, mtime_ns) of each file (missing files hash as 'missing')."""
    h = hashlib.sha256()
    for f in files:
        try:
            st = os.stat(f)
            h.update(f"{f}|{st.st_size}|{st.st_mtime_ns}\n".encode())
        except OSError:
            h.update(f"{f}|missing\n".encode())
    return h.hexdigest()[:16]


def feature_cache_dir(data_config) -> str | None:
    """Where the feature cache of `data_config` lives: data.cache_dir, else `<cache root>/features` when
    data.feature_cache (the root of `scoring.default_cache_root`: $RESAD_CACHE_DIR, else
    ~/.cache/resad_jax), else None (no feature cache)."""
    if getattr(data_config, "cache_dir", ""):
        return str(data_config.cache_dir)
    if getattr(data_config, "feature_cache", False):
        return str(S.default_cache_root() / "features")
    return None


class FeatureCache:
    """Per-scene compact samples in `<root>/<feature_key>/<token>.npz` (see module docstring)."""

    def __init__(self, root, data_config):
        self.key = feature_key(data_config)
        self.dir = Path(root) / self.key
        self.dir.mkdir(parents=True, exist_ok=True)
        meta = self.dir / "config.json"
        if not meta.exists():
            d = _feature_fields(data_config)
            d["version"] = FEATURES_VERSION
            _atomic_write_bytes(meta, json.dumps(d, indent=2).encode())

    def path(self, token: str) -> Path:
        return self.dir / f"{token}.npz"

    def load(self, token: str, log_path=None) -> dict | None:
        """The cached record, or None when absent, unreadable, or any of its source files changed.

        Validation stats the source files recorded in the entry (no log pickle is read); an entry
        built from another log file than `log_path` is stale too.
        """
        p = self.path(token)
        if not p.exists():
            return None
        try:
            with np.load(p, allow_pickle=False) as z:
                files = [str(f) for f in z["__source_files__"].tolist()]
                if log_path is not None and os.path.realpath(log_path) not in {os.path.realpath(f) for f in files}:
                    return None
                if str(z["__source_hash__"]) != source_hash(files):
                    return None
                return {k: z[k] for k in z.files if not k.startswith("__")}
        except Exception:  # noqa: BLE001 - a corrupt entry is rebuilt
            return None

    def status(self, token: str, log_path=None) -> str:
        """'missing', 'stale' (source files changed / unreadable) or 'valid'."""
        if not self.path(token).exists():
            return "missing"
        return "valid" if self.load(token, log_path) is not None else "stale"

    def save(self, token: str, files: Sequence, record: dict) -> None:
        # real paths, so the entry is valid from any working directory (see scoring._file_stats)
        files = [os.path.realpath(f) for f in files]
        arrays = {k: np.asarray(v) for k, v in record.items()}
        arrays["__source_files__"] = np.asarray([str(f) for f in files])
        arrays["__source_hash__"] = np.asarray(source_hash(files))
        fd, tmp = tempfile.mkstemp(dir=self.dir, prefix=f".{token}.", suffix=".npz")
        try:
            with os.fdopen(fd, "wb") as f:
                np.savez(f, **arrays)
            os.replace(tmp, self.path(token))
        except BaseException:
            if os.path.exists(tmp):
                os.unlink(tmp)
            raise


def _atomic_write_bytes(path: Path, data: bytes) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.replace(tmp, path)


_SKIPPED = {"count": 0}
_SKIP_LOCK = threading.Lock()


def _note_skip(token, err) -> None:
    with _SKIP_LOCK:
        _SKIPPED["count"] += 1
        n = _SKIPPED["count"]
    print(f"[resad_jax.data] skipping bad scene {token}: {err} ({n} skipped in process {os.getpid()})",
          file=sys.stderr, flush=True)


def load_record(loader, token: str, data_config, cache: FeatureCache | None = None) -> tuple[dict, str]:
    """(compact record, what) for one scene; what = 'built' / 'reused' / 'rebuilt'.

    Raises SceneDataError naming the token, its log file and the cause.
    """
    log = _scene_log_path(loader, token)
    try:
        what = "built"
        if cache is not None:
            rec = cache.load(token, log)
            if rec is not None:
                return rec, "reused"
            if cache.path(token).exists():
                what = "rebuilt"
        scene = loader.load(token)
        rec = F.compact_sample(scene, data_config)
        if cache is not None:
            cache.save(token, scene_source_files(loader, scene), rec)
        return rec, what
    except SceneDataError:
        raise
    except Exception as e:  # noqa: BLE001 - re-raised with the token and file
        raise SceneDataError(f"scene {token} (log {log}): {type(e).__name__}: {e}") from e


def zero_sample(data_config) -> dict:
    """A sample of zeros with the batch layout (used for eval padding)."""
    c = data_config
    return {
        "camera": np.zeros((c.camera_height, c.camera_width, 3), np.float32),
        "lidar_bev": np.zeros((c.lidar_resolution, c.lidar_resolution, 1), np.float32),
        "ego_status": np.zeros(8, np.float32),
        "trajectory": np.zeros((8, 3), np.float32),
        "agent_states": np.zeros((c.num_agents, 5), np.float32),
        "agent_labels": np.zeros(c.num_agents, bool),
        "bev_semantic": np.zeros((c.bev_height, c.bev_width), np.int32),
    }


# =============================================================================================
# grain transforms (picklable callables, sent to the workers)
# =============================================================================================


@dataclasses.dataclass
class _TrainPositions:
    """Host sample k -> dataset index of global position k * P + h (epoch-wise seeded permutation)."""

    num_scenes: int
    seed: int
    process_index: int
    process_count: int

    @functools.lru_cache(maxsize=4)  # noqa: B019 - tiny, per-process
    def _perm(self, epoch: int) -> np.ndarray:
        return np.random.default_rng((self.seed, epoch)).permutation(self.num_scenes)

    def __hash__(self):
        return hash((self.num_scenes, self.seed, self.process_index, self.process_count))

    def __call__(self, k) -> int:
        p = int(k) * self.process_count + self.process_index
        epoch, i = divmod(p, self.num_scenes)
        return int(self._perm(epoch)[i])


@dataclasses.dataclass
class _EvalPositions:
    num_scenes: int
    process_index: int
    process_count: int

    def __call__(self, k) -> int:
        i = int(k) * self.process_count + self.process_index
        return i if i < self.num_scenes else -1


@dataclasses.dataclass
class _LoadSample:
    loader: Any
    tokens: list
    data_config: Any
    cache_root: str | None
    skip_bad_scenes: bool

    def __post_init__(self):
        self._cache = None

    def __getstate__(self):
        d = dict(self.__dict__)
        d["_cache"] = None
        return d

    def __setstate__(self, d):
        self.__dict__.update(d)

    def _get_cache(self):
        if self.cache_root and self._cache is None:
            self._cache = FeatureCache(self.cache_root, self.data_config)
        return self._cache

    def __call__(self, index):
        index = int(index)
        if index < 0:
            out = zero_sample(self.data_config)
            out["mask"] = np.asarray(False)
            out["index"] = np.asarray(-1, np.int32)
            return out
        token = self.tokens[index]
        try:
            rec, _ = load_record(self.loader, token, self.data_config, self._get_cache())
        except SceneDataError as e:
            if self.skip_bad_scenes:
                _note_skip(token, e)
                return None
            raise
        out = F.expand_record(rec, self.data_config)
        out["bev_semantic"] = np.asarray(out["bev_semantic"], np.int32)
        out["mask"] = np.asarray(True)
        out["index"] = np.asarray(index, np.int32)
        return out


def _not_none(x) -> bool:
    return x is not None


# =============================================================================================
# Pipeline
# =============================================================================================


def _process_info(process_index, process_count):
    if process_index is None or process_count is None:
        import jax

        process_index = jax.process_index() if process_index is None else process_index
        process_count = jax.process_count() if process_count is None else process_count
    if not 0 <= process_index < process_count:
        raise ValueError(f"process_index {process_index} is not in [0, process_count={process_count})")
    return int(process_index), int(process_count)


def make_loader(config, split: str | None = None, train: bool = True):
    """SceneLoader for `split` with the config's scene filter (= `navsim.loader_from_config`)."""
    return loader_from_config(config, split, train)


class Pipeline:
    """An iterable over batches (see module docstring). `tokens`: the scenes, `num_batches` (eval / finite)."""

    def __init__(self, dataset, tokens, batch_size, num_batches, train):
        self.dataset = dataset
        self.tokens = tokens
        self.batch_size = batch_size
        self.num_batches = num_batches
        self.train = train

    def __iter__(self):
        return iter(self.dataset)

    def __len__(self):
        if self.num_batches is None:
            raise TypeError("an infinite training pipeline has no length (pass num_epochs)")
        return self.num_batches


def make_pipeline(
    config,
    split: str | None = None,
    *,
    train: bool | None = None,
    loader=None,
    tokens: Sequence[str] | None = None,
    batch_size: int | None = None,
    seed: int | None = None,
    num_epochs: int | None = None,
    num_workers: int | None = None,
    prefetch_buffer_size: int | None = None,
    cache_dir: str | None = None,
    skip_bad_scenes: bool | None = None,
    process_index: int | None = None,
    process_count: int | None = None,
    read_threads: int | None = None,
) -> Pipeline:
    """The grain pipeline for `split` ("train" or one of the config's split names; see module docstring).

    config: the full `Config` (uses `config.data`). train: shuffled / dropping the remainder (default:
    split == data.train_split). batch_size: global batch (default data.batch_size), divided by
    process_count. loader / tokens: override the SceneLoader / the scene list. Others default to
    config.data fields. process_index / process_count default to jax.process_index() / process_count().
    read_threads: grain read threads per process (default 2; each worker process has its own),
    prefetching `prefetch_buffer_size` batches. Raises EmptyDatasetError when no scene is selected.
    """
    import grain

    d = config.data if hasattr(config, "data") else config
    F.check_agent_classes(getattr(d, "agent_classes", ("vehicle",)))  # once, not per scene (skip_bad_scenes)
    if split is None:
        split = d.train_split if (train is None or train) else d.test_split
    if train is None:
        train = split == d.train_split
    process_index, process_count = _process_info(process_index, process_count)
    if loader is None:
        loader = make_loader(config, split, train)
    tokens = list(loader.tokens if tokens is None else tokens)
    n = len(tokens)
    if n == 0:
        raise EmptyDatasetError(
            f"split {split!r} under {getattr(loader, 'data_root', '?')} has zero scenes with this scene filter"
        )
    batch_size = d.batch_size if batch_size is None else int(batch_size)
    if batch_size % process_count:
        raise ValueError(f"batch_size {batch_size} is not divisible by process_count {process_count}")
    bs = batch_size // process_count
    if bs <= 0:
        raise ValueError(f"batch_size must be positive, got {batch_size}")
    seed = d.shuffle_seed if seed is None else seed
    num_workers = d.num_workers if num_workers is None else num_workers
    prefetch = d.prefetch_buffer_size if prefetch_buffer_size is None else prefetch_buffer_size
    cache_dir = feature_cache_dir(d) if cache_dir is None else (cache_dir or None)
    skip = d.skip_bad_scenes if skip_bad_scenes is None else skip_bad_scenes

    if train:
        if num_epochs is None:
            length = 2**62 // process_count
            num_batches = None
        else:
            length = (n * num_epochs) // process_count  # same on every host (tail < P samples dropped)
            num_batches = length // bs
            if num_batches == 0:
                raise EmptyDatasetError(
                    f"split {split!r}: {n} scenes x {num_epochs} epochs give no full batch of {bs} on host "
                    f"{process_index}/{process_count}"
                )
        ds = grain.MapDataset.range(length).map(_TrainPositions(n, int(seed), process_index, process_count))
    else:
        per_host = -(-n // process_count)
        length = -(-per_host // bs) * bs
        num_batches = length // bs
        ds = grain.MapDataset.range(length).map(_EvalPositions(n, process_index, process_count))
    ds = ds.map(_LoadSample(loader, tokens, d, str(cache_dir) if cache_dir else None, bool(skip)))
    threads = 2 if read_threads is None else max(1, int(read_threads))
    if skip:
        # Filtering happens on the element stream, so batch composition then depends on num_workers.
        read = grain.ReadOptions(num_threads=threads, prefetch_buffer_size=max(1, int(prefetch)) * bs)
        it = ds.to_iter_dataset(read).filter(_not_none).batch(bs, drop_remainder=train)
    else:
        # Batches are formed on the index domain: identical batches for any num_workers.
        read = grain.ReadOptions(num_threads=threads, prefetch_buffer_size=max(1, int(prefetch)))
        it = ds.batch(bs, drop_remainder=train).to_iter_dataset(read)
    if num_workers and num_workers > 0:
        it = it.mp_prefetch(grain.MultiprocessingOptions(num_workers=int(num_workers),
                                                         per_worker_buffer_size=max(1, int(prefetch))))
    return Pipeline(it, tokens, bs, num_batches, train)


# =============================================================================================
# Cache building
# =============================================================================================


class CacheReport(S.CacheReport):
    """The feature cache's build report (the counters are `scoring.CacheReport`'s)."""

    def __str__(self) -> str:
        return (f"feature cache {self.directory}: {self.total} scenes, {self.built} built, {self.reused} reused, "
                f"{self.rebuilt} rebuilt (source files changed), {self.failed} failed, {self.seconds:.1f} s"
                + self._failure_lines())


def build_cache(config, split: str | None = None, *, loader=None, tokens=None, cache_dir=None,
                skip_bad_scenes: bool | None = None, train: bool = True, verbose: bool = True) -> CacheReport:
    """Fills the feature cache for a split incrementally (valid entries are reused) and reports.

    Raises EmptyDatasetError on zero scenes, SceneDataError on the first bad scene unless
    skip_bad_scenes (then the failures are counted and listed in the report).
    """
    d = config.data if hasattr(config, "data") else config
    cache_dir = cache_dir or feature_cache_dir(d)
    if not cache_dir:
        raise ValueError("build_cache: no cache directory (set data.cache_dir or data.feature_cache, or pass cache_dir)")
    skip = d.skip_bad_scenes if skip_bad_scenes is None else skip_bad_scenes
    if loader is None:
        loader = make_loader(config, split, train)
    tokens = list(loader.tokens if tokens is None else tokens)
    if not tokens:
        raise EmptyDatasetError(f"split {split!r}: zero scenes, nothing to cache")
    cache = FeatureCache(cache_dir, d)
    rep = CacheReport(total=len(tokens), directory=str(cache.dir))
    t0 = time.perf_counter()
    for tok in tokens:
        try:
            _, what = load_record(loader, tok, d, cache)
        except SceneDataError as e:
            if not skip:
                raise
            rep.failed += 1
            rep.failures.append((tok, str(e)))
            continue
        setattr(rep, what, getattr(rep, what) + 1)
    rep.seconds = time.perf_counter() - t0
    if verbose:
        print(rep, flush=True)
    return rep


# =============================================================================================
# CLI: python -m resad_jax.data.pipeline --config configs/resad_navsim.py --split trainval --cache-dir /cache
# =============================================================================================


def main(argv=None) -> int:
    """Build / refresh the feature cache and the scoring cache of a split; print the reports (exit 1 on failures)."""
    import argparse

    ap = argparse.ArgumentParser(prog="python -m resad_jax.data.pipeline",
                                 description="Fill the on-disk feature cache and scoring-scene cache (with "
                                             "PDM-Closed's reference poses) of a split incrementally (valid "
                                             "entries are reused).")
    ap.add_argument("--config", required=True, help="config file (configs/*.py or a .json)")
    ap.add_argument("--split", default=None, help="split name (default: data.train_split)")
    ap.add_argument("--eval", action="store_true", help="use the test scene filter (data.test_scene_filter)")
    ap.add_argument("--cache-dir", default=None, help="default: data.cache_dir (scoring cache: else $RESAD_CACHE_DIR "
                                                      "or ~/.cache/resad_jax)")
    ap.add_argument("--skip-bad-scenes", action="store_true")
    what = ap.add_mutually_exclusive_group()
    what.add_argument("--features-only", action="store_true", help="only the feature cache")
    what.add_argument("--scoring-only", action="store_true", help="only the scoring-scene cache")
    ap.add_argument("--workers", type=int, default=None,
                    help="processes building scoring scenes (default: the CPU count; 0 = in this process)")
    ap.add_argument("--no-progress", action="store_true")
    ap.add_argument("--no-references", action="store_true",
                    help="do not compute PDM-Closed's reference poses into the scoring cache (by default they "
                         "are, for scoring.version and evaluation.version: one compile of PDM-Closed here "
                         "instead of one inside every scoring program)")
    ap.add_argument("overrides", nargs="*", help="dotted config overrides, e.g. data.data_root=/data/navsim")
    args = ap.parse_args(argv)
    config = load_config(args.config, args.overrides)
    failed = 0
    try:
        loader = make_loader(config, args.split, not args.eval)
        if not args.scoring_only:
            cache_dir = args.cache_dir or feature_cache_dir(config.data)
            if not cache_dir:
                raise ValueError("no feature-cache directory: pass --cache-dir or set data.cache_dir or "
                                 "data.feature_cache=true (or --scoring-only)")
            rep = build_cache(config, args.split, loader=loader, cache_dir=cache_dir, train=not args.eval,
                              skip_bad_scenes=args.skip_bad_scenes or None)
            failed += rep.failed
        if not args.features_only:
            srep = S.build_scoring_cache(config, args.split, loader=loader, cache_dir=args.cache_dir,
                                         workers=args.workers, progress=not args.no_progress,
                                         skip_bad_scenes=args.skip_bad_scenes or None, train=not args.eval)
            print(srep, flush=True)
            failed += srep.failed
            if not args.no_references:
                bad = {t for t, _ in srep.failures}
                cache = S.ScoringCache(S.default_cache_root(config, args.cache_dir), config)
                rrep = S.build_references(cache, [t for t in loader.tokens if t not in bad],
                                          S.reference_versions(config), progress=not args.no_progress,
                                          label=loader.split)
                print(rrep, flush=True)
    except (EmptyDatasetError, SceneDataError, S.ScoringSceneError, ValueError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
