"""ResAD: the encoder, the diffusion decoder (vmapped over K) and the ranker, behind pure entry points.

Entry points (all jitted through a module-level cache: each compiles once per input shape and
static argument, a second call with the same shapes compiles nothing):

  init(config, key)                      -> variables {"params", "batch_stats", "config"}
  encode(variables, features)            -> context dict (encoder contract, see HELPERS / encoder.py)
  denoise(variables, z_t, t, references, context, prnorm=None)
                                         -> residual [B, K, 8, 2] (normalized x0 prediction),
                                            heading [B, K, 8] (rad), logit [B, K], layers (every layer)
  sample(variables, features, key, num_modes, num_steps, noise=None, prnorm=None)
                                         -> candidates [B, K, 8, 3], references [B, K, 8, 2],
                                            residuals [B, K, 8, 2] (metres), mode_logits [B, K]
  rank(variables, candidates, context)   -> {metric: [B, K] logits, "imi": [B, K]}
  plan(variables, features, key, ...)    -> trajectory [B, 8, 3], index [B], scores [B, K], candidates,
                                            references, residuals, logits (per metric), mode_logits
  example_features(config, batch_size)   -> numpy inputs of the right shapes and dtypes
  make_references(config, ego_status, key, num_modes) -> [B, K, 8, 2] (perturbed) inertial references
  train_forward(variables, features, z_t, t, references, prnorm, key)
                                         -> (outputs, new batch_stats), for the training step

`variables["config"]` carries the config as a static pytree node (no array leaves), so jit caches
per config and the entry points need no config argument. Variables built elsewhere (a checkpoint
restore) are re-bound with `bind(config, params, batch_stats)`, or pass `config=` to any entry point.

Frames and units: ego frame at t = 0 (x forward, y left), metres, radians; poses at 0.5 ... 4.0 s.
Features: camera [B, H, W, 3] float32 in [0, 1], lidar_bev [B, R, R, 1], ego_status [B, 8]
(command one-hot 4, vx, vy, ax, ay).

Sampling (paper sec. 3.2, RESAD_DECISIONS.md): v0 = (vx, vy) from ego_status (vy dropped if
`residual.lateral_velocity` is False); K perturbed velocities v0 + N(0, diag(sigma_v^2))
(IRP; `residual.use_perturbation=False` gives K copies of v0); references p(t) = v0' t; initial noise
N(0, I) in normalized space; DDIM (`evaluation.num_steps`, `diffusion.spacing`) with x0 and x_t clipped
to [-gamma, gamma] (`diffusion.clip_sample`; the author branch clamps x_t before denormalizing it for
the embedding); candidate = reference + PRNorm^-1(x0), heading from the last denoiser call.
Ablations: `model.residual_modelling=False` sets the references to zero (the model denoises the
trajectory itself, normalized with the vanilla min-max bounds of `default_prnorm`);
`residual.use_prnorm=False` uses per-axis bounds; `ranker.enabled=False` picks the mode with the
highest decoder score logit; `model.trajectory_head="mlp"` replaces the diffusion decoder by the plain
Transfuser MLP head (one candidate, K = 1), whose xy output is a PRNorm-normalized residual w.r.t. the
unperturbed reference when TRM / PRNorm are on.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import flax.linen as nn

from resad_jax import diffusion as diffusion_lib
from resad_jax import residual as residual_lib
from resad_jax.config import Config
from resad_jax.model import encoder as encoder_lib
from resad_jax.model.decoder import DiffusionDecoder
from resad_jax.model.ranker import CANDIDATE_KEY_MASK, Ranker, lidar_occupancy_grid, selection_score


# --------------------------------------------------------------------------------------------
# Static config inside the variables pytree
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class StaticConfig:
    """Wraps a `Config` as a leafless pytree node (part of the treedef, i.e. static under jit)."""

    config: Config


jax.tree_util.register_static(StaticConfig)


def bind(config: Config, params, batch_stats=None) -> dict:
    """Variables for the entry points from a config and (restored) params / batch stats."""
    return {"params": params, "batch_stats": {} if batch_stats is None else batch_stats,
            "config": StaticConfig(config)}


def _sampling_args(variables, num_modes, num_steps):
    """(config, K, DDIM steps): the given K / steps or the config's evaluation defaults."""
    c = _config(variables)
    return c, int(num_modes or c.evaluation.k_infer), int(num_steps or c.evaluation.num_steps)


