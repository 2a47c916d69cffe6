"""The ranker stage from a cache of scored candidates (training.ranker_source="cached").

At the start of the ranker stage, `load_or_build_ranker_cache` samples `training.ranker_draws` draws
of K_train candidates per train scene (or per scene of the held-out train logs,
`training.ranker_holdout`) from the frozen body, scores them with the jnp PDM scorer and saves them in
`<workdir>/ranker_cache.npz`; the stage's steps then train the ranker alone on minibatches of that cache
(`cached_ranker_batch`, `make_cached_ranker_step`; in one process the cache sits on the device and
each step gathers its rows in the program: `make_cached_ranker_device_step`), and its validations re-rank cached validation
candidates (`build_validation_cache`, `validate_from_cache`). `make_candidate_program` is the one
jitted program both caches draw with.
"""

from __future__ import annotations

import dataclasses
import os
import sys
import time
from pathlib import Path
from typing import Mapping

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from resad_jax import config as config_lib
from resad_jax.model.ranker import CANDIDATE_KEY_MASK, ranker_key_mask, selection_score, summarize_picks
from resad_jax.pdm import score as pdm_score
from resad_jax.pdm.tables import SCORE_KEY
from resad_jax.training import state as state_lib
from resad_jax.training import step as step_lib
from resad_jax.training.losses import ranker_ensemble_loss, ranker_imitation_targets
from resad_jax.training.sharding import batch_sharding
from resad_jax.training.state import RANKER_CACHE_FILE, VOCABULARY_FILE

RANKER_CONTEXT_KEYS = ("scene_tokens", "ego_status", "agent_tokens", "bev_feature", "agent_states", "agent_logits")


def ranker_context_keys(config) -> tuple[str, ...]:
    """The encoder outputs the ranker reads (`ranker.context`)."""
    if config.ranker.context != "perception":
        return ("scene_tokens", "ego_status")
    return (RANKER_CONTEXT_KEYS + (("bev_semantic_logits",) if config.ranker.semantic_at_waypoints else ())
            + (("lidar_occupancy",) if config.ranker.lidar_at_waypoints else ()))


_CANDIDATE_PROGRAMS: dict = {}


def make_candidate_program(config, model, num_modes: int, num_steps: int, version: str | None = None):
    """jit((variables, features, trajectory [B, T, 3], scoring, prnorm, key) -> dict) with the body frozen:
    `context` (the ranker's inputs from the encoder, eval mode), `candidates` [B, K, T, 3] (K samples,
    DDIM `num_steps`, drawn exactly as `plan` draws them for that key), `imitation` [B, K] (soft
    targets), `targets` {metric: [B, K]} (the jnp PDM scorer's sub-scores, `scoring.version`) and `score`
    [B, K] (PDMS / EPDMS of `version`, default `scoring.version`): what one online ranker step computes
    before the ranker, and what a validation computes before ranking. One program per (model, K, steps,
    versions), shared by the train cache and the validation cache when their shapes agree."""
    names = step_lib.ranker_metric_names(config)  # looked up in step, where a test may replace it
    train_version = config.scoring.version
    version = version or train_version
    keys = tuple(getattr(model, "ranker_context_keys", None) or ranker_context_keys(config))
    cache_key = (id(model), config_lib.config_hash(config), num_modes, num_steps, version)
    if cache_key in _CANDIDATE_PROGRAMS:
        return _CANDIDATE_PROGRAMS[cache_key][1]

    def fn(variables, features, trajectory, scoring, prnorm, key):
        ctx, _ = model.encode(variables, features, train=False, key=None)
        sample = model.sample(variables, ctx, features["ego_status"], key, num_modes, num_steps, prnorm)
        cands = sample["candidates"]
        scores = pdm_score.score_candidates(scoring, cands, train_version)
        final = scores if version == train_version else pdm_score.score_candidates(scoring, cands, version)
        out = {"context": {k: ctx[k] for k in keys}, "candidates": cands,
               "imitation": ranker_imitation_targets(config, cands[..., :2], trajectory[..., :2], scores),
               "targets": {n: scores[n] for n in names}, "score": final.get(SCORE_KEY[version])}
        if "mode_logits" in sample:
            out["mode_logits"] = sample["mode_logits"]
        return out

    if len(_CANDIDATE_PROGRAMS) > 4:
        _CANDIDATE_PROGRAMS.clear()
    _CANDIDATE_PROGRAMS[cache_key] = (model, jax.jit(fn))  # the model is kept so its id stays unique
    return _CANDIDATE_PROGRAMS[cache_key][1]


