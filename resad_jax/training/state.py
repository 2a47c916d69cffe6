"""The train state and what builds it: the lowest module of `resad_jax.training`.

`TrainState` (the pytree a checkpoint holds), `StepPlan` / `make_step_plan` (how many steps each
stage runs), the optimizer (`make_optimizer`: AdamW + warm-up/cosine per parameter group, gated per
stage, clipped per group; see the `resad_jax.training` package's docstring), `create_train_state`
and `abstract_train_state` (its shapes and dtypes without computing it: the target a strict restore
compares with).

Why a module of its own: training writes these states, checkpoint restores into them, and
evaluation loads them; this module imports nothing of the rest of training, so the train step and the
ranker caches import it as checkpoint does (the direction is model -> training (state first) ->
checkpoint -> evaluation -> experiment; importing it runs the package's `__init__`, which loads the
rest of training, all below checkpoint). The model factory they share is
`resad_jax.model.factory.default_model` and the batched candidate scorer
`resad_jax.pdm.score.score_candidates`.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from resad_jax.residual import PRNormStats

# Files of a training workdir that the layers above the training package read (checkpoint, evaluation):
# the ranker stage's cache of scored candidates (`training.ranker_cache`) and the ranker vocabulary
# [V, T, 3] beside it (`ranker.vocabulary_size` k-means trajectories; an export carries it, and
# `evaluation.vocabulary` ranks it at inference).
RANKER_CACHE_FILE = "ranker_cache.npz"
VOCABULARY_FILE = "vocabulary.npy"


def write_cache_vocabulary(workdir, config, candidates, where: str = "ranker cache") -> np.ndarray:
    """The ranker vocabulary [V, T, 3] of ranker-cache candidates [N, K_train + V, T, 3] (the columns after
    the body's K_train = training.num_modes; the same V in every row), written to
    `<workdir>/vocabulary.npy` unless the file is there. A ValueError naming `where` when the rows hold no
    vocabulary of ranker.vocabulary_size."""
    v, k = int(config.ranker.vocabulary_size), int(config.training.num_modes)
    cands = np.asarray(candidates)
    if v == 0 or cands.ndim != 4 or cands.shape[1] != k + v or len(cands) == 0:
        raise ValueError(f"{where}: candidates {cands.shape}, expected [N, K_train + V = {k} + {v}, T, 3] with "
                         "ranker.vocabulary_size > 0")
    vocab = cands[0, k:].astype(np.float32)
    path = Path(workdir) / VOCABULARY_FILE
    if not path.exists():
        tmp = path.with_name(path.name + ".tmp.npy")
        np.save(tmp, vocab)
        os.replace(tmp, path)
    return vocab


def _gated(inner: optax.GradientTransformation, active_fn: Callable[[jax.Array], jax.Array]):
    """Applies `inner` only on steps where `active_fn(count)`; elsewhere zero updates, state unchanged."""

    def init(params):
        return (jnp.zeros([], jnp.int32), inner.init(params))

    def update(updates, state, params=None):
        count, inner_state = state
        active = active_fn(count)
        new_updates, new_inner = inner.update(updates, inner_state, params)
        new_updates = jax.tree.map(lambda u: jnp.where(active, u, jnp.zeros_like(u)), new_updates)
        new_inner = jax.tree.map(lambda n, o: jnp.where(active, n, o), new_inner, inner_state)
        return new_updates, (count + 1, new_inner)

    return optax.GradientTransformation(init, update)


def _schedule(peak: float, end: float, warmup_steps: int, total_steps: int):
    total_steps = max(int(total_steps), 1)
    warmup_steps = int(min(max(warmup_steps, 0), total_steps - 1))
    # DiffusionDrive's WarmupCosLR: linear warm-up from lr/3, cosine to min_lr.
    return optax.warmup_cosine_decay_schedule(peak / 3.0 if warmup_steps else peak, peak, warmup_steps,
                                              total_steps, end_value=end)


def param_labels(params) -> Any:
    """'ranker' for parameters under a path component containing 'ranker', else 'main'."""
    def label(path, _):
        names = [str(getattr(k, "key", getattr(k, "name", k))) for k in path]
        return "ranker" if any("ranker" in n.lower() for n in names) else "main"

    return jax.tree_util.tree_map_with_path(label, params)


@dataclasses.dataclass(frozen=True)
class StepPlan:
    """How many steps each stage runs and the warm-up length (all in optimizer steps)."""

    diffusion_steps: int
    ranker_steps: int
    warmup_steps: int

    @property
    def total_steps(self) -> int:
        return self.diffusion_steps + self.ranker_steps

    @property
    def final_stage(self) -> str:
        """The stage whose checkpoints compete for "best" (the one the exported model comes from)."""
        return "ranker" if self.ranker_steps > 0 else "diffusion"

    def stage(self, step: int) -> str:
        return "diffusion" if step < self.diffusion_steps else "ranker"


def make_step_plan(config, steps_per_epoch: int) -> StepPlan:
    t = config.training
    s1 = t.max_steps if t.max_steps > 0 else int(t.num_epochs * max(steps_per_epoch, 1))
    s2 = t.ranker_steps if config.ranker.enabled else 0
    if s1 < 1:
        raise ValueError(f"training.max_steps / num_epochs give {s1} diffusion steps; need >= 1")
    return StepPlan(s1, s2, int(round(t.warmup_epochs * max(steps_per_epoch, 1))))




def make_optimizer(config, params, plan: StepPlan) -> optax.GradientTransformation:
    """AdamW + warm-up/cosine per stage group; global-norm clipping per group (training.grad_clip_norm
    for the body, training.ranker_grad_clip_norm for the ranker; 0 = off)."""
    t = config.training
    s1, s2 = plan.diffusion_steps, plan.ranker_steps
    main = optax.adamw(_schedule(t.learning_rate, t.min_learning_rate, plan.warmup_steps, s1),
                       weight_decay=t.weight_decay)
    joint = config.ranker.stage == "joint"
    ranker_total = s1 + s2 if joint else s2
    ranker_warm = plan.warmup_steps if joint else min(plan.warmup_steps, max(s2 // 10, 0))
    ranker = optax.adamw(_schedule(t.learning_rate, t.min_learning_rate, ranker_warm, ranker_total),
                         weight_decay=t.weight_decay)
    groups = {
        "main": _gated(main, lambda c: c < s1),
        "ranker": _gated(ranker, (lambda c: c < s1 + s2) if joint else (lambda c: (c >= s1) & (c < s1 + s2))),
    }
    norms = {"main": t.grad_clip_norm, "ranker": t.ranker_grad_clip_norm}
    chain = [clip_by_group_norm(norms, param_labels(params))] if any(v > 0 for v in norms.values()) else []
    return optax.chain(*chain, optax.multi_transform(groups, param_labels(params)))


def clip_by_group_norm(max_norms: dict, labels) -> optax.GradientTransformation:
    """Global-norm clipping per parameter group: the leaves labelled g (a tree like the gradients, as
    `param_labels` gives) are scaled together so that their joint norm is at most max_norms[g];
    groups with max_norms[g] <= 0 pass unchanged. Stateless (optax.EmptyState, as
    optax.clip_by_global_norm, so checkpoints of either restore into the other)."""

    def update(updates, state, params=None):
        del params
        flat, treedef = jax.tree_util.tree_flatten(updates)
        labs = treedef.flatten_up_to(labels)
        out = list(flat)
        for group, max_norm in max_norms.items():
            idx = [i for i, lab in enumerate(labs) if lab == group]
            if max_norm <= 0 or not idx:
                continue
            norm = optax.tree.norm([flat[i] for i in idx])
            scale = jnp.where(norm > max_norm, max_norm / jnp.maximum(norm, 1e-30), 1.0)
            for i in idx:
                out[i] = (flat[i] * scale).astype(flat[i].dtype)
        return jax.tree_util.tree_unflatten(treedef, out), state

    return optax.GradientTransformation(lambda params: optax.EmptyState(), update)


@struct.dataclass
class TrainState:
    """Everything that changes during training (a pytree; checkpointed as a whole).

    step: int32 []; params / batch_stats: flax variable trees; opt_state: optax state;
    rng: uint32 [2] base key (the step key is fold_in(rng, step)); prnorm: PRNormStats (constant);
    ema: the body's moving average (`update_ema`) or None.
    """

    step: jax.Array
    params: Any
    batch_stats: Any
    opt_state: Any
    rng: jax.Array
    prnorm: Any
    # The body's exponential moving average {"params", "batch_stats"} (training.ema_decay > 0), else
    # None (no leaves: checkpoints without an average restore into a state without one).
    ema: Any = None


def create_train_state(config, prnorm, plan: StepPlan, model, key=None) -> tuple[TrainState, optax.GradientTransformation]:
    """Fresh state: model.init(config, key) params/batch_stats, optimizer state, rng, PRNorm stats."""
    key = jax.random.PRNGKey(config.training.seed) if key is None else key
    k_init, k_rng = jax.random.split(key)
    variables = model.init(config, k_init)
    params = variables["params"]
    batch_stats = variables.get("batch_stats", {})
    tx = make_optimizer(config, params, plan)
    state = TrainState(step=jnp.zeros([], jnp.int32), params=params, batch_stats=batch_stats,
                       opt_state=tx.init(params), rng=k_rng, prnorm=prnorm, ema=init_ema(config, params, batch_stats))
    return state, tx


# --------------------------------------------------------------------------
# The body's moving average (training.ema_decay)
# --------------------------------------------------------------------------


def ema_decay(config) -> float:
    """training.ema_decay, checked: 0 (off) or in (0, 1)."""
    d = float(config.training.ema_decay)
    if not 0.0 <= d < 1.0:
        raise ValueError(f"training.ema_decay must be in [0, 1) (0 = off), got {d}")
    return d


def init_ema(config, params, batch_stats):
    """The average's start (a copy of the initial body), or None when training.ema_decay is 0."""
    if ema_decay(config) == 0.0:
        return None
    copy = lambda t: jax.tree.map(jnp.array, t)  # noqa: E731  (own buffers: a donated step may not alias them)
    return {"params": copy(params), "batch_stats": copy(batch_stats)}


def ema_decay_at(decay: float, count) -> jax.Array:
    """The decay of the average's `count`-th update (0-based): min(decay, (1 + count) / (10 + count))."""
    count = jnp.asarray(count, jnp.float32)
    return jnp.minimum(jnp.float32(decay), (1.0 + count) / (10.0 + count))


def update_ema(ema, params, batch_stats, decay: float, count):
    """ema <- d * ema + (1 - d) * new, d = ema_decay_at(decay, count), for the params and batch stats."""
    d = ema_decay_at(decay, count)
    mix = lambda a, b: (d * a + (1.0 - d) * b).astype(a.dtype)  # noqa: E731
    return {"params": jax.tree.map(mix, ema["params"], params),
            "batch_stats": jax.tree.map(mix, ema["batch_stats"], batch_stats)}


def inference_variables(state: TrainState) -> dict:
    """{"params", "batch_stats"} that validation, the ranker stage, evaluation and the export use: the
    moving average of the body with the live ranker parameters when `state.ema` is set (the ranker is
    trained after the body, or beside it with ranker.stage="joint", and is not averaged), else the
    state's own."""
    if state.ema is None:
        return {"params": state.params, "batch_stats": state.batch_stats}
    labels = param_labels(state.params)
    params = jax.tree.map(lambda lab, live, avg: live if lab == "ranker" else avg,
                          labels, state.params, state.ema["params"])
    return {"params": params, "batch_stats": state.ema["batch_stats"]}


def with_ema_body(state: TrainState) -> TrainState:
    """`state` whose params / batch_stats are `inference_variables(state)` (copies: the ranker stage's
    donated steps may not alias the average), the average kept; unchanged when there is no average.
    The loop applies it when the ranker stage starts, so that stage trains the ranker on the body the
    model is evaluated and exported with (idempotent: the body is frozen there)."""
    if state.ema is None:
        return state
    v = jax.tree.map(jnp.array, inference_variables(state))
    return state.replace(params=v["params"], batch_stats=v["batch_stats"])



def zeros_prnorm(config) -> PRNormStats:
    """Placeholder PRNorm statistics of the config's shapes (r_min 0, r_max 1): what an abstract state
    is built with (the restore replaces them with the saved ones)."""
    t = config.model.num_poses
    return PRNormStats(r_min=jnp.zeros((t, 2)), r_max=jnp.ones((t, 2)), gamma=float(config.residual.gamma),
                       eps=float(config.residual.eps))


def abstract_train_state(config, model) -> TrainState:
    """The `TrainState` that `create_train_state` builds for `config` and `model`, as
    `jax.ShapeDtypeStruct` leaves (nothing computed): the target of a strict checkpoint restore."""
    plan = make_step_plan(config, 1)

    def build(k):
        state, _ = create_train_state(config, zeros_prnorm(config), plan, model, key=k)
        return state

    return jax.eval_shape(build, jax.random.PRNGKey(0))