def _bound(variables, config=None) -> dict:
    if not isinstance(variables, dict) or "params" not in variables:
        raise TypeError("variables must be the dict returned by resad.init (keys params, batch_stats, config)")
    if config is not None:
        return bind(config, variables["params"], variables.get("batch_stats"))
    if not isinstance(variables.get("config"), StaticConfig):
        raise ValueError("variables has no 'config' entry: pass config=... or build them with "
                         "resad.bind(config, params, batch_stats)")
    return variables


def _flax_vars(variables) -> dict:
    out = {"params": variables["params"]}
    if variables.get("batch_stats"):
        out["batch_stats"] = variables["batch_stats"]
    return out


def _config(variables) -> Config:
    return variables["config"].config


# --------------------------------------------------------------------------------------------
# The flax module
# --------------------------------------------------------------------------------------------


class ResAD(nn.Module):
    """All sub-modules; methods are the pieces the entry points apply (`method=`)."""

    config: Any
    train: bool = False

    def setup(self):
        c = self.config
        self.encoder = encoder_lib.TransfuserEncoder(c)
        if c.model.trajectory_head == "diffusion":
            self.decoder = DiffusionDecoder(c, deterministic=not self.train)
        elif c.model.trajectory_head == "mlp":
            self.mlp_head = encoder_lib.TransfuserTrajectoryHead(
                num_poses=c.model.num_poses, d_ffn=c.model.encoder.tf_d_ffn,
                dtype=jnp.bfloat16 if c.model.dtype == "bfloat16" else jnp.float32)
        else:
            raise ValueError(f"model.trajectory_head must be 'diffusion' or 'mlp', got {c.model.trajectory_head!r}")
        if c.ranker.enabled:
            if c.ranker.lidar_at_waypoints and c.ranker.context != "perception":
                raise ValueError("ranker.lidar_at_waypoints=true needs ranker.context='perception' (the per-waypoint "
                                 f"features are part of it), got {c.ranker.context!r}")
            if c.ranker.ensemble < 1:
                raise ValueError(f"ranker.ensemble must be >= 1, got {c.ranker.ensemble}")
            if c.ranker.ensemble == 1:
                self.ranker = Ranker(c, deterministic=not self.train)
            else:  # R members: every parameter gets a leading axis R, own init and dropout per member
                self.ranker = nn.vmap(Ranker, variable_axes={"params": 0}, split_rngs={"params": True, "dropout": True},
                                      in_axes=None, out_axes=0, axis_size=c.ranker.ensemble)(
                                          c, deterministic=not self.train)

    def encode(self, features):
        ctx = self.encoder(features, train=self.train)
        if self.config.ranker.enabled and self.config.ranker.lidar_at_waypoints:
            ctx = dict(ctx, lidar_occupancy=lidar_occupancy_grid(features["lidar_bev"], self.config.data.lidar_range_m))
        return ctx

    def decode(self, residual_m, t, references, context, prnorm):
        return self.decoder(residual_m, t, references, context, prnorm)

    def mlp(self, context):
        return self.mlp_head(context["ego_token"])

    def rank(self, candidates, context, members: bool = False):
        """Logits {name: [B, K]}; with ranker.ensemble R > 1 the mean over the members, or with
        members=True every member's, {name: [R, B, K]} (R = 1 included)."""
        key_mask = context.get(CANDIDATE_KEY_MASK)  # which candidates are keys (`ranker_key_mask`)
        if self.config.ranker.context == "perception":
            out = self.ranker(candidates, context["scene_tokens"], context["ego_status"], context["agent_tokens"],
                              context["bev_feature"], context["agent_states"], context["agent_logits"],
                              context.get("bev_semantic_logits"), context.get("lidar_occupancy"), key_mask)
        else:
            out = self.ranker(candidates, context["scene_tokens"], context["ego_status"], None, None, None, None,
                              None, None, key_mask)
        if self.config.ranker.ensemble == 1:
            return {k: v[None] for k, v in out.items()} if members else out
        return out if members else {k: jnp.mean(v, axis=0) for k, v in out.items()}

    def init_all(self, features, prnorm):
        context = self.encode(features)
        self.init_heads(context, prnorm)
        return context

    def init_heads(self, context, prnorm):
        b, t = context["ego_status"].shape[0], self.config.model.num_poses
        if self.config.model.trajectory_head == "diffusion":
            z = jnp.zeros((b, 1, t, 2), jnp.float32)
            self.decode(z, jnp.zeros((b, 1), jnp.int32), z, context, prnorm)
        else:
            self.mlp(context)
        if self.config.ranker.enabled:
            self.rank(jnp.zeros((b, 1, t, 3), jnp.float32), context)