def build_validation_cache(config, variables, prnorm, data, model) -> dict:
    """Candidates, context and scores of the validation scenes (this process's share) drawn exactly as
    `evaluation.validate` draws them (same keys, K_infer, DDIM steps, metric version), for validations
    of the ranker stage, where only the ranker changes: {"context", "candidates", "score" [S, K],
    "targets" {metric: [S, K]} (the ranker's sub-metric targets, `scoring.version`), "mode_logits" [S, K]
    (the decoder's per-mode score, when the model gives one)}."""
    e = config.evaluation
    fn = make_candidate_program(config, model, e.k_infer, e.num_steps, e.version)
    key = jax.random.PRNGKey(config.training.seed)
    parts = []
    for bi, (batch, _toks, mask) in enumerate(data.eval_batches(config.data.val_split, e.batch_size,
                                                                config.training.eval_max_scenes)):
        feats = {k: jnp.asarray(batch[k]) for k in step_lib.FEATURE_KEYS}
        out = fn(variables, feats, jnp.asarray(batch["trajectory"]), batch["scoring"], prnorm, jax.random.fold_in(key, bi))
        keep = np.asarray(mask, bool)
        out = jax.device_get({k: out[k] for k in ("context", "candidates", "score", "targets", "mode_logits")
                              if k in out})
        parts.append(jax.tree.map(lambda x: np.asarray(x)[keep], out))
    return jax.tree.map(lambda *xs: np.concatenate(xs), *parts)


def validate_from_cache(config, variables, cache: dict, model) -> dict:
    """`evaluation.validate`'s summary (`summarize_picks`) from a `build_validation_cache`: the ranker ranks
    the cached candidates, each pick's score is read from the cached scores (the decoder's pick from the
    cached per-mode scores)."""
    selections = {}
    if len(cache["candidates"]) and config.ranker.enabled:
        logits = model.rank(variables, jnp.asarray(cache["candidates"]), jax.tree.map(jnp.asarray, cache["context"]),
                            train=False, key=None)
        select = getattr(model, "selection", None)
        selections["ranker"] = np.asarray(selection_score(logits, config) if select is None else select(logits))
    elif config.ranker.enabled:
        selections["ranker"] = np.zeros(np.shape(cache["score"]))
    if "mode_logits" in cache:
        selections["decoder"] = np.asarray(cache["mode_logits"])
    return summarize_picks(config, cache["score"], selections)


