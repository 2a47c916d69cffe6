"""Typed, frozen experiment configuration.

A config is a tree of frozen dataclasses (`Config` at the root). Files in
`configs/` expose `get_config() -> Config`; variants import a base file and
override it with `dataclasses.replace` or :func:`override`.

`load_config(path, overrides)` loads such a file and applies dotted overrides
(`"model.d_model=128"`), converting every value to the field's declared type.
Unknown keys and values that do not convert raise :class:`ConfigError`, naming
the key and listing the allowed ones. Configs round-trip through JSON
(:func:`to_json` / :func:`from_json`); checkpoints store them that way.

Design note: one definition per field. Other modules read fields from here and
never re-declare defaults.
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib.util
import json
import sys
import types
import typing
from pathlib import Path
from typing import Any, Literal, Optional, Sequence

from resad_jax.pdm.config import ScoringConfig  # noqa: F401  (the `scoring` section; defined with the scorer)


class ConfigError(ValueError):
    """A config key or value is invalid. The message names the key."""


# --------------------------------------------------------------------------
# Sections
# --------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class DataConfig:
    """Where the NAVSIM-format dataset lives and how features are built."""

    data_root: str = "data/synthetic"  # NAVSIM-format root (navsim_logs/, sensor_blobs/, maps/)
    train_split: str = "train"
    # Validation (checkpoint selection) never reads the test split: a split of its own, disjoint from
    # train and test by log (the synthetic generator's `val`, `--val-logs`).
    val_split: str = "val"
    test_split: str = "test"
    train_scene_filter: str = ""  # optional scene-filter file (token list); "" = all scenes
    val_scene_filter: str = ""
    test_scene_filter: str = ""
    num_history_frames: int = 4
    num_future_frames: int = 10
    frame_interval: int = 1
    has_route: bool = True
    # Camera feature (l0 | f0 | r0 stitched, resized): height, width.
    camera_height: int = 256
    camera_width: int = 1024
    # LiDAR BEV histogram.
    lidar_resolution: int = 256  # pixels per side
    lidar_range_m: float = 32.0
    lidar_split_height_m: float = 0.2
    lidar_max_height_m: float = 100.0
    lidar_hist_max_per_pixel: int = 5
    # Targets.
    num_agents: int = 30
    # Annotation classes that are agent targets (the encoder's agent head detects them and the ranker's
    # nearest-agent features see them): NAVSIM's Transfuser keeps `vehicle` only. Adding "pedestrian"
    # puts the crossing pedestrians among the detections (one "agent" class, nearest first; TRAINING.md,
    # "Pedestrians among the agents; an ensemble of rankers; the vocabulary on the longer body"). Names
    # are the log pickles' annotation names.
    agent_classes: tuple[str, ...] = ("vehicle",)
    bev_height: int = 128
    bev_width: int = 256
    bev_num_classes: int = 7
    bev_radius_m: float = 32.0
    # Pipeline.
    batch_size: int = 64  # global batch (all devices, all hosts)
    num_workers: int = 2
    prefetch_buffer_size: int = 2
    shuffle_seed: int = 0
    cache_dir: str = ""  # "" = no on-disk feature cache unless feature_cache (then under the cache root)
    # Cache the featurized scenes on disk when cache_dir is "": under <cache root>/features ($RESAD_CACHE_DIR,
    # else ~/.cache/resad_jax), so epochs after the first read .npz files instead of decoding JPEG / PCD
    # files and rasterising the map on the cores the train step uses (README, "Loop speed").
    feature_cache: bool = False
    skip_bad_scenes: bool = False


@dataclasses.dataclass(frozen=True)
class EncoderConfig:
    """Transfuser-style camera + LiDAR encoder."""

    image_backbone: Literal["resnet18", "resnet34"] = "resnet34"
    lidar_backbone: Literal["resnet18", "resnet34"] = "resnet34"
    width_multiplier: float = 1.0  # scales ResNet channels (tiny configs)
    img_vert_anchors: int = 8
    img_horz_anchors: int = 32
    lidar_vert_anchors: int = 8
    lidar_horz_anchors: int = 8
    gpt_layers: int = 2
    gpt_heads: int = 4
    gpt_block_exp: int = 4
    gpt_dropout: float = 0.1
    bev_features_channels: int = 64
    bev_feature_size: int = 64  # BEV FPN output is bev_feature_size x bev_feature_size
    tf_num_layers: int = 3
    tf_d_ffn: int = 1024
    tf_dropout: float = 0.0
    bev_upsample_factor: int = 2  # FPN: first bilinear upsample of the fused map, before resizing to bev_feature_size


@dataclasses.dataclass(frozen=True)
class DecoderConfig:
    """Diffusion decoder (DiffusionDrive layer, cascaded)."""

    num_layers: int = 2
    d_ffn: int = 1024
    dropout: float = 0.1
    pos_embed_dim: int = 64  # sine embedding size per waypoint (half for y, half for x; DiffusionDrive hidden_dim)
    ego_attention: Literal["fused", "raw"] = "fused"  # cross-ego attention keys: ego' (author train path) or raw ego token


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    d_model: int = 256
    num_heads: int = 8
    num_poses: int = 8
    encoder: EncoderConfig = dataclasses.field(default_factory=EncoderConfig)
    decoder: DecoderConfig = dataclasses.field(default_factory=DecoderConfig)
    # Ablation switches (paper's M0-M4 and plug-and-play tables).
    residual_modelling: bool = True  # False: predict the trajectory itself (vanilla min-max norm)
    # "mlp": plain Transfuser head; "ego_mlp": NAVSIM's blind ego-status MLP (resad_jax/model/ego_mlp.py)
    trajectory_head: Literal["diffusion", "mlp", "ego_mlp"] = "diffusion"
    # Candidate headings: "head" = the decoder's independent heading output (tanh * pi); "positions" =
    # derived from the predicted positions (direction of each displacement, previous heading kept
    # under 0.1 m of motion), so the LQR tracker is never told to face away from where it is asked to go.
    candidate_heading: Literal["head", "positions"] = "head"
    dtype: Literal["float32", "bfloat16"] = "float32"  # compute dtype (params stay float32)


@dataclasses.dataclass(frozen=True)
class ResidualConfig:
    """Inertial reference, IRP and PRNorm (paper sec. 3.2-3.3)."""

    horizon_s: float = 4.0
    interval_s: float = 0.5
    lateral_velocity: bool = True  # False: v0 = (vx, 0) (author branch)
    use_prnorm: bool = True
    prnorm_granularity: Literal["per_point", "per_axis"] = "per_point"
    gamma: float = 1.0
    eps: float = 1e-6
    use_perturbation: bool = True  # IRP on/off (off = K copies of the unperturbed reference)
    sigma_v: tuple[float, float] = (1.5, 0.75)  # (sigma_vx, sigma_vy) in m/s
    # Speed-relative IRP (0 = off, the paper's constant sigma): below this ego speed (m/s) sigma_v
    # shrinks in proportion to the speed, to no less than sigma_min_scale of it, so that a stopped or
    # crawling ego (a red light, a yield) is not pushed metres forward by the perturbation
    # (TRAINING.md, "Speed-relative IRP").
    sigma_full_speed: float = 0.0
    sigma_min_scale: float = 0.1
    keep_unperturbed_mode0: bool = False
    fit_with_perturbation: bool = True
    fit_draws_per_scene: int = 4


@dataclasses.dataclass(frozen=True)
class DiffusionConfig:
    num_timesteps: int = 1000
    schedule: Literal["scaled_linear", "linear", "cosine"] = "scaled_linear"
    beta_start: float = 1e-4
    beta_end: float = 0.02
    spacing: Literal["leading", "trailing"] = "leading"
    clip_sample: bool = True  # clip x0 to [-gamma, gamma] in DDIM steps
    # Initial x of the sampler at the first DDIM timestep t1: "noise" = N(0, I) (whatever t1 is; with
    # `leading` t1 = 500 that input is out of the training distribution, which there is
    # sqrt(a_t1) x0 + sqrt(1 - a_t1) eps); "reference" = q_sample(PRNorm(0), t1, eps), the zero residual
    # (the inertial reference itself, DiffusionDrive's truncated diffusion from its anchor) noised to t1,
    # i.e. exactly a training input at t1 for a ground truth equal to the reference.
    sampler_start: Literal["noise", "reference"] = "noise"
    # Training timesteps t ~ U{train_t_min, ..., num_timesteps - 1} (0 = the paper's full range). The
    # 2-step sampler evaluates the model at two timesteps only ([500, 0] leading, [999, 499]
    # trailing); with t >= train_t_min the steps of training go to the noise levels the sampler uses
    # (a recipe option, off by default; TRAINING.md, "Training where the sampler evaluates").
    train_t_min: int = 0


@dataclasses.dataclass(frozen=True)
class RankerConfig:
    enabled: bool = True
    num_layers: int = 2
    d_ffn: int = 1024
    # With training.ranker_source="cached": V k-means trajectories of the train split's expert futures
    # appended to every ranker-cache row after its K candidates (scored in each scene), so the ranker also
    # learns from trajectories the body does not draw on the scenes it was fit to (Hydra-MDP / GTRS score
    # such a vocabulary); inference ranks the body's candidates alone. 0 = none (the paper).
    vocabulary_size: int = 0
    # R independent rankers (own initialisations and dropout, trained side by side on the same rows, the
    # loss the mean of their losses); what picks and what is reported are the mean of their logits. The
    # ranker's own training noise is half of the pick's seed spread on the benchmark; four rankers did
    # not measurably help there (TRAINING.md, "Pedestrians among the agents; an ensemble of rankers;
    # the vocabulary on the longer body"). 1 = one ranker (the paper).
    ensemble: int = 1
    # A self-attention among a scene's candidates before each block's cross-attention (GTRS's
    # HydraTrajHead), so that each candidate is scored beside the others; in the ranker cache's rows only
    # the body's K_train candidates are its keys, not the vocabulary (`model/ranker.ranker_key_mask`).
    # false = each candidate scored alone (the paper). TRAINING.md, "Candidates that see each other".
    candidate_attention: bool = False
    stage: Literal["second", "joint"] = "second"
    # What the ranker's candidates attend to (the paper's E_env): "scene" = the encoder's keyval tokens
    # (fused BEV grid + status token); "perception" = those plus the 30 agent queries and the BEV feature
    # map (pooled to at most bev_tokens_side^2 tokens), and each candidate's embedding also gets the BEV
    # feature map sampled at its waypoints (as the decoder's grid-sample attention), so collisions and
    # road edges along the candidate are visible to the ranker.
    context: Literal["scene", "perception"] = "scene"
    bev_tokens_side: int = 8
    # With context="perception": also give each pose of a candidate the BEV semantic head's class
    # probabilities at that point (road, walkway, centreline, static object, vehicle, pedestrian), so
    # the hazards that are not among the vehicle-only agent queries (pedestrians) are explicit
    # (TRAINING.md, "Where M4 loses on test").
    semantic_at_waypoints: bool = False
    # With context="perception": also give each pose the raw LiDAR occupancy along the segment that
    # leads to it (the input histogram pooled to 1 m cells, its max within 0 / +-1 / +-2 cells;
    # `model/ranker.occupancy_at_points`). A deviation from the paper's E_env (the encoder's output):
    # the sensor itself, where the tiny encoder's agent head misses most obstacles (TRAINING.md,
    # "LiDAR occupancy at the ranker's waypoints").
    lidar_at_waypoints: bool = False
    metrics_version: Literal["v1", "v2"] = "v1"  # v1 heads: nc dac ep ttc c; v2 adds ddc tlc lk
    # The soft target of the "imi" head (a softmax over the K candidates): "expert" = the paper's
    # softmax_K(-||tau_i - tau_gt||^2), imitation of the logged trajectory; "pdms" = softmax_K(S_i / T)
    # with S_i the candidate's own PDMS (EPDMS under scoring.version v2) from the scorer and T =
    # imitation_temperature, i.e. a listwise target that ranks the K candidates of one scene against
    # each other by the metric the pick is judged on (TRAINING.md, "A listwise PDMS target").
    imitation_target: Literal["expert", "pdms"] = "expert"
    imitation_temperature: float = 0.1
    # What picks the plan among the K candidates when the ranker is enabled: "ranker" = the argmax of the
    # ranker's selection score (the paper); "decoder" = the argmax of the diffusion decoder's per-mode
    # score (M0's pick; the ranker is still trained and its logits still reported). With
    # training.choose_pick_on_val the validation after the ranker stage sets it (TRAINING.md, "Choosing
    # the pick on val").
    pick: Literal["ranker", "decoder"] = "ranker"
    # Selection: sum_m w_m log sigmoid(s_m) + w_imi log softmax(imi).
    weight_imitation: float = 1.0
    weight_nc: float = 1.0
    weight_dac: float = 1.0
    weight_ep: float = 1.0
    weight_ttc: float = 1.0
    weight_c: float = 1.0
    weight_ddc: float = 1.0
    weight_tlc: float = 1.0
    weight_lk: float = 1.0


@dataclasses.dataclass(frozen=True)
class LossConfig:
    space: Literal["normalized", "metric"] = "normalized"
    assignment: Literal["all", "winner"] = "all"
    mode_reduction: Literal["mean", "sum"] = "mean"  # over the K modes (paper writes a sum; mean keeps weights K-independent)
    trajectory_weight: float = 12.0
    heading_weight: float = 1.0
    agent_class_weight: float = 10.0
    agent_box_weight: float = 1.0
    bev_semantic_weight: float = 14.0
    ranker_imitation_weight: float = 1.0
    ranker_metric_weight: float = 1.0
    # Decoder per-mode score head (what picks with ranker.enabled=false, ablation M0): DiffusionDrive's
    # classification of the mode closest to the ground truth (the mode whose last-layer prediction has
    # the lowest mean L2 to the GT is the positive, the others negatives), sigmoid focal loss
    # (alpha 0.25, gamma 2, summed over modes, mean over samples, summed over decoder layers) with
    # DiffusionDrive's weight 10. 0 = no loss on the head (the old behaviour).
    mode_score_weight: float = 10.0


@dataclasses.dataclass(frozen=True)
class TrainingConfig:
    seed: int = 0
    num_modes: int = 20  # K_train
    num_epochs: int = 100
    max_steps: int = 0  # 0 = derived from num_epochs
    learning_rate: float = 6e-4
    min_learning_rate: float = 1e-6
    weight_decay: float = 1e-4
    warmup_epochs: float = 3.0
    grad_clip_norm: float = 0.0  # 0 = off; global-norm clip of the body's ("main") gradients
    # Global-norm clip of the ranker's gradients (0 = off). Separate from grad_clip_norm: clipping the
    # ranker at 1.0 cost 0.016-0.033 of val pick on the tiny recipe (TRAINING.md, "The in-training vs lab
    # ranker gap").
    ranker_grad_clip_norm: float = 0.0
    log_every_steps: int = 50
    checkpoint_every_steps: int = 1000
    keep_checkpoints: int = 3
    eval_every_steps: int = 5000
    ranker_steps: int = 0  # second-stage ranker steps; must be > 0 when ranker.enabled with ranker.stage="second"
    # Where the second-stage ranker's inputs come from. "online": every step encodes its batch, samples
    # K candidates and scores them with the jnp PDM scorer (the program that does all of it is compiled
    # for the step). "cached": the body is frozen in that stage, so at its start every train scene is
    # encoded, sampled `ranker_draws` times (K_train candidates each, fresh noise and IRP draws) and
    # scored once; the steps then train the ranker alone on random minibatches of that cache
    # (milliseconds per step, no scorer in the step). Memory: the ranker's context per scene (tiny
    # config ~100 KB; the paper config's BEV map is ~4 MB per scene, so use "online" at navtrain size).
    ranker_source: Literal["online", "cached"] = "online"
    ranker_draws: int = 4
    # Fraction of the train split's logs kept out of the diffusion stage and the PRNorm fit; the cached
    # ranker stage draws its candidates on them alone (ranker_source="cached"). 0: on the whole train
    # split, i.e. on scenes the frozen body was fit to, where its candidates almost never fail, so the
    # ranker learns little about what fails on new scenes (TRAINING.md, "A ranker that trains on scenes
    # the body has not seen").
    ranker_holdout: float = 0.0
    eval_max_scenes: int = 0  # validation uses the first N scenes of data.val_split (0 = all)
    # Validations of the final (ranker) stage score both picks (ranker.pick "ranker" and "decoder") on the
    # same val candidates; the checkpoint's validation score is the better one and its meta records that
    # pick ("pick"), which `checkpoint.load_for_inference` applies (export, evaluate). A ranker that picks
    # below the decoder's own score on val is then not what the export uses. Needs ranker.enabled.
    choose_pick_on_val: bool = False
    # Exponential moving average of the body (every parameter outside the ranker, and the BatchNorm
    # statistics), updated after each diffusion-stage step with decay min(ema_decay, (1 + n) / (10 + n))
    # at the n-th update (the usual warm-up, so the average does not remember the initialisation).
    # 0 = off (the paper: no EMA is mentioned; DiffusionDrive's recipe has none). When on, validation,
    # the ranker stage (its cache and online candidates), evaluation and the export use the averaged
    # body with the live ranker (`resad_jax.training.state.inference_variables`).
    ema_decay: float = 0.0
    mesh_model_axis: int = 1  # >1 shards params over a 'model' axis


@dataclasses.dataclass(frozen=True)
class EvaluationConfig:
    k_infer: int = 20
    num_steps: int = 2
    version: Literal["v1", "v2"] = "v1"
    k_sweep: tuple[int, ...] = (1, 2, 5, 10, 20, 50, 100, 200)
    batch_size: int = 8
    render: int = 0
    allow_incomplete: bool = False
    # The pick also ranks the ranker's trajectory vocabulary (`ranker.vocabulary_size` k-means
    # trajectories of the train split's expert futures, saved with the checkpoint): the plan is the
    # best-selected of the body's K candidates and those V, as Hydra-MDP / GTRS pick from a scored
    # vocabulary. A deviation from the paper (its ranker picks among the K candidates alone), off by
    # default; it needs ranker.enabled, ranker.pick="ranker" and ranker.vocabulary_size > 0.
    # Validation during training still picks among the body's candidates (TRAINING.md, "The
    # vocabulary at inference").
    vocabulary: bool = False


@dataclasses.dataclass(frozen=True)
class Config:
    name: str = "resad"
    data: DataConfig = dataclasses.field(default_factory=DataConfig)
    model: ModelConfig = dataclasses.field(default_factory=ModelConfig)
    residual: ResidualConfig = dataclasses.field(default_factory=ResidualConfig)
    diffusion: DiffusionConfig = dataclasses.field(default_factory=DiffusionConfig)
    ranker: RankerConfig = dataclasses.field(default_factory=RankerConfig)
    scoring: ScoringConfig = dataclasses.field(default_factory=ScoringConfig)
    loss: LossConfig = dataclasses.field(default_factory=LossConfig)
    training: TrainingConfig = dataclasses.field(default_factory=TrainingConfig)
    evaluation: EvaluationConfig = dataclasses.field(default_factory=EvaluationConfig)


# --------------------------------------------------------------------------
# Type conversion
# --------------------------------------------------------------------------


def _field_types(cls) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _type_name(tp) -> str:
    origin = typing.get_origin(tp)
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in typing.get_args(tp))
    return getattr(tp, "__name__", str(tp))


def _convert(key: str, value: Any, tp) -> Any:
    """Converts `value` (a string from the command line, or a JSON value) to `tp`."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        non_none = [a for a in args if a is not type(None)]
        if value is None or (isinstance(value, str) and value.lower() in ("none", "null")):
            if type(None) in args:
                return None
        return _convert(key, value, non_none[0])
    if origin is Literal:
        for allowed in args:
            if value == allowed or (isinstance(value, str) and str(allowed) == value):
                return allowed
        raise ConfigError(f"{key}: {value!r} is not {_type_name(tp)}")
    if origin is tuple:
        if isinstance(value, str):
            text = value.strip().strip("()[]")
            items = [v.strip() for v in text.split(",") if v.strip()] if text else []
        elif isinstance(value, (list, tuple)):
            items = list(value)
        else:
            raise ConfigError(f"{key}: expected a tuple, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(f"{key}[{i}]", v, args[0]) for i, v in enumerate(items))
        if len(items) != len(args):
            raise ConfigError(f"{key}: expected {len(args)} values, got {len(items)} ({value!r})")
        return tuple(_convert(f"{key}[{i}]", v, a) for i, (v, a) in enumerate(zip(items, args)))
    if tp is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "1", "yes", "on"):
            return True
        if isinstance(value, str) and value.lower() in ("false", "0", "no", "off"):
            return False
        raise ConfigError(f"{key}: expected a bool (true/false), got {value!r}")
    if tp is int:
        if isinstance(value, bool):
            raise ConfigError(f"{key}: expected an int, got {value!r}")
        if isinstance(value, int):
            return value
        if isinstance(value, float) and value.is_integer():
            return int(value)
        try:
            return int(str(value))
        except ValueError:
            raise ConfigError(f"{key}: expected an int, got {value!r}") from None
    if tp is float:
        if isinstance(value, bool):
            raise ConfigError(f"{key}: expected a float, got {value!r}")
        try:
            return float(value)
        except (TypeError, ValueError):
            raise ConfigError(f"{key}: expected a float, got {value!r}") from None
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key}: expected a string, got {value!r}")
        return value
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(f"{key}: expected a mapping for section {tp.__name__}, got {value!r}")
        return from_dict(value, tp, prefix=key + ".")
    raise ConfigError(f"{key}: unsupported field type {tp!r}")