# --------------------------------------------------------------------------------------------
# Defaults and inputs
# --------------------------------------------------------------------------------------------

# Author branch (speedanchorv4_4) `anchor_minmax`: residual bounds per waypoint (x min, x max, y min, y max).
_AUTHOR_RESIDUAL_BOUNDS = np.array([
    [-1.53, 3.92, -0.40, 0.98], [-1.94, 4.79, -1.62, 2.16], [-4.51, 9.96, -3.43, 3.96],
    [-8.06, 10.24, -5.85, 6.59], [-12.18, 10.73, -8.59, 9.93], [-16.62, 14.17, -11.95, 13.63],
    [-22.47, 18.02, -15.71, 17.83], [-28.36, 22.24, -19.68, 22.32]], np.float32)
# DiffusionDrive `norm_odo`: vanilla min-max of the raw trajectory, x in [-1.2, 55.7], y in [-20, 26].
_VANILLA_TRAJECTORY_BOUNDS = np.array([-1.2, 55.7, -20.0, 26.0], np.float32)


def default_prnorm(config: Config) -> residual_lib.PRNormStats:
    """Placeholder normalization bounds until PRNorm is fitted on the train split.

    residual modelling + PRNorm: the author branch's per-waypoint residual table (NAVSIM navtrain);
    residual modelling, PRNorm off: per-axis bounds (min / max of that table over the waypoints);
    residual modelling off: DiffusionDrive's vanilla min-max bounds of the raw trajectory.
    gamma and eps from `config.residual`. Training should pass `residual.fit_prnorm` stats instead.
    """
    t = config.model.num_poses
    r = config.residual
    if not config.model.residual_modelling:
        b = np.broadcast_to(_VANILLA_TRAJECTORY_BOUNDS, (t, 4))
    else:
        if t == len(_AUTHOR_RESIDUAL_BOUNDS):
            b = _AUTHOR_RESIDUAL_BOUNDS
        else:  # other horizons: interpolate the table over normalized time
            src = np.linspace(0.0, 1.0, len(_AUTHOR_RESIDUAL_BOUNDS))
            b = np.stack([np.interp(np.linspace(0.0, 1.0, t), src, _AUTHOR_RESIDUAL_BOUNDS[:, j])
                          for j in range(4)], axis=-1)
        if not r.use_prnorm:
            b = np.broadcast_to(np.array([b[:, 0].min(), b[:, 1].max(), b[:, 2].min(), b[:, 3].max()]), (t, 4))
    r_min = jnp.asarray(np.stack([b[:, 0], b[:, 2]], axis=-1), jnp.float32)
    r_max = jnp.asarray(np.stack([b[:, 1], b[:, 3]], axis=-1), jnp.float32)
    return residual_lib.PRNormStats(r_min=r_min, r_max=r_max, gamma=float(r.gamma), eps=float(r.eps))


def example_features(config: Config, batch_size: int = 1, seed: int = 0) -> dict:
    """Deterministic random numpy features of the contract's shapes and dtypes.

    camera [B, H, W, 3] float32 in [0, 1]; lidar_bev [B, R, R, 1] float32 in [0, 1];
    ego_status [B, 8] float32 = command one-hot (forward), vx in [2, 12] m/s, vy, ax, ay small.
    """
    d = config.data
    rng = np.random.default_rng(seed)
    status = np.zeros((batch_size, 8), np.float32)
    status[:, 1] = 1.0
    status[:, 4] = rng.uniform(2.0, 12.0, batch_size)
    status[:, 5:8] = rng.normal(0.0, 0.3, (batch_size, 3))
    return {
        "camera": rng.uniform(0.0, 1.0, (batch_size, d.camera_height, d.camera_width, 3)).astype(np.float32),
        "lidar_bev": (rng.uniform(0.0, 1.0, (batch_size, d.lidar_resolution, d.lidar_resolution, 1)) < 0.05)
        .astype(np.float32),
        "ego_status": status,
    }


def _check_features(config: Config, features) -> None:
    d = config.data
    want = {"camera": (d.camera_height, d.camera_width, 3),
            "lidar_bev": (d.lidar_resolution, d.lidar_resolution, 1), "ego_status": (8,)}
    for name, shape in want.items():
        if name not in features:
            raise KeyError(f"features has no {name!r} (have {sorted(features)}); expected [B, {', '.join(map(str, shape))}]")
        got = tuple(features[name].shape)
        if got[1:] != shape:
            raise ValueError(f"features[{name!r}] has shape {got}, expected [B, {', '.join(map(str, shape))}] "
                             f"for config {config.name!r}")