def _flatten_cache(tree: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in tree.items():
        if isinstance(v, dict):
            out.update(_flatten_cache(v, f"{prefix}{k}/"))
        else:
            out[prefix + k] = v
    return out


def _unflatten_cache(flat: Mapping[str, np.ndarray]) -> dict:
    out: dict = {}
    for k, v in flat.items():
        node = out
        *parents, leaf = k.split("/")
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = v
    return out


def ranker_scene_batches(config, data, batch_size: int):
    """(eval-style batches, number of scenes, what they are) the cached ranker stage draws candidates on:
    the held-out train logs (training.ranker_holdout > 0, the source's `ranker_batches`) or the whole
    train split."""
    split = config.data.train_split
    if config.training.ranker_holdout > 0:
        if not hasattr(data, "ranker_batches"):
            raise ValueError(f"training.ranker_holdout={config.training.ranker_holdout} needs a data source that "
                             f"holds train logs out (resad_jax.data.source.NavsimSource); {type(data).__name__} "
                             "has no ranker_batches")
        return (data.ranker_batches(batch_size), data.num_ranker_scenes,
                f"the train logs held out for the ranker (split {split!r})")
    return data.eval_batches(split, batch_size), data.num_scenes(split), f"the train split {split!r}"


def trajectory_vocabulary(trajectories: np.ndarray, size: int, seed: int = 0, iterations: int = 30) -> np.ndarray:
    """`size` k-means centres of expert trajectories [N, T, 3] (ego frame: x, y, heading) -> [size, T, 3]
    float32: k-means++ seeding (numpy Generator `seed`), then Lloyd iterations on the flattened (x, y)
    of all T poses (squared metres); a centre's heading is the circular mean of its members'. A centre
    that loses all members keeps its place. Deterministic for a given input and seed."""
    x = np.asarray(trajectories, np.float64)
    if x.ndim != 3 or x.shape[-1] != 3:
        raise ValueError(f"trajectory_vocabulary: expected expert trajectories [N, T, 3], got {x.shape}")
    n = len(x)
    if not 1 <= size <= n:
        raise ValueError(f"ranker.vocabulary_size={size} k-means centres need between 1 and the {n} train "
                         "trajectories available")
    pts = x[..., :2].reshape(n, -1)
    rng = np.random.default_rng((seed, 0x564F4342))  # "VOCB"
    idx = [int(rng.integers(n))]
    d2 = np.sum((pts - pts[idx[0]]) ** 2, axis=1)
    for _ in range(1, size):
        p = d2 / d2.sum() if d2.sum() > 0 else np.full(n, 1.0 / n)
        idx.append(int(rng.choice(n, p=p)))
        d2 = np.minimum(d2, np.sum((pts - pts[idx[-1]]) ** 2, axis=1))
    centres = pts[idx].copy()

    def nearest(c):  # in chunks, |p|^2 - 2 p.c + |c|^2: memory stays O(chunk x size) at navtrain's N
        out = np.empty(n, np.int64)
        cc = np.sum(c * c, axis=1)
        for lo in range(0, n, 4096):
            p = pts[lo:lo + 4096]
            out[lo:lo + 4096] = np.argmin(cc[None, :] - 2.0 * p @ c.T, axis=1)
        return out

    def member_means(assign, values, fallback):
        sums = np.zeros((size,) + values.shape[1:])
        np.add.at(sums, assign, values)
        counts = np.bincount(assign, minlength=size).reshape((size,) + (1,) * (values.ndim - 1))
        return np.where(counts > 0, sums / np.maximum(counts, 1), fallback)

    for _ in range(iterations):
        centres = member_means(nearest(centres), pts, centres)
    assign = nearest(centres)
    t = x.shape[1]
    h = x[..., 2]
    sin = member_means(assign, np.sin(h), np.sin(x[idx, :, 2]))
    cos = member_means(assign, np.cos(h), np.cos(x[idx, :, 2]))
    heading = np.arctan2(sin, cos)
    return np.concatenate([centres.reshape(size, t, 2), heading[..., None]], -1).astype(np.float32)


def _vocabulary_program(config):
    """jit((scoring, vocabulary [V, T, 3], trajectory [B, T, 3]) -> {"targets": {metric: [B, V]}, "score":
    [B, V]}): the vocabulary's sub-scores in each of the B scenes of the batch (the ranker's metric targets; PDMS / EPDMS of
    `scoring.version`)."""
    names = step_lib.ranker_metric_names(config)
    version = config.scoring.version

    def fn(scoring, vocab, trajectory):
        b = trajectory.shape[0]
        scores = pdm_score.score_candidates(scoring, jnp.broadcast_to(vocab, (b,) + vocab.shape), version)
        return {"targets": {n: scores[n] for n in names}, "score": scores.get(SCORE_KEY[version])}

    return jax.jit(fn)


def _append_vocabulary(config, out: dict, vocab: jax.Array, scored: dict, trajectory: jax.Array) -> dict:
    """A cache draw `out` with the scene's scored vocabulary [V, T, 3] appended after its K candidates,
    and the imitation targets recomputed over all K + V (`ranker_imitation_targets`)."""
    vocab = jnp.broadcast_to(vocab, (out["candidates"].shape[0],) + vocab.shape)
    cands = jnp.concatenate([out["candidates"], vocab], axis=1)
    targets = {n: jnp.concatenate([out["targets"][n], scored["targets"][n]], axis=1) for n in out["targets"]}
    scores = dict(targets)
    if out.get("score") is not None and scored.get("score") is not None:
        scores[SCORE_KEY[config.scoring.version]] = jnp.concatenate([out["score"], scored["score"]], axis=1)
    imitation = ranker_imitation_targets(config, cands[..., :2], trajectory[..., :2], scores)
    return dict(out, candidates=cands, targets=targets, imitation=imitation)


def ranker_vocabulary(config, data) -> np.ndarray | None:
    """The `ranker.vocabulary_size` k-means trajectories of the train split's expert futures
    (`trajectory_vocabulary` of `data.fit_batches()`, seeded by training.seed), or None at 0."""
    size = int(config.ranker.vocabulary_size)
    if size < 0:
        raise ValueError(f"ranker.vocabulary_size must be >= 0, got {size}")
    if size == 0:
        return None
    trajs = np.concatenate([np.asarray(b["trajectory"]) for b in data.fit_batches()])
    return trajectory_vocabulary(trajs, size, seed=config.training.seed)


def build_ranker_cache(config, variables, prnorm, data, model, *, seed: int = 0, progress: bool = True) -> dict:
    """Scored candidates of every train scene (this process's share; with training.ranker_holdout > 0
    only the held-out logs' scenes, `ranker_scene_batches`), `training.ranker_draws` draws of
    K_train candidates each (fresh noise and IRP draws per draw), as host arrays [N * draws, ...]:
    {"context": {...}, "candidates", "imitation", "targets": {metric: ...}}.

    With `ranker.vocabulary_size` = V > 0 every row also holds the V k-means trajectories of the train
    split's expert futures (`ranker_vocabulary`; the same V in every scene, scored once per scene) after
    its K candidates, so the ranker also learns from trajectories the body would not draw on a scene it
    was fit to (Hydra-MDP / GTRS score such a fixed vocabulary): [N * draws, K + V, ...], the imitation
    targets over all K + V (the vocabulary itself is `ranker_vocabulary(config, data)`). Validation and
    inference rank the body's K candidates alone."""
    t, e = config.training, config.evaluation
    if t.ranker_draws < 1:
        raise ValueError(f"training.ranker_draws must be >= 1 with ranker_source='cached', got {t.ranker_draws}")
    vocab = ranker_vocabulary(config, data)
    batches, num_scenes, where = ranker_scene_batches(config, data, e.batch_size)
    fn = make_candidate_program(config, model, t.num_modes, e.num_steps)
    if vocab is not None:
        vocab = jnp.asarray(vocab)  # on the device once
        score_vocab = _vocabulary_program(config)
        append = jax.jit(lambda out, v, sc, traj: _append_vocabulary(config, out, v, sc, traj))
    base = jax.random.fold_in(jax.random.PRNGKey(seed), 0x52414E4B)  # "RANK"
    parts, t0, done = [], time.perf_counter(), 0
    total = t.ranker_draws * num_scenes
    # Each batch is read (sensors decoded, features built, scoring scenes stacked) once and sampled
    # `ranker_draws` times: the host work does not grow with the draws.
    for bi, (batch, _toks, mask) in enumerate(batches):
        feats = {k: jnp.asarray(batch[k]) for k in step_lib.FEATURE_KEYS}
        traj = jnp.asarray(batch["trajectory"])
        keep = np.asarray(mask, bool)
        if vocab is not None:  # the same V trajectories in every scene: scored once per batch, not per draw
            scored = score_vocab(batch["scoring"], vocab, traj)
        for d in range(t.ranker_draws):
            out = fn(variables, feats, traj, batch["scoring"], prnorm, jax.random.fold_in(jax.random.fold_in(base, d), bi))
            out = {k: out.get(k) for k in ("context", "candidates", "imitation", "targets", "score")}
            if vocab is not None:
                out = append(out, vocab, scored, traj)
            out = {k: out[k] for k in ("context", "candidates", "imitation", "targets")}
            parts.append(jax.tree.map(lambda x: np.asarray(x)[keep], jax.device_get(out)))
            done += int(keep.sum())
        if progress and jax.process_index() == 0:
            rate = done / max(time.perf_counter() - t0, 1e-9)
            sys.stderr.write(f"\r[train] ranker cache: {done}/{total} scene draws scored ({t.ranker_draws} per "
                             f"scene), {rate:.1f} draws/s   ")
    if progress and jax.process_index() == 0:
        sys.stderr.write("\n")
    if not parts:
        raise ValueError(f"ranker cache: {where} gave no scenes")
    return jax.tree.map(lambda *xs: np.concatenate(xs), *parts)


def load_or_build_ranker_cache(workdir: Path, config, variables, prnorm, data, model, plan: state_lib.StepPlan,
                               progress: bool = True) -> tuple[dict, float]:
    """The ranker cache of this workdir (built at the start of the ranker stage and saved in
    `<workdir>/ranker_cache.npz`, so a resumed run does not rebuild it), keyed by the config hash and
    the diffusion-stage length (the frozen body it was sampled from). Returns (cache, build seconds;
    0 when loaded)."""
    path = Path(workdir) / (RANKER_CACHE_FILE if jax.process_count() == 1
                            else f"ranker_cache.p{jax.process_index()}.npz")
    # What the cached candidates depend on: everything but the ranker stage's length and the loop's
    # bookkeeping (so a longer ranker stage, another ranker clip or selection weights reuse the cache).
    t = config.training
    key_config = dataclasses.replace(config, training=dataclasses.replace(
        t, ranker_steps=0, eval_every_steps=0, log_every_steps=0, checkpoint_every_steps=0, keep_checkpoints=0,
        ranker_grad_clip_norm=0.0),
        ranker=dataclasses.replace(config.ranker, **{f"weight_{m}": 0.0 for m in
                                                     ("imitation", "nc", "dac", "ep", "ttc", "c", "ddc", "tlc", "lk")}))
    key = f"{config_lib.config_hash(key_config)}:{plan.diffusion_steps}"
    if path.exists():
        try:
            with np.load(path, allow_pickle=False) as z:
                if str(z["__key__"]) == key:
                    cache = _unflatten_cache({k: z[k] for k in z.files if k != "__key__"})
                    save_vocabulary(workdir, config, cache)
                    return cache, 0.0
            print(f"[train] {path} was built for another config or diffusion stage; rebuilding", file=sys.stderr)
        except (OSError, ValueError, KeyError) as err:
            print(f"[train] {path} is unreadable ({err}); rebuilding", file=sys.stderr)
    t0 = time.perf_counter()
    cache = build_ranker_cache(config, variables, prnorm, data, model, seed=config.training.seed, progress=progress)
    seconds = time.perf_counter() - t0
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(tmp, __key__=np.asarray(key), **_flatten_cache(cache))
    os.replace(tmp, path)
    save_vocabulary(workdir, config, cache)
    n = len(cache["candidates"])
    if jax.process_index() == 0:
        print(f"[train] ranker cache: {n} scene draws x {cache['candidates'].shape[1]} candidates in {seconds:.1f} s "
              f"-> {path}", file=sys.stderr, flush=True)
    return cache, seconds


def save_vocabulary(workdir: Path, config, cache: dict) -> None:
    """`<workdir>/vocabulary.npy` from a ranker cache (`state.write_cache_vocabulary`) when
    ranker.vocabulary_size > 0 and the file is not there yet (process 0 only)."""
    if int(config.ranker.vocabulary_size) and jax.process_index() == 0 and not (Path(workdir) / VOCABULARY_FILE).exists():
        state_lib.write_cache_vocabulary(workdir, config, cache["candidates"])


def cached_ranker_rows(num_rows: int, index: int, batch_size: int, seed: int) -> np.ndarray:
    """The cache rows of minibatch `index` (0-based within the ranker stage), int32 [batch_size]:
    consecutive slices of one random permutation per epoch (seeded by (seed, epoch)), so a resumed run
    continues the same sequence."""
    rows = np.empty(batch_size, np.int32)
    for j in range(batch_size):
        epoch, i = divmod(index * batch_size + j, num_rows)
        rows[j] = _epoch_permutation(seed, epoch, num_rows)[i]
    return rows


def cached_ranker_batch(cache: dict, index: int, batch_size: int, seed: int) -> dict:
    """Minibatch `index` of the cache (the rows of `cached_ranker_rows`), gathered on the host."""
    idx = cached_ranker_rows(len(cache["candidates"]), index, batch_size, seed)
    return jax.tree.map(lambda x: x[idx], cache)


_PERMS: dict = {}


def _epoch_permutation(seed: int, epoch: int, n: int) -> np.ndarray:
    k = (seed, epoch, n)
    if k not in _PERMS:
        if len(_PERMS) > 8:
            _PERMS.clear()
        _PERMS[k] = np.random.default_rng((seed, 0x52414E4B, epoch)).permutation(n)
    return _PERMS[k]


def cached_ranker_loss(params, batch_stats, batch, key, *, config, model):
    """(weighted ranker loss, its terms) of a `cached_ranker_batch`, the ranker's dropout on."""
    w = step_lib.loss_weights(config)
    context = batch["context"]
    mask = ranker_key_mask(config, batch["candidates"].shape[1], batch["candidates"].shape[0])
    if mask is not None:  # candidate attention: the vocabulary after the body's K_train is not a key
        context = dict(context, **{CANDIDATE_KEY_MASK: mask})
    logits = model.rank({"params": params, "batch_stats": batch_stats}, batch["candidates"], context,
                        train=True, key=key, members=True)
    terms = ranker_ensemble_loss(logits, batch["imitation"], batch["targets"],
                                 candidate_weights=batch.get("target_weights"))
    return sum(w[k] * v for k, v in terms.items()), terms


def _cached_ranker_update(config, tx, model):
    """(state, minibatch) -> (state, metrics): the ranker's forward (dropout on), loss and update."""

    def update(state: state_lib.TrainState, batch):
        key = jax.random.fold_in(state.rng, state.step)
        (total, terms), grads = jax.value_and_grad(cached_ranker_loss, has_aux=True)(
            state.params, state.batch_stats, batch, key, config=config, model=model)
        updates, opt_state = tx.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        metrics = dict(terms, loss=total, grad_norm=optax.tree.norm(grads))
        return state.replace(step=state.step + 1, params=params, opt_state=opt_state), metrics

    return update


def make_cached_ranker_step(config, tx, mesh: Mesh, state_shard, model, donate: bool = True):
    """The jitted ranker-stage step on a cached minibatch (`cached_ranker_batch`, sharded): the ranker's
    forward (dropout on) and loss only; same optimizer and metrics as the online ranker step."""
    rep = NamedSharding(mesh, P())
    return jax.jit(_cached_ranker_update(config, tx, model), in_shardings=(state_shard, batch_sharding(mesh)),
                   out_shardings=(state_shard, rep), donate_argnums=(0,) if donate else ())


def make_cached_ranker_device_step(config, tx, mesh: Mesh, state_shard, model, cache: dict,
                                   donate: bool = True):
    """The cached ranker step with the cache on the device: `step(state, rows)` gathers minibatch
    `rows` (`cached_ranker_rows`) inside the jitted program, so a step costs the host no numpy gather
    and no minibatch transfer (on a 2-core CPU those ran on the cores the ~14 ms step needs: the loop
    reached 71 % of the step alone). One process only: with several, each holds its own cache rows,
    and `make_cached_ranker_step` on host-gathered minibatches is the path. The whole cache is put on
    the device once (replicated); it must fit there (the tiny config's: 104 MB on the README dataset,
    259 MB on the benchmark preset; `ranker_source`
    defaults to "online", which keeps no cache)."""
    if jax.process_count() != 1:
        raise ValueError("make_cached_ranker_device_step: one process only (use make_cached_ranker_step)")
    rep = NamedSharding(mesh, P())
    data = batch_sharding(mesh)
    on_device = jax.device_put(cache, rep)
    update = _cached_ranker_update(config, tx, model)

    def step_fn(state, table, rows):
        batch = jax.tree.map(lambda x: jax.lax.with_sharding_constraint(x[rows], data), table)
        return update(state, batch)

    jitted = jax.jit(step_fn, in_shardings=(state_shard, rep, rep), out_shardings=(state_shard, rep),
                     donate_argnums=(0,) if donate else ())
    return lambda state, rows: jitted(state, on_device, rows)