# --------------------------------------------------------------------------
# Dict / JSON
# --------------------------------------------------------------------------


def to_dict(config) -> dict[str, Any]:
    """Nested plain dict (tuples become lists)."""
    out = {}
    for f in dataclasses.fields(config):
        v = getattr(config, f.name)
        if dataclasses.is_dataclass(v):
            out[f.name] = to_dict(v)
        elif isinstance(v, tuple):
            out[f.name] = list(v)
        else:
            out[f.name] = v
    return out


def from_dict(data: dict[str, Any], cls=Config, prefix: str = ""):
    """Builds `cls` from a nested dict; unknown keys raise, missing keys take defaults."""
    hints = _field_types(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    unknown = [k for k in data if k not in names]
    if unknown:
        raise ConfigError(
            f"unknown config key {prefix + unknown[0]!r}; allowed keys in "
            f"{prefix.rstrip('.') or 'the root'}: {', '.join(names)}"
        )
    kwargs = {k: _convert(prefix + k, v, hints[k]) for k, v in data.items()}
    return cls(**kwargs)


def to_json(config) -> str:
    return json.dumps(to_dict(config), indent=2, sort_keys=False)


def from_json(text: str, cls=Config):
    return from_dict(json.loads(text), cls)


def config_hash(config) -> str:
    """A short stable hash of the resolved config (for result tables and caches)."""
    blob = json.dumps(to_dict(config), sort_keys=True).encode()
    return hashlib.sha256(blob).hexdigest()[:12]


def format_tree(config, indent: int = 0) -> str:
    """The resolved config as a readable indented tree."""
    lines = []
    pad = "  " * indent
    for f in dataclasses.fields(config):
        v = getattr(config, f.name)
        if dataclasses.is_dataclass(v):
            lines.append(f"{pad}{f.name}:")
            lines.append(format_tree(v, indent + 1))
        else:
            lines.append(f"{pad}{f.name}: {v!r}")
    return "\n".join(lines)


# --------------------------------------------------------------------------
# Overrides and loading
# --------------------------------------------------------------------------


def override(config, key: str, value: Any):
    """Returns a copy of `config` with the dotted `key` set to `value` (converted)."""
    parts = key.split(".")
    node = config
    path = ""
    for i, part in enumerate(parts):
        names = [f.name for f in dataclasses.fields(node)]
        if part not in names:
            where = path.rstrip(".") or "the root"
            raise ConfigError(f"unknown config key {key!r}: {where} has no field {part!r}; allowed: {', '.join(names)}")
        path += part + "."
        if i < len(parts) - 1:
            node = getattr(node, part)
            if not dataclasses.is_dataclass(node):
                raise ConfigError(f"unknown config key {key!r}: {path.rstrip('.')} is a value, not a section")
    return _set(config, parts, value, key)


def _set(node, parts, value, key):
    name = parts[0]
    if len(parts) == 1:
        tp = _field_types(type(node))[name]
        if dataclasses.is_dataclass(tp) and not isinstance(value, dict):
            raise ConfigError(f"{key} is a section; set one of its fields, e.g. {key}.<field>=...")
        return dataclasses.replace(node, **{name: _convert(key, value, tp)})
    child = _set(getattr(node, name), parts[1:], value, key)
    return dataclasses.replace(node, **{name: child})


def apply_overrides(config, overrides: Sequence[str] | None):
    """Applies `key=value` strings in order."""
    for item in overrides or ():
        if "=" not in item:
            raise ConfigError(f"override {item!r} must look like key=value (e.g. model.d_model=128)")
        k, v = item.split("=", 1)
        config = override(config, k.strip(), v.strip())
    return config


def load_config(path: str | Path, overrides: Sequence[str] | None = None) -> Config:
    """Loads `get_config()` from a Python config file (or a .json) and applies overrides."""
    path = Path(path)
    if not path.exists():
        raise ConfigError(f"config file {path} does not exist")
    if path.suffix == ".json":
        config = from_json(path.read_text())
    else:
        # Variants import their base as `configs.<name>`: make the folder above
        # `configs/` importable while the file runs.
        root = str(path.resolve().parent.parent)
        added = root not in sys.path
        if added:
            sys.path.insert(0, root)
        try:
            spec = importlib.util.spec_from_file_location(f"_resad_config_{path.stem}", path)
            module = importlib.util.module_from_spec(spec)
            assert spec.loader is not None
            spec.loader.exec_module(module)
        finally:
            if added:
                sys.path.remove(root)
        if not hasattr(module, "get_config"):
            raise ConfigError(f"config file {path} has no get_config() function")
        config = module.get_config()
        if not isinstance(config, Config):
            raise ConfigError(f"{path}: get_config() returned {type(config).__name__}, expected resad_jax.config.Config")
    return apply_overrides(config, overrides)