def _prnorm(config, prnorm):
    if prnorm is None:
        return default_prnorm(config)
    if not isinstance(prnorm, residual_lib.PRNormStats):
        raise TypeError(f"prnorm must be a residual.PRNormStats, got {type(prnorm).__name__}")
    if tuple(prnorm.r_min.shape) != (config.model.num_poses, 2):
        raise ValueError(f"prnorm.r_min has shape {tuple(prnorm.r_min.shape)}, expected ({config.model.num_poses}, 2)")
    return prnorm


# --------------------------------------------------------------------------------------------
# Implementations (traced inside jit)
# --------------------------------------------------------------------------------------------


def _module(config, train=False):
    return ResAD(config, train=train)


def _encode_impl(variables, features):
    c = _config(variables)
    return _module(c).apply(_flax_vars(variables), features, method=ResAD.encode)


def _decode_step(variables, z_t, t, references, context, prnorm):
    """One denoiser call: normalized x_t [B, K, T, 2] -> last-layer prediction + all layers."""
    c = _config(variables)
    g = prnorm.gamma
    z = jnp.clip(z_t, -g, g) if c.diffusion.clip_sample else z_t
    z_m = residual_lib.denormalize(z, prnorm)
    layers = _module(c).apply(_flax_vars(variables), z_m, t, references, context, prnorm, method=ResAD.decode)
    return {"residual": layers["residual"][:, :, -1], "heading": layers["heading"][:, :, -1],
            "logit": layers["logit"][:, :, -1], "layers": layers}


def make_references(config, ego_status, key, num_modes):
    """Inertial references for ego_status [B, 8]: [B, K, T, 2] metres, ego frame.

    v0 = ego_status[:, 4:6] (vx, vy; vy zeroed if `residual.lateral_velocity` is False); with IRP
    (`residual.use_perturbation`) v0 + N(0, diag(sigma_v^2)) per mode (mode 0 kept if
    `keep_unperturbed_mode0`; sigma scaled down below `sigma_full_speed` when that is > 0), else K
    copies of v0; p(t) = v t. All zeros when
    `model.residual_modelling` is False. The training step uses the same function for its targets.
    """
    r = config.residual
    velocity = ego_status[:, 4:6].astype(jnp.float32)
    times = residual_lib.default_times(r.horizon_s, r.interval_s)
    if len(times) != config.model.num_poses:
        raise ValueError(f"residual.horizon_s / interval_s give {len(times)} poses, model.num_poses is "
                         f"{config.model.num_poses}")
    if r.use_perturbation:
        v = residual_lib.perturb_velocity(key, velocity, num_modes, r.sigma_v, keep_first=r.keep_unperturbed_mode0,
                                          full_speed=r.sigma_full_speed, min_scale=r.sigma_min_scale)
    else:
        v = jnp.broadcast_to(velocity[:, None, :], (velocity.shape[0], num_modes, 2))
    refs = residual_lib.inertial_reference(v, times, lateral_velocity=r.lateral_velocity)
    if not config.model.residual_modelling:
        refs = jnp.zeros_like(refs)
    return refs


