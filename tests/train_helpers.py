"""A tiny stand-in model and an in-memory data source for testing the training machinery fast.

The stand-in follows the model adapter API of resad_jax.training (encode/denoise/sample/rank/plan)
with plain jnp parameter dicts, including a batch_stats running mean, so the loop, the losses, the
stages, sharding and checkpointing are exercised without the (slower) real network.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from resad_jax import diffusion as diffusion_lib
from resad_jax import residual as residual_lib
from resad_jax.config import Config, DataConfig, ModelConfig, RankerConfig, TrainingConfig, EvaluationConfig

METRICS = ("nc", "dac", "ep", "ttc", "c")


def tiny_config(**training) -> Config:
    c = Config(
        name="fake",
        data=DataConfig(camera_height=8, camera_width=16, lidar_resolution=8, bev_height=4, bev_width=8,
                        batch_size=8, num_workers=0),
        model=ModelConfig(d_model=16),
        ranker=RankerConfig(enabled=False),
        training=TrainingConfig(**{**dict(num_modes=4, max_steps=30, learning_rate=3e-3, warmup_epochs=0.0,
                                          log_every_steps=5, checkpoint_every_steps=10, eval_every_steps=0,
                                          grad_clip_norm=1.0), **training}),
        evaluation=EvaluationConfig(k_infer=4, num_steps=2),
    )
    return c


def _dense(key, n_in, n_out, scale=1.0):
    return {"w": jax.random.normal(key, (n_in, n_out)) * scale / np.sqrt(n_in), "b": jnp.zeros((n_out,))}


def _apply(p, x):
    return x @ p["w"] + p["b"]


class FakeModel:
    """Linear/MLP stand-in. Hidden size = config.model.d_model."""

    ranker_context_keys = ("ego_token", "ego_status")  # what `rank` reads (training's cached ranker stage)

    def init(self, config, key):
        d = config.model.d_model
        ks = jax.random.split(key, 8)
        hb, wb = config.data.bev_height, config.data.bev_width
        t = config.model.num_poses
        params = {
            "enc": _dense(ks[0], 12, d),
            "agents": _dense(ks[1], d, 30 * 5, 0.1),
            "agent_logits": _dense(ks[2], d, 30, 0.1),
            "bev": _dense(ks[3], d, hb * wb * 7, 0.1),
            "dec1": _dense(ks[4], 4 * t + 1 + d, d),
            "dec2": _dense(ks[5], d, 3 * t, 0.1),
            "ranker": {"fc": _dense(ks[6], 3 * t + d, 1 + len(METRICS), 0.1)},
        }
        return {"params": params, "batch_stats": {"enc": {"mean": jnp.zeros((12,))}}}

    def _inputs(self, features):
        cam = jnp.mean(features["camera"], axis=(1, 2))
        lid = jnp.mean(features["lidar_bev"], axis=(1, 2))
        return jnp.concatenate([cam, lid, features["ego_status"]], axis=-1)

    def encode(self, variables, features, *, train, key):
        p, bs = variables["params"], variables["batch_stats"]
        x = self._inputs(features)
        mean = bs["enc"]["mean"]
        new_bs = {"enc": {"mean": 0.9 * mean + 0.1 * jnp.mean(x, 0)}} if train else bs
        h = jnp.tanh(_apply(p["enc"], x - jax.lax.stop_gradient(mean)))
        b = x.shape[0]
        ctx = {
            "ego_token": h[:, None],
            "agent_states": _apply(p["agents"], h).reshape(b, 30, 5),
            "agent_logits": _apply(p["agent_logits"], h),
            "bev_semantic_logits": _apply(p["bev"], h).reshape(b, self._config.data.bev_height, -1, 7),
            "ego_status": features["ego_status"],
        }
        return ctx, new_bs

    def train_forward(self, variables, features, z_t, t, references, prnorm, key):
        ctx, new_bs = self.encode(variables, features, train=True, key=key)
        dec = self.denoise(variables, z_t, t, references, ctx, prnorm=prnorm, train=True, key=key)
        out = dict(ctx, decoder={"residual": dec["residual"][:, :, None], "heading": dec["heading"][:, :, None]})
        return out, new_bs

    def denoise(self, variables, z_t, t, references, context, *, prnorm, train, key):
        p = variables["params"]
        b, k, tt, _ = z_t.shape
        h = jnp.broadcast_to(context["ego_token"], (b, k, context["ego_token"].shape[-1]))
        inp = jnp.concatenate([z_t.reshape(b, k, -1), references.reshape(b, k, -1) / 10.0,
                               (t.astype(jnp.float32) / 1000.0)[..., None], h], -1)
        out = _apply(p["dec2"], jnp.tanh(_apply(p["dec1"], inp))).reshape(b, k, tt, 3)
        return {"residual": out[..., :2], "heading": out[..., 2]}

    def sample(self, variables, context, ego_status, key, num_modes, num_steps, prnorm, config=None):
        from resad_jax.training import make_references

        cfg = self._config
        k_ref, k_noise = jax.random.split(key)
        refs = make_references(k_ref, ego_status, cfg, num_modes)
        sched = diffusion_lib.make_schedule(cfg.diffusion.num_timesteps)
        b = ego_status.shape[0]

        def fn(x, t):
            out = self.denoise(variables, x, jnp.full((b, num_modes), t), refs, context, prnorm=prnorm,
                               train=False, key=None)
            return out["residual"]

        x0 = diffusion_lib.ddim_sample(fn, k_noise, (b, num_modes, cfg.model.num_poses, 2), sched, num_steps,
                                       clip=prnorm.gamma)
        res = residual_lib.denormalize(x0, prnorm)
        xy = refs + res
        head = self.denoise(variables, x0, jnp.zeros((b, num_modes), jnp.int32), refs, context, prnorm=prnorm,
                            train=False, key=None)["heading"]
        # A per-mode score (the decoder's, as ResAD's mode_logits): prefers a 20 m long candidate.
        return {"candidates": jnp.concatenate([xy, head[..., None]], -1), "references": refs, "residuals": res,
                "mode_logits": -jnp.abs(xy[..., -1, 0] - 20.0)}

    def rank(self, variables, candidates, context, *, train, key, members=False):
        p = variables["params"]["ranker"]
        b, k = candidates.shape[:2]
        h = jnp.broadcast_to(context["ego_token"], (b, k, context["ego_token"].shape[-1]))
        out = _apply(p["fc"], jnp.concatenate([candidates.reshape(b, k, -1) / 10.0, h], -1))
        d = {"imi": out[..., 0]}
        d.update({m: out[..., i + 1] for i, m in enumerate(METRICS)})
        return {n: v[None] for n, v in d.items()} if members else d

    def selection(self, logits):
        return logits["imi"]

    def plan(self, variables, features, key, *, num_modes, num_steps, prnorm, noise=None):
        ctx, _ = self.encode(variables, features, train=False, key=None)
        return self.plan_from_context(variables, ctx, key, num_modes=num_modes, num_steps=num_steps, prnorm=prnorm)

    def plan_from_context(self, variables, context, key, *, num_modes, num_steps, prnorm, noise=None):
        s = self.sample(variables, context, context["ego_status"], key, num_modes, num_steps, prnorm)
        logits = self.rank(variables, s["candidates"], context, train=False, key=None)
        scores = logits["imi"] if self._config.ranker.pick == "ranker" else s["mode_logits"]  # as ResAD's plan
        idx = jnp.argmax(scores, -1)
        traj = jnp.take_along_axis(s["candidates"], idx[:, None, None, None], 1)[:, 0]
        return dict(s, trajectory=traj, scores=scores, index=idx, logits=logits)

    def __init__(self, config):
        self._config = config


def random_batch(config, batch_size, seed=0):
    rng = np.random.default_rng(seed)
    d = config.data
    t = np.arange(1, 9, dtype=np.float32) * 0.5
    v = rng.uniform(2, 10, size=(batch_size,)).astype(np.float32)
    curv = rng.normal(0, 0.02, size=(batch_size,)).astype(np.float32)
    s = v[:, None] * t[None]
    x = s
    y = 0.5 * curv[:, None] * s**2
    head = np.arctan(curv[:, None] * s)
    status = np.zeros((batch_size, 8), np.float32)
    status[:, 0] = 1.0
    status[:, 4] = v
    agents = rng.normal(size=(batch_size, 30, 5)).astype(np.float32) * 5
    return {
        "camera": (rng.random((batch_size, d.camera_height, d.camera_width, 3)) * (v[:, None, None, None] / 10)).astype(np.float32),
        "lidar_bev": rng.random((batch_size, d.lidar_resolution, d.lidar_resolution, 1)).astype(np.float32),
        "ego_status": status,
        "trajectory": np.stack([x, y, head], -1).astype(np.float32),
        "agent_states": agents,
        "agent_labels": rng.random((batch_size, 30)) < 0.2,
        "bev_semantic": rng.integers(0, 7, size=(batch_size, d.bev_height, d.bev_width)).astype(np.int32),
    }


class _Iterator:
    def __init__(self, batches, local_bs, process_index, process_count):
        self.batches, self.i = batches, 0
        self.local_bs, self.pi = local_bs, process_index

    def __iter__(self):
        return self

    def __next__(self):
        b = self.batches[self.i % len(self.batches)]
        self.i += 1
        lo = self.pi * self.local_bs
        return {k: v[lo:lo + self.local_bs] for k, v in b.items()}

    def get_state(self):
        return {"index": self.i}

    def set_state(self, state):
        self.i = int(state["index"])


class FakeData:
    """In-memory data source: `num_batches` fixed global batches cycled in order."""

    def __init__(self, config, num_batches=4, seed=0):
        self.config = config
        self.batches = [random_batch(config, config.data.batch_size, seed + i) for i in range(num_batches)]
        self.num_train_samples = num_batches * config.data.batch_size

    def fit_batches(self):
        return iter(self.batches)

    def train_iterator(self, local_bs, seed, process_index, process_count):
        return _Iterator(self.batches, local_bs, process_index, process_count)

    def num_scenes(self, split):
        return self.num_train_samples

    def eval_batches(self, split, batch_size, max_scenes=0, process_index=None, process_count=None):
        """The train batches in order, cut to `batch_size`, with a placeholder `scoring` (tests patch the scorer)."""
        rows = {k: np.concatenate([b[k] for b in self.batches]) for k in self.batches[0]}
        n = self.num_train_samples
        for s in range(0, n, batch_size):
            idx = np.arange(s, s + batch_size)
            mask = idx < n
            idx = np.where(mask, idx, 0)
            batch = {k: v[idx] for k, v in rows.items()}
            batch["scoring"] = np.zeros((batch_size, 1), np.float32)
            yield batch, [f"s{i}" if m else None for i, m in zip(idx, mask)], mask


def fake_reference_program(version: str):
    """Stand-in for `resad_jax.data.scoring._reference_program` in tests that fake the scorer: the
    'PDM-Closed poses' of a scene are its global origin repeated (+1 for v2), so tests can tell
    them apart, and nothing compiles PDM-Closed."""
    off = 1.0 if version == "v2" else 0.0
    return jax.jit(jax.vmap(lambda sc: jnp.broadcast_to(jnp.asarray(sc.origin, jnp.float32) + off, (41, 3))))


def fake_references(monkeypatch) -> None:
    """Makes the scoring store compute `fake_reference_program` references (see its docstring)."""
    from resad_jax.data import scoring

    monkeypatch.setattr(scoring, "_reference_program", fake_reference_program)
