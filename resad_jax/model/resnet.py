"""ResNet-18/34 feature extractors (timm / torchvision layout) in flax.linen, NHWC.

The module mirrors `timm.create_model("resnet34", features_only=True)` (the TransFuser
backbone) and torchvision's `resnet18/34`: stem = conv 7x7/2 (no bias) + BatchNorm + ReLU
+ max-pool 3x3/2 (pad 1); four stages of BasicBlocks (conv3x3-BN-ReLU-conv3x3-BN, identity or
conv1x1/s-BN shortcut, ReLU after the sum); stage strides 1, 2, 2, 2. The four stage outputs
are returned (strides 4, 8, 16, 32 w.r.t. the input).

Parameter names follow the PyTorch state dict so :func:`import_torch_resnet` is a renaming:
`conv1`, `bn1`, `layer{s}_{b}/{conv1,bn1,conv2,bn2,downsample_conv,downsample_bn}`
(PyTorch: `layer{s}.{b}.conv1`, ..., `layer{s}.{b}.downsample.{0,1}`). The classifier
(`fc`) is not part of the feature extractor.

Deviations from PyTorch (documented, all tiny):
- BatchNorm running-variance update uses the biased batch variance (flax) where PyTorch uses
  the unbiased one; momentum is the same (PyTorch 0.1 == flax 0.9).
- Init: convs kaiming-normal fan_out (timm/torchvision), BN scale 1 / bias 0, the last BN of
  each block zero-initialised (timm's `zero_init_last=True`; torchvision's default is False).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import flax.linen as nn

STAGE_BLOCKS = {"resnet18": (2, 2, 2, 2), "resnet34": (3, 4, 6, 3)}
BASE_WIDTHS = (64, 128, 256, 512)
BN_EPS = 1e-5
BN_MOMENTUM = 0.9  # flax convention: running = m * running + (1 - m) * batch (PyTorch momentum 0.1)

_conv_init = nn.initializers.variance_scaling(2.0, "fan_out", "normal")


def stage_widths(width_multiplier: float = 1.0) -> tuple[int, int, int, int]:
    """Channels of the 4 stages: round(64 * m), round(128 * m), ... (at least 1)."""
    if not width_multiplier > 0:
        raise ValueError(f"width_multiplier must be > 0, got {width_multiplier!r}")
    return tuple(max(1, int(round(c * width_multiplier))) for c in BASE_WIDTHS)


def _bn(name: str | None, dtype) -> nn.BatchNorm:
    return nn.BatchNorm(momentum=BN_MOMENTUM, epsilon=BN_EPS, dtype=dtype, name=name)


class BasicBlock(nn.Module):
    """ResNet basic block (two 3x3 convs). x: [B, H, W, Cin] -> [B, H/stride, W/stride, features]."""

    features: int
    stride: int = 1
    zero_init_last: bool = True
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x, train: bool = False):
        ura = not train
        conv = lambda f, k, s, name: nn.Conv(  # noqa: E731
            f, (k, k), strides=(s, s), padding=[(k // 2, k // 2)] * 2, use_bias=False,
            kernel_init=_conv_init, dtype=self.dtype, name=name)
        y = conv(self.features, 3, self.stride, "conv1")(x)
        y = _bn("bn1", self.dtype)(y, use_running_average=ura)
        y = nn.relu(y)
        y = conv(self.features, 3, 1, "conv2")(y)
        bn2 = nn.BatchNorm(momentum=BN_MOMENTUM, epsilon=BN_EPS, dtype=self.dtype, name="bn2",
                           scale_init=nn.initializers.zeros if self.zero_init_last else nn.initializers.ones)
        y = bn2(y, use_running_average=ura)
        if self.stride != 1 or x.shape[-1] != self.features:
            x = conv(self.features, 1, self.stride, "downsample_conv")(x)
            x = _bn("downsample_bn", self.dtype)(x, use_running_average=ura)
        return nn.relu(x + y)


class ResNet(nn.Module):
    """ResNet-18/34 feature extractor.

    Attributes:
      architecture: "resnet18" or "resnet34".
      width_multiplier: scales every channel count (1.0 = the standard network; 0.25 for tiny
        configs gives 16, 32, 64, 128 channels).
      zero_init_last: zero-init the last BN scale of each block (timm default).
      dtype: compute dtype (parameters stay float32).

    The number of input channels is taken from the input (3 for images, 1 for LiDAR BEV).

    `__call__(x [B, H, W, C], train=False)` returns the 4 stage outputs
    `[B, H/4, W/4, c1], [B, H/8, W/8, c2], [B, H/16, W/16, c3], [B, H/32, W/32, c4]`
    (sizes rounded as PyTorch's convs round: out = floor((in + 2p - k) / s) + 1).
    `stem(x, train)` and `stage(i, x, train)` expose the pieces (the TransFuser backbone fuses
    between stages). With `train=True` BatchNorm uses batch statistics and updates the
    `batch_stats` collection (apply with `mutable=["batch_stats"]`).
    """

    architecture: str = "resnet34"
    width_multiplier: float = 1.0
    zero_init_last: bool = True
    dtype: Any = jnp.float32

    def setup(self):
        if self.architecture not in STAGE_BLOCKS:
            raise ValueError(f"ResNet.architecture must be one of {sorted(STAGE_BLOCKS)}, got {self.architecture!r}")
        widths = stage_widths(self.width_multiplier)
        self.conv1 = nn.Conv(widths[0], (7, 7), strides=(2, 2), padding=[(3, 3), (3, 3)], use_bias=False,
                             kernel_init=_conv_init, dtype=self.dtype)
        self.bn1 = _bn(None, self.dtype)
        # Lists assigned in setup are named layer{s}_{b} by flax: the PyTorch names.
        for s, (n, w) in enumerate(zip(STAGE_BLOCKS[self.architecture], widths)):
            setattr(self, f"layer{s + 1}", [
                BasicBlock(w, stride=(2 if (b == 0 and s > 0) else 1), zero_init_last=self.zero_init_last,
                           dtype=self.dtype)
                for b in range(n)
            ])

    @property
    def widths(self) -> tuple[int, int, int, int]:
        return stage_widths(self.width_multiplier)

    def stem(self, x, train: bool = False):
        """conv7x7/2 + BN + ReLU: [B, H, W, C] -> [B, H/2, W/2, c1] (max-pool is in stage 0)."""
        x = self.conv1(x.astype(self.dtype))
        x = self.bn1(x, use_running_average=not train)
        return nn.relu(x)

    def stage(self, index: int, x, train: bool = False):
        """Stage `index` (0..3). Stage 0 starts with the 3x3/2 max-pool (padding counts as -inf)."""
        if index == 0:
            x = nn.max_pool(x, (3, 3), strides=(2, 2), padding=[(1, 1), (1, 1)])
        for block in getattr(self, f"layer{index + 1}"):
            x = block(x, train=train)
        return x

    def __call__(self, x, train: bool = False):
        x = self.stem(x, train)
        outs = []
        for i in range(4):
            x = self.stage(i, x, train)
            outs.append(x)
        return tuple(outs)


# --------------------------------------------------------------------------
# Pure entry points over explicit variables
# --------------------------------------------------------------------------


def resnet_from_variables(variables: Mapping[str, Any], dtype=jnp.float32) -> ResNet:
    """Rebuilds the ResNet module that `variables` belong to (depth and width read off the params)."""
    params = variables["params"] if "params" in variables else variables
    try:
        width0 = int(params["conv1"]["kernel"].shape[-1])
    except (KeyError, TypeError) as e:
        raise ValueError("ResNet variables must contain params['conv1']['kernel'] [7, 7, Cin, C]") from e
    counts = tuple(sum(1 for k in params if k.startswith(f"layer{s}_")) for s in range(1, 5))
    arch = next((a for a, c in STAGE_BLOCKS.items() if c == counts), None)
    if arch is None:
        raise ValueError(f"ResNet variables have {counts} blocks per stage; expected one of {STAGE_BLOCKS}")
    zero_last = bool(np.all(np.asarray(params["layer1_0"]["bn2"]["scale"]) == 0))
    return ResNet(arch, width_multiplier=width0 / 64.0, zero_init_last=zero_last, dtype=dtype)


def init_resnet(key, architecture: str = "resnet34", in_channels: int = 3, width_multiplier: float = 1.0,
                image_size: tuple[int, int] = (64, 64)) -> dict:
    """Initial variables {"params", "batch_stats"} of a ResNet for `in_channels` inputs."""
    model = ResNet(architecture, width_multiplier=width_multiplier)
    x = jnp.zeros((1, *image_size, in_channels), jnp.float32)
    return dict(model.init(key, x))


def apply_features(variables: Mapping[str, Any], images, train: bool = False):
    """Runs the ResNet whose variables are given on NHWC `images` [B, H, W, Cin] (float).

    Returns the 4 stage outputs (tuple). With `train=True` BatchNorm uses batch statistics and
    the result is `(features, new_batch_stats)`.
    """
    images = jnp.asarray(images)
    if images.ndim != 4:
        raise ValueError(f"apply_features: images must be [B, H, W, C] (NHWC), got shape {images.shape}")
    cin = variables["params"]["conv1"]["kernel"].shape[2]
    if images.shape[-1] != cin:
        raise ValueError(f"apply_features: images have {images.shape[-1]} channels (last axis, NHWC), "
                         f"the ResNet's conv1 expects {cin}")
    model = resnet_from_variables(variables)
    if train:
        feats, updates = model.apply(variables, images, train=True, mutable=["batch_stats"])
        return feats, updates["batch_stats"]
    return model.apply(variables, images, train=False)


# --------------------------------------------------------------------------
# PyTorch weight import
# --------------------------------------------------------------------------


def _to_numpy(value) -> np.ndarray:
    if hasattr(value, "detach"):  # torch.Tensor, without importing torch
        value = value.detach().cpu()
        if str(value.dtype) == "torch.bfloat16":
            value = value.float()
        value = value.numpy()
    return np.asarray(value)


_SAFETENSORS_DTYPES = {
    "F64": np.float64, "F32": np.float32, "F16": np.float16, "I64": np.int64, "I32": np.int32,
    "I16": np.int16, "I8": np.int8, "U8": np.uint8, "BOOL": np.bool_,
}


def load_safetensors(path: str | Path) -> dict[str, np.ndarray]:
    """Reads a `.safetensors` file (e.g. timm's `resnet34.a1_in1k/model.safetensors`) into numpy,
    without torch. BF16 tensors are widened to float32. Feed the result to
    :func:`import_torch_resnet`.

    Format: 8-byte little-endian header length N, N bytes of JSON
    {name: {"dtype", "shape", "data_offsets": [begin, end]}, "__metadata__": {...}}, then the data.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"load_safetensors: {path} does not exist")
    raw = path.read_bytes()
    if len(raw) < 8:
        raise ValueError(f"load_safetensors: {path} is too short to be a safetensors file")
    n = int.from_bytes(raw[:8], "little")
    try:
        header = json.loads(raw[8:8 + n].decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"load_safetensors: {path} has no valid safetensors JSON header ({e})") from None
    data = memoryview(raw)[8 + n:]
    out = {}
    for name, info in header.items():
        if name == "__metadata__":
            continue
        dtype, shape, (begin, end) = info["dtype"], tuple(info["shape"]), info["data_offsets"]
        buf = data[begin:end]
        if dtype == "BF16":
            arr = (np.frombuffer(buf, "<u2").astype(np.uint32) << 16).view(np.float32)
        elif dtype in _SAFETENSORS_DTYPES:
            arr = np.frombuffer(buf, np.dtype(_SAFETENSORS_DTYPES[dtype]).newbyteorder("<"))
        else:
            raise ValueError(f"load_safetensors: {path}: tensor {name!r} has unsupported dtype {dtype!r}")
        if arr.size != int(np.prod(shape)):
            raise ValueError(f"load_safetensors: {path}: tensor {name!r} has {arr.size} values for shape {shape}")
        out[name] = arr.reshape(shape).astype(arr.dtype.newbyteorder("="))
    return out


def import_torch_resnet(state_dict: Mapping[str, Any], prefix: str = "", strict: bool = True) -> dict:
    """Maps a torchvision / timm ResNet-18/34 state dict onto this module's variables.

    Args:
      state_dict: name -> torch tensor or numpy array, as `model.state_dict()` gives it
        (torchvision `resnet34()`, timm `resnet34` with or without `features_only`). The
        classifier (`fc.*`) and `num_batches_tracked` entries are ignored.
      prefix: a key prefix to strip and select by, e.g. "_backbone.image_encoder." for a
        TransFuser checkpoint.
      strict: raise if a key under `prefix` is not used (other than fc / num_batches_tracked).

    Returns:
      {"params": ..., "batch_stats": ...} (float32 numpy arrays): conv weights OIHW -> HWIO,
      BN weight/bias -> scale/bias, running_mean/var -> batch_stats mean/var. Use them with
      :func:`apply_features` or place them in an encoder with `encoder.replace_backbone`.
    """
    sd = {k[len(prefix):]: v for k, v in state_dict.items() if k.startswith(prefix)}
    if "conv1.weight" not in sd:
        raise KeyError(f"import_torch_resnet: no '{prefix}conv1.weight' in the state dict "
                       f"(keys start with: {sorted(state_dict)[:5]}...); pass prefix= for nested models")
    used = set()

    def take(key):
        if key not in sd:
            raise KeyError(f"import_torch_resnet: missing '{prefix}{key}' in the state dict")
        used.add(key)
        return _to_numpy(sd[key]).astype(np.float32)

    def conv(key):
        w = take(key + ".weight")
        if w.ndim != 4:
            raise ValueError(f"import_torch_resnet: '{prefix}{key}.weight' has shape {w.shape}, expected OIHW")
        return {"kernel": np.transpose(w, (2, 3, 1, 0))}

    def bn(key):
        p = {"scale": take(key + ".weight"), "bias": take(key + ".bias")}
        s = {"mean": take(key + ".running_mean"), "var": take(key + ".running_var")}
        return p, s

    params, stats = {}, {}
    params["conv1"] = conv("conv1")
    params["bn1"], stats["bn1"] = bn("bn1")
    counts = []
    for s in range(1, 5):
        b = 0
        while f"layer{s}.{b}.conv1.weight" in sd:
            name, key = f"layer{s}_{b}", f"layer{s}.{b}"
            p, st = {}, {}
            p["conv1"] = conv(key + ".conv1")
            p["bn1"], st["bn1"] = bn(key + ".bn1")
            p["conv2"] = conv(key + ".conv2")
            p["bn2"], st["bn2"] = bn(key + ".bn2")
            if f"{key}.conv3.weight" in sd:
                raise ValueError(f"import_torch_resnet: '{prefix}{key}.conv3' found: bottleneck ResNets "
                                 "(50+) are not supported, only resnet18/34")
            if f"{key}.downsample.0.weight" in sd:
                p["downsample_conv"] = conv(key + ".downsample.0")
                p["downsample_bn"], st["downsample_bn"] = bn(key + ".downsample.1")
            params[name], stats[name] = p, st
            b += 1
        counts.append(b)
    if tuple(counts) not in STAGE_BLOCKS.values():
        raise ValueError(f"import_torch_resnet: found {tuple(counts)} blocks per stage; expected one of "
                         f"{STAGE_BLOCKS}")
    if strict:
        ignored = {k for k in sd if k.startswith("fc.") or k.endswith("num_batches_tracked")}
        unused = sorted(set(sd) - used - ignored)
        if unused:
            raise ValueError(f"import_torch_resnet: unused keys {[prefix + k for k in unused[:8]]} "
                             "(pass strict=False to ignore)")
    return {"params": params, "batch_stats": stats}