def _sample_from_context(variables, context, key, num_modes, num_steps, noise, prnorm):
    c = _config(variables)
    b = context["ego_status"].shape[0]
    t_poses = c.model.num_poses
    k_ref, k_noise = jax.random.split(key)
    if c.model.trajectory_head == "mlp":
        refs = make_references(dataclasses.replace(c, residual=dataclasses.replace(c.residual, use_perturbation=False)),
                           context["ego_status"], k_ref, 1)
        out = _module(c).apply(_flax_vars(variables), context, method=ResAD.mlp)
        traj = out["trajectory"] if isinstance(out, dict) else out  # [B, T, 3]
        xy = traj[..., :2]
        if c.residual.use_prnorm:
            xy = residual_lib.denormalize(xy, prnorm)
        cand = jnp.concatenate([refs[:, 0] + xy, traj[..., 2:3]], axis=-1)[:, None]
        return {"candidates": cand, "references": refs, "residuals": cand[..., :2] - refs,
                "mode_logits": jnp.zeros((b, 1), jnp.float32)}
    refs = make_references(c, context["ego_status"], k_ref, num_modes)
    shape = (b, num_modes, t_poses, 2)
    if noise is None:
        x = jax.random.normal(k_noise, shape, jnp.float32)
    else:
        if tuple(noise.shape) != shape:
            raise ValueError(f"noise has shape {tuple(noise.shape)}, expected {shape} ([B, K, T, 2])")
        x = jnp.asarray(noise, jnp.float32)
    sched = diffusion_lib.make_schedule(c.diffusion.num_timesteps, c.diffusion.schedule, c.diffusion.beta_start,
                                        c.diffusion.beta_end)
    ts = diffusion_lib.ddim_timesteps(num_steps, c.diffusion.num_timesteps, c.diffusion.spacing)
    prev = diffusion_lib.ddim_prev_timesteps(ts, c.diffusion.num_timesteps)
    clip = prnorm.gamma if c.diffusion.clip_sample else None
    x = sampler_start(c, sched, int(ts[0]), x, prnorm)

    def body(carry, step):
        x_t, _, _ = carry
        t, t_prev = step
        out = _decode_step(variables, x_t, jnp.full((b, num_modes), t, jnp.int32), refs, context, prnorm)
        x0 = out["residual"] if clip is None else jnp.clip(out["residual"], -clip, clip)
        return (diffusion_lib.ddim_step(sched, x_t, x0, t, t_prev), x0, out["heading"]), out["logit"]

    init = (x, jnp.zeros(shape, jnp.float32), jnp.zeros(shape[:-1], jnp.float32))
    (_, x0, heading), logits = jax.lax.scan(body, init, (jnp.asarray(ts), jnp.asarray(prev)))
    residuals = residual_lib.denormalize(x0, prnorm)
    if c.model.candidate_heading == "positions":
        heading = heading_from_positions(refs + residuals)
    cand = jnp.concatenate([refs + residuals, heading[..., None]], axis=-1)
    return {"candidates": cand, "references": refs, "residuals": residuals, "mode_logits": logits[-1]}


def sampler_start(config, schedule, t_first: int, eps, prnorm):
    """The sampler's input at its first timestep t_first from standard normal `eps` [B, K, T, 2].

    `diffusion.sampler_start`: "noise" returns eps (N(0, I), diffusers' DDIM from pure noise); "reference"
    returns q_sample(PRNorm(0), t_first, eps) = sqrt(a) PRNorm(0) + sqrt(1 - a) eps, the training input
    at t_first of a ground truth equal to the inertial reference (zero residual), as DiffusionDrive's
    truncated diffusion starts from its anchors noised to the first step.
    """
    if config.diffusion.sampler_start == "noise":
        return eps
    x0 = residual_lib.normalize(jnp.zeros_like(eps), prnorm)
    return diffusion_lib.q_sample(schedule, x0, t_first, eps)


def heading_from_positions(xy, min_step: float = 0.1):
    """Headings [..., T] from positions [..., T, 2] (ego frame, start at the origin facing +x): the
    direction of each displacement from the previous pose; a displacement under `min_step` metres keeps
    the previous heading (0 before the first move), so a standing candidate does not spin."""
    prev = jnp.concatenate([jnp.zeros_like(xy[..., :1, :]), xy[..., :-1, :]], axis=-2)
    d = xy - prev
    moving = jnp.linalg.norm(d, axis=-1) >= min_step
    ang = jnp.arctan2(d[..., 1], d[..., 0])

    def step(h_prev, inp):
        a, m = inp
        h = jnp.where(m, a, h_prev)
        return h, h

    a_t = jnp.moveaxis(ang, -1, 0)
    m_t = jnp.moveaxis(moving, -1, 0)
    _, hs = jax.lax.scan(step, jnp.zeros(ang.shape[:-1], ang.dtype), (a_t, m_t))
    return jnp.moveaxis(hs, 0, -1)


def _sample_impl(variables, features, key, noise, prnorm, num_modes, num_steps):
    context = _encode_impl(variables, features)
    return _sample_from_context(variables, context, key, num_modes, num_steps, noise, prnorm)


def _rank_impl(variables, candidates, context):
    c = _config(variables)
    return _module(c).apply(_flax_vars(variables), candidates, context, method=ResAD.rank)


def _plan_impl(variables, features, key, noise, prnorm, num_modes, num_steps):
    context = _encode_impl(variables, features)
    return _plan_from_context(variables, context, key, noise, prnorm, num_modes, num_steps)


def _sample_ctx_impl(variables, context, key, noise, prnorm, num_modes, num_steps):
    return _sample_from_context(variables, context, key, num_modes, num_steps, noise, prnorm)


