"""ResNet-18/34: shapes, parameter counts, and the PyTorch state-dict import.

The import is checked two ways: against a float64 numpy forward pass written in PyTorch's NCHW
conventions from a torchvision-layout state dict (always runs), and against torchvision's
resnet34 itself with random weights (skipped when torch / torchvision are not installed).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from resad_jax.model import resnet as R

BLOCKS = R.STAGE_BLOCKS


# --------------------------------------------------------------------------
# A torchvision-layout state dict and a numpy NCHW reference forward
# --------------------------------------------------------------------------


def random_state_dict(arch="resnet18", in_ch=3, width=0.25, seed=0, with_fc=True):
    rng = np.random.default_rng(seed)
    ws = R.stage_widths(width)
    sd = {}

    def conv(name, o, i, k):
        sd[name + ".weight"] = (rng.normal(size=(o, i, k, k)) * np.sqrt(2.0 / (i * k * k))).astype(np.float32)

    def bn(name, c):
        sd[name + ".weight"] = rng.uniform(0.5, 1.5, c).astype(np.float32)
        sd[name + ".bias"] = rng.normal(scale=0.1, size=c).astype(np.float32)
        sd[name + ".running_mean"] = rng.normal(scale=0.1, size=c).astype(np.float32)
        sd[name + ".running_var"] = rng.uniform(0.5, 2.0, c).astype(np.float32)
        sd[name + ".num_batches_tracked"] = np.asarray(7)

    conv("conv1", ws[0], in_ch, 7)
    bn("bn1", ws[0])
    cin = ws[0]
    for s, (n, w) in enumerate(zip(BLOCKS[arch], ws), start=1):
        for b in range(n):
            key = f"layer{s}.{b}"
            conv(key + ".conv1", w, cin, 3)
            bn(key + ".bn1", w)
            conv(key + ".conv2", w, w, 3)
            bn(key + ".bn2", w)
            if b == 0 and (s > 1 or cin != w):
                conv(key + ".downsample.0", w, cin, 1)
                bn(key + ".downsample.1", w)
            cin = w
    if with_fc:
        sd["fc.weight"] = rng.normal(size=(1000, cin)).astype(np.float32)
        sd["fc.bias"] = np.zeros(1000, np.float32)
    return sd


def np_conv(x, w, stride, pad):
    x = np.pad(x, ((0, 0), (0, 0), (pad, pad), (pad, pad)))
    k = w.shape[-1]
    win = np.lib.stride_tricks.sliding_window_view(x, (k, k), axis=(2, 3))[:, :, ::stride, ::stride]
    return np.einsum("nchwij,ocij->nohw", win, w.astype(np.float64))


def np_bn(x, sd, name, eps=1e-5):
    g = lambda s: sd[f"{name}.{s}"].astype(np.float64)[None, :, None, None]  # noqa: E731
    return (x - g("running_mean")) / np.sqrt(g("running_var") + eps) * g("weight") + g("bias")


def np_maxpool(x):
    x = np.pad(x, ((0, 0), (0, 0), (1, 1), (1, 1)), constant_values=-np.inf)
    return np.lib.stride_tricks.sliding_window_view(x, (3, 3), axis=(2, 3))[:, :, ::2, ::2].max(axis=(-1, -2))


def np_resnet_forward(sd, x_nchw, arch):
    relu = lambda t: np.maximum(t, 0)  # noqa: E731
    x = relu(np_bn(np_conv(np.asarray(x_nchw, np.float64), sd["conv1.weight"], 2, 3), sd, "bn1"))
    x = np_maxpool(x)
    outs = []
    for s, n in enumerate(BLOCKS[arch], start=1):
        for b in range(n):
            key = f"layer{s}.{b}"
            stride = 2 if (b == 0 and s > 1) else 1
            y = relu(np_bn(np_conv(x, sd[key + ".conv1.weight"], stride, 1), sd, key + ".bn1"))
            y = np_bn(np_conv(y, sd[key + ".conv2.weight"], 1, 1), sd, key + ".bn2")
            if key + ".downsample.0.weight" in sd:
                x = np_bn(np_conv(x, sd[key + ".downsample.0.weight"], stride, 0), sd, key + ".downsample.1")
            x = relu(x + y)
        outs.append(x)
    return outs


# --------------------------------------------------------------------------
# Tests
# --------------------------------------------------------------------------


def test_resnet34_param_count_and_stage_shapes():
    model = R.ResNet("resnet34")
    x = jax.ShapeDtypeStruct((2, 256, 1024, 3), jnp.float32)
    variables = jax.eval_shape(model.init, jax.random.PRNGKey(0), x)
    n = sum(int(np.prod(v.shape)) for v in jax.tree_util.tree_leaves(variables["params"]))
    assert n == 21_797_672 - (512 * 1000 + 1000)  # torchvision resnet34 without its fc classifier
    outs = jax.eval_shape(model.apply, variables, x)
    assert [o.shape for o in outs] == [(2, 64, 256, 64), (2, 32, 128, 128), (2, 16, 64, 256), (2, 8, 32, 512)]
    lidar = jax.eval_shape(model.init, jax.random.PRNGKey(0), jax.ShapeDtypeStruct((1, 256, 256, 1), jnp.float32))
    assert lidar["params"]["conv1"]["kernel"].shape == (7, 7, 1, 64)


def test_import_matches_numpy_reference_forward():
    # Odd sizes exercise PyTorch's rounding of strided convs and of the padded max-pool.
    sd = random_state_dict("resnet18", in_ch=3, width=0.25, seed=0)
    variables = R.import_torch_resnet(sd)
    x = np.random.default_rng(1).uniform(size=(2, 3, 37, 50)).astype(np.float32)
    got = R.apply_features(variables, jnp.asarray(x.transpose(0, 2, 3, 1)))
    want = np_resnet_forward(sd, x, "resnet18")
    assert [g.shape for g in got] == [(2, 10, 13, 16), (2, 5, 7, 32), (2, 3, 4, 64), (2, 2, 2, 128)]
    for g, w in zip(got, want):
        w = w.transpose(0, 2, 3, 1)
        np.testing.assert_allclose(np.asarray(g), w, rtol=1e-4, atol=1e-4 * np.abs(w).max())


def test_import_structure_and_rebuild_from_variables():
    sd = random_state_dict("resnet34", in_ch=1, width=0.25, seed=2)
    v = R.import_torch_resnet(sd)
    model = R.resnet_from_variables(v)
    assert model.architecture == "resnet34" and model.width_multiplier == 0.25
    init = jax.eval_shape(R.ResNet("resnet34", 0.25).init, jax.random.PRNGKey(0),
                          jax.ShapeDtypeStruct((1, 32, 32, 1), jnp.float32))
    shapes = lambda t: jax.tree_util.tree_map(lambda a: tuple(a.shape), t)  # noqa: E731
    assert shapes(v) == shapes(dict(init))
    np.testing.assert_array_equal(v["params"]["layer2_0"]["downsample_conv"]["kernel"],
                                  sd["layer2.0.downsample.0.weight"].transpose(2, 3, 1, 0))
    np.testing.assert_array_equal(v["batch_stats"]["layer3_5"]["bn2"]["var"], sd["layer3.5.bn2.running_var"])
    # A nested checkpoint (TransFuser: "_backbone.image_encoder.") imports with prefix=.
    nested = {"_backbone.image_encoder." + k: val for k, val in sd.items()}
    nested["_backbone.other.weight"] = np.zeros(3)
    v2 = R.import_torch_resnet(nested, prefix="_backbone.image_encoder.")
    np.testing.assert_array_equal(v2["params"]["conv1"]["kernel"], v["params"]["conv1"]["kernel"])


def test_import_bad_input_raises():
    sd = random_state_dict("resnet18", seed=3)
    with pytest.raises(KeyError, match="prefix"):
        R.import_torch_resnet({"_backbone." + k: v for k, v in sd.items()})
    broken = dict(sd)
    del broken["layer3.1.bn2.running_var"]
    with pytest.raises(KeyError, match="layer3.1.bn2.running_var"):
        R.import_torch_resnet(broken)
    extra = dict(sd, **{"layer1.0.conv3.weight": np.zeros((16, 16, 1, 1))})
    with pytest.raises(ValueError, match="bottleneck"):
        R.import_torch_resnet(extra)
    with pytest.raises(ValueError, match="unused"):
        R.import_torch_resnet(dict(sd, **{"layer5.0.foo": np.zeros(1)}))
    with pytest.raises(ValueError, match="channels"):
        R.apply_features(R.import_torch_resnet(sd), jnp.zeros((1, 32, 32, 1)))


def test_train_mode_batch_stats_momentum():
    sd = random_state_dict("resnet18", in_ch=3, width=0.25, seed=4)
    v = R.import_torch_resnet(sd)
    x = np.random.default_rng(5).uniform(size=(3, 3, 32, 32)).astype(np.float32)
    feats, stats = R.apply_features(v, jnp.asarray(x.transpose(0, 2, 3, 1)), train=True)
    assert len(feats) == 4
    conv = np_conv(x.astype(np.float64), sd["conv1.weight"], 2, 3)
    batch_mean = conv.mean(axis=(0, 2, 3))
    want = 0.9 * sd["bn1.running_mean"] + 0.1 * batch_mean  # PyTorch momentum 0.1
    np.testing.assert_allclose(np.asarray(stats["bn1"]["mean"]), want, rtol=1e-4, atol=1e-5)


def test_import_against_torchvision_resnet34():
    torch = pytest.importorskip("torch", reason="torch is not installed: the torchvision import check is skipped "
                                                "(the numpy-reference import test still runs)")
    tv = pytest.importorskip("torchvision", reason="torchvision is not installed: the torchvision import check is "
                                                   "skipped (the numpy-reference import test still runs)")
    torch.manual_seed(0)
    net = tv.models.resnet34(weights=None)
    with torch.no_grad():  # non-trivial BN statistics and affine parameters
        for m in net.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.normal_(0, 0.1)
                m.running_var.uniform_(0.5, 2.0)
                m.weight.uniform_(0.5, 1.5)
                m.bias.normal_(0, 0.1)
    net.eval()
    x = torch.rand(2, 3, 64, 96)
    with torch.no_grad():
        h = net.maxpool(net.relu(net.bn1(net.conv1(x))))
        want = []
        for layer in (net.layer1, net.layer2, net.layer3, net.layer4):
            h = layer(h)
            want.append(h.permute(0, 2, 3, 1).numpy())
    variables = R.import_torch_resnet(net.state_dict())  # torch tensors in
    got = R.apply_features(variables, jnp.asarray(x.permute(0, 2, 3, 1).numpy()))
    for g, w in zip(got, want):
        assert g.shape == w.shape
        np.testing.assert_allclose(np.asarray(g), w, rtol=1e-4, atol=1e-4 * np.abs(w).max())


def write_safetensors(path, tensors, bf16=()):
    """A writer from the format description (8-byte header length, JSON header, raw data)."""
    import json

    header, chunks, offset = {"__metadata__": {"format": "pt"}}, [], 0
    for name, arr in tensors.items():
        arr = np.ascontiguousarray(arr)
        if name in bf16:
            blob = (arr.astype(np.float32).view(np.uint32) >> 16).astype("<u2").tobytes()
            dtype = "BF16"
        else:
            dtype = {np.float32: "F32", np.float16: "F16", np.int64: "I64"}[arr.dtype.type]
            blob = arr.astype(arr.dtype.newbyteorder("<")).tobytes()
        header[name] = {"dtype": dtype, "shape": list(arr.shape), "data_offsets": [offset, offset + len(blob)]}
        chunks.append(blob)
        offset += len(blob)
    head = json.dumps(header).encode()
    path.write_bytes(len(head).to_bytes(8, "little") + head + b"".join(chunks))


def test_load_safetensors_and_import(tmp_path):
    sd = random_state_dict("resnet18", in_ch=3, width=0.25, seed=6)
    sd = {k: (v.astype(np.int64) if v.ndim == 0 else v) for k, v in sd.items()}
    f = tmp_path / "model.safetensors"
    write_safetensors(f, sd)
    loaded = R.load_safetensors(f)
    assert loaded.keys() == sd.keys()
    for k in sd:
        np.testing.assert_array_equal(loaded[k], sd[k])
    a, b = R.import_torch_resnet(loaded), R.import_torch_resnet(sd)
    jax.tree_util.tree_map(np.testing.assert_array_equal, a, b)
    # float16 and bfloat16 tensors (bf16 = the top 16 bits of float32).
    vals = np.asarray([1.0, -2.5, 0.15625, 3.0e4], np.float32)
    write_safetensors(f, {"h": vals.astype(np.float16).reshape(2, 2), "b": vals}, bf16=("b",))
    got = R.load_safetensors(f)
    np.testing.assert_array_equal(got["h"], vals.astype(np.float16).reshape(2, 2))
    np.testing.assert_array_equal(got["b"], (vals.view(np.uint32) & 0xFFFF0000).view(np.float32))
    with pytest.raises(FileNotFoundError, match="nothere"):
        R.load_safetensors(tmp_path / "nothere.safetensors")
    (tmp_path / "bad.safetensors").write_bytes(b"\x05\x00\x00\x00\x00\x00\x00\x00{nope")
    with pytest.raises(ValueError, match="bad.safetensors"):
        R.load_safetensors(tmp_path / "bad.safetensors")


def test_load_safetensors_against_the_reference_library(tmp_path):
    st = pytest.importorskip("safetensors.numpy", reason="the safetensors package is not installed: "
                                                        "the format test above still runs")
    sd = random_state_dict("resnet18", in_ch=1, width=0.25, seed=7, with_fc=False)
    sd = {k: v for k, v in sd.items() if v.ndim > 0}
    st.save_file(sd, str(tmp_path / "m.safetensors"))
    got = R.load_safetensors(tmp_path / "m.safetensors")
    for k in sd:
        np.testing.assert_array_equal(got[k], sd[k])