def _plan_from_context(variables, context, key, noise, prnorm, num_modes, num_steps):
    c = _config(variables)
    out = _sample_from_context(variables, context, key, num_modes, num_steps, noise, prnorm)
    if c.ranker.enabled:
        logits = _rank_impl(variables, out["candidates"], context)
        scores = selection_score(logits, c) if c.ranker.pick == "ranker" else out["mode_logits"]
    else:
        logits = {}
        scores = out["mode_logits"]
    index = jnp.argmax(scores, axis=-1)
    trajectory = jnp.take_along_axis(out["candidates"], index[:, None, None, None], axis=1)[:, 0]
    return dict(out, trajectory=trajectory, index=index, scores=scores, logits=logits)


_JIT: dict[str, Any] = {}
_TRACES: dict[str, int] = {}


def _counting(name, fn):
    """Counts Python traces of `fn` (a side effect that only runs when jit traces, i.e. compiles)."""

    @functools.wraps(fn)
    def traced(*args, **kwargs):
        _TRACES[name] = _TRACES.get(name, 0) + 1
        return fn(*args, **kwargs)

    return traced


def trace_counts() -> dict:
    """How many times each jitted entry point has been traced (= compiled) in this process."""
    return dict(_TRACES)


def _jitted(name):
    """Module-level jit cache: one `jax.jit` per entry point (XLA then caches per shape)."""
    if name not in _JIT:
        fns = {"encode": (_encode_impl, ()), "denoise": (_decode_step, ()), "rank": (_rank_impl, ()),
               "sample": (_sample_impl, ("num_modes", "num_steps")),
               "plan": (_plan_impl, ("num_modes", "num_steps")),
               "sample_from_context": (_sample_ctx_impl, ("num_modes", "num_steps")),
               "plan_from_context": (_plan_from_context, ("num_modes", "num_steps"))}
        fn, static = fns[name]
        _JIT[name] = jax.jit(_counting(name, fn), static_argnames=static)
    return _JIT[name]


def clear_jit_cache() -> None:
    """Drops the compiled entry points (tests)."""
    _JIT.clear()


# --------------------------------------------------------------------------------------------
# Public entry points
# --------------------------------------------------------------------------------------------


def init(config: Config, key, batch_size: int = 1) -> dict:
    """Initializes every sub-module on `example_features`. Returns {"params", "batch_stats", "config"}."""
    feats = jax.tree.map(jnp.asarray, example_features(config, batch_size))

    def _init(k, f, prn):
        v = _module(config).init({"params": k}, f, prn, method=ResAD.init_all)
        return {"params": v["params"], "batch_stats": v.get("batch_stats", {})}

    v = jax.jit(_init)(key, feats, default_prnorm(config))  # jitted: eager init is minutes on CPU
    return bind(config, v["params"], v["batch_stats"])


def placeholder_variables(config: Config, seed: int = 0, scale: float = 0.02) -> dict:
    """Variables of `init`'s structure filled with N(0, scale^2) values (BatchNorm mean 0, var 1), built
    without compiling `init` (which takes minutes on CPU for the paper config). For benchmarks and
    shape/plumbing tests where parameter values do not matter; train from `init`."""
    shapes = jax.eval_shape(lambda k: init(config, k), jax.random.key(0))
    rng = np.random.default_rng(seed)

    def fill(path, s):
        if getattr(path[0], "key", None) == "batch_stats":
            return (jnp.ones if getattr(path[-1], "key", None) == "var" else jnp.zeros)(s.shape, s.dtype)
        return jnp.asarray(rng.normal(0.0, scale, s.shape), s.dtype)

    v = jax.tree_util.tree_map_with_path(fill, {"params": shapes["params"], "batch_stats": shapes["batch_stats"]})
    return bind(config, v["params"], v["batch_stats"])


def init_heads(config: Config, key, context) -> dict:
    """Initializes only the trajectory head and the ranker on a given context (no encoder params):
    for tests with a stub context, or to pair new heads with an existing encoder."""

    def _init(k, ctx, prn):
        return _module(config).init({"params": k}, ctx, prn, method=ResAD.init_heads)

    v = jax.jit(_init)(key, context, default_prnorm(config))
    return bind(config, v["params"], v.get("batch_stats", {}))


def encode(variables, features, train: bool = False, *, key=None, config=None):
    """Features -> context dict. train=True (BatchNorm batch statistics, dropout with `key`) returns
    (context, {"batch_stats": new stats}) and is not cached (use `train_forward` in the train step)."""
    variables = _bound(variables, config)
    c = _config(variables)
    _check_features(c, features)
    if not train:
        return _jitted("encode")(variables, features)
    return _module(c, train=True).apply(_flax_vars(variables), features, method=ResAD.encode,
                                        rngs={"dropout": key}, mutable=["batch_stats"])


def denoise(variables, z_t, t, references, context, prnorm=None, *, config=None) -> dict:
    """One call of the diffusion decoder (eval mode).

    Args:
      z_t: [B, K, T, 2] noisy normalized residuals; t: [B, K] int timesteps;
      references: [B, K, T, 2] inertial references (metres); context: `encode` output;
      prnorm: PRNormStats (default `default_prnorm(config)`).
    Returns: residual [B, K, T, 2] normalized x0 prediction, heading [B, K, T], logit [B, K],
      layers (dict of per-layer stacks [B, K, L, ...]).
    """
    variables = _bound(variables, config)
    c = _config(variables)
    if c.model.trajectory_head != "diffusion":
        raise ValueError("denoise needs model.trajectory_head='diffusion'")
    return _jitted("denoise")(variables, z_t, jnp.asarray(t, jnp.int32), references, context, _prnorm(c, prnorm))


def sample(variables, features, key, num_modes: int | None = None, num_steps: int | None = None, noise=None,
           prnorm=None, *, config=None) -> dict:
    """K candidates per sample. num_modes / num_steps default to evaluation.k_infer / num_steps.

    Returns: candidates [B, K, T, 3], references [B, K, T, 2], residuals [B, K, T, 2] (metres),
    mode_logits [B, K] (decoder score of the last step). `noise` [B, K, T, 2] fixes the initial x_T.
    """
    variables = _bound(variables, config)
    c, k, s = _sampling_args(variables, num_modes, num_steps)
    _check_features(c, features)
    return _jitted("sample")(variables, features, key, noise, _prnorm(c, prnorm), num_modes=k, num_steps=s)


def rank(variables, candidates, context, *, train: bool = False, key=None, config=None,
         members: bool = False) -> dict:
    """Ranker logits {metric: [B, K], "imi": [B, K]} for candidates [B, K, T, 3]; with
    ranker.ensemble R > 1 the mean of the R members' logits.

    train=True applies the ranker's dropout (`model.decoder.dropout`) with `key` (the ranker stage's
    train step); it is not cached and is meant to be called inside a jitted step. With train=True,
    members=True returns every member's logits {name: [R, B, K]} (R = 1 included), what
    `losses.ranker_ensemble_loss` takes."""
    variables = _bound(variables, config)
    c = _config(variables)
    if not c.ranker.enabled:
        raise ValueError("rank needs ranker.enabled=True")
    if train:
        if key is None:
            raise ValueError("rank(train=True) needs a dropout key")
        return _module(c, train=True).apply(_flax_vars(variables), candidates, context, members,
                                            method=ResAD.rank, rngs={"dropout": key})
    if members:
        raise ValueError("rank(members=True) is for the train step (train=True)")
    return _jitted("rank")(variables, candidates, context)


def plan(variables, features, key, num_modes: int | None = None, num_steps: int | None = None, noise=None,
         prnorm=None, *, config=None) -> dict:
    """Encode, sample K candidates, score them and pick one (one compiled program).

    Returns: trajectory [B, T, 3] (the pick), index [B], scores [B, K] (ranker selection score, or the
    decoder's mode logit when the ranker is off or ranker.pick="decoder"), logits {metric: [B, K]} (empty without ranker),
    candidates [B, K, T, 3], references [B, K, T, 2], residuals [B, K, T, 2], mode_logits [B, K].
    """
    variables = _bound(variables, config)
    c, k, s = _sampling_args(variables, num_modes, num_steps)
    _check_features(c, features)
    return _jitted("plan")(variables, features, key, noise, _prnorm(c, prnorm), num_modes=k, num_steps=s)


def sample_from_context(variables, context, key, num_modes: int | None = None, num_steps: int | None = None,
                        noise=None, prnorm=None, *, config=None) -> dict:
    """`sample` on an already encoded context (encode once, sample many K)."""
    variables = _bound(variables, config)
    c, k, s = _sampling_args(variables, num_modes, num_steps)
    return _jitted("sample_from_context")(variables, context, key, noise, _prnorm(c, prnorm), num_modes=k,
                                          num_steps=s)


def plan_from_context(variables, context, key, num_modes: int | None = None, num_steps: int | None = None,
                      noise=None, prnorm=None, *, config=None) -> dict:
    """`plan` on an already encoded context (e.g. the K_infer sweep: encode once, plan for every K)."""
    variables = _bound(variables, config)
    c, k, s = _sampling_args(variables, num_modes, num_steps)
    return _jitted("plan_from_context")(variables, context, key, noise, _prnorm(c, prnorm), num_modes=k,
                                        num_steps=s)


def train_forward(variables, features, z_t, t, references, prnorm, key, candidates=None, *, config=None):
    """Training-mode forward (BatchNorm batch stats, dropout): for the loss of the train step.

    Returns (outputs, {"batch_stats": ...}); outputs = the context (aux heads included) plus
    "decoder": per-layer dict residual [B, K, L, T, 2] / heading [B, K, L, T] / logit [B, K, L]
    (diffusion head; z_t normalized, clipped and denormalized as in `denoise`) or "mlp" (the MLP
    head's output), plus "ranker" (logits dict, training mode) when `candidates` [B, K', T, 3] are given
    and the ranker is enabled. Not jitted here: call it inside the jitted train step.
    """
    variables = _bound(variables, config)
    c = _config(variables)
    m = _module(c, train=True)

    def fwd(module):
        context = module.encode(features)
        out = dict(context)
        if c.model.trajectory_head == "diffusion":
            g = prnorm.gamma
            z = jnp.clip(z_t, -g, g) if c.diffusion.clip_sample else z_t
            out["decoder"] = module.decode(residual_lib.denormalize(z, prnorm), t, references, context, prnorm)
        else:
            out["mlp"] = module.mlp(context)
        if candidates is not None and c.ranker.enabled:
            out["ranker"] = module.rank(candidates, context)
        return out

    return nn.apply(fwd, m, mutable=["batch_stats"])(_flax_vars(variables), rngs={"dropout": key})


def count_params(tree) -> int:
    """Number of scalars in a params tree (works on ShapeDtypeStructs from `jax.eval_shape`)."""
    return int(sum(np.prod(x.shape) for x in jax.tree.leaves(tree)))


def param_table(variables) -> dict:
    """Parameter count per top-level sub-module, plus "total"."""
    p = variables["params"]
    out = {k: count_params(v) for k, v in p.items()}
    out["total"] = count_params(p)
    return out


class ResADModel:
    """ResAD (and its ablations) as a `resad_jax.model.interface.PlannerModel`: the entry points above
    with the config bound once, on plain {"params", "batch_stats"} variables (what the optimizer and the
    checkpoints hold)."""

    def __init__(self, config: Config):
        self.config = config

    def _bound(self, variables) -> dict:
        return bind(self.config, variables["params"], variables.get("batch_stats") or {})

    def init(self, config, key) -> dict:
        v = init(config, key)
        return {"params": v["params"], "batch_stats": v.get("batch_stats") or {}}

    def train_forward(self, variables, features, z_t, t, references, prnorm, key):
        out, updates = train_forward(self._bound(variables), features, z_t, t, references, prnorm, key)
        return out, updates.get("batch_stats", variables.get("batch_stats") or {})

    def encode(self, variables, features, *, train=False, key=None):
        if train:
            ctx, updates = encode(self._bound(variables), features, train=True, key=key)
            return ctx, updates.get("batch_stats", variables.get("batch_stats") or {})
        return encode(self._bound(variables), features), variables.get("batch_stats") or {}

    def sample(self, variables, context, ego_status, key, num_modes, num_steps, prnorm):
        # ego_status is in the context (the encoder passes it through); the argument is the interface's.
        return sample_from_context(self._bound(variables), context, key, num_modes, num_steps, prnorm=prnorm)

    def rank(self, variables, candidates, context, *, train=False, key=None, members=False):
        return rank(self._bound(variables), candidates, context, train=train, key=key, members=members)

    def selection(self, logits):
        """The ranker's selection score [B, K] from its logits (what `plan` picks the argmax of)."""
        return selection_score(logits, self.config)

    def plan(self, variables, features, key, *, num_modes, num_steps, prnorm, noise=None):
        return plan(self._bound(variables), features, key, num_modes, num_steps, noise=noise, prnorm=prnorm)

    def plan_from_context(self, variables, context, key, *, num_modes, num_steps, prnorm, noise=None):
        return plan_from_context(self._bound(variables), context, key, num_modes, num_steps, noise=noise,
                                 prnorm=prnorm)
