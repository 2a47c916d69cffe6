"""The whole encoder against a PyTorch model with the NAVSIM TransFuser / DiffusionDrive structure
and state-dict names (torchvision ResNets, torch.nn.TransformerDecoder, F.interpolate,
AdaptiveAvgPool2d), through `import_torch_transfuser`. Skipped when torch / torchvision are absent.

The PyTorch model below is written for this test from the design notes (TRANSFUSER.md sec. 6-7);
it is not the original code, but it uses PyTorch's own ops for every operation whose semantics
matter (resize, pooling, attention, post-norm decoder).
"""

import dataclasses
import math

import jax
import numpy as np
import pytest

from resad_jax.config import load_config
from resad_jax.model import encoder as E
from tests.conftest import REPO

torch = pytest.importorskip("torch", reason="torch is not installed: the PyTorch encoder comparison is skipped")
tv = pytest.importorskip("torchvision", reason="torchvision is not installed: the PyTorch encoder comparison is skipped")
nn = torch.nn
F = torch.nn.functional


class SelfAttention(nn.Module):
    def __init__(self, c, heads):
        super().__init__()
        self.key, self.query, self.value, self.proj = (nn.Linear(c, c) for _ in range(4))
        self.heads = heads

    def forward(self, x):
        b, t, c = x.shape
        sh = lambda y: y.view(b, t, self.heads, c // self.heads).transpose(1, 2)  # noqa: E731
        k, q, v = sh(self.key(x)), sh(self.query(x)), sh(self.value(x))
        att = torch.softmax(q @ k.transpose(-2, -1) / math.sqrt(k.shape[-1]), dim=-1)
        return self.proj((att @ v).transpose(1, 2).reshape(b, t, c))


class Block(nn.Module):
    def __init__(self, c, heads, exp):
        super().__init__()
        self.ln1, self.ln2 = nn.LayerNorm(c), nn.LayerNorm(c)
        self.attn = SelfAttention(c, heads)
        self.mlp = nn.Sequential(nn.Linear(c, exp * c), nn.ReLU(), nn.Linear(exp * c, c), nn.Dropout(0.1))

    def forward(self, x):
        x = x + self.attn(self.ln1(x))
        return x + self.mlp(self.ln2(x))


class GPT(nn.Module):
    def __init__(self, c, ecfg):
        super().__init__()
        n = ecfg.img_vert_anchors * ecfg.img_horz_anchors + ecfg.lidar_vert_anchors * ecfg.lidar_horz_anchors
        self.pos_emb = nn.Parameter(torch.randn(1, n, c) * 0.2)
        self.blocks = nn.Sequential(*[Block(c, ecfg.gpt_heads, ecfg.gpt_block_exp) for _ in range(ecfg.gpt_layers)])
        self.ln_f = nn.LayerNorm(c)

    def forward(self, img, lid):
        b, c, hi, wi = img.shape
        hl, wl = lid.shape[2:]
        x = torch.cat([img.permute(0, 2, 3, 1).reshape(b, -1, c), lid.permute(0, 2, 3, 1).reshape(b, -1, c)], 1)
        x = self.ln_f(self.blocks(x + self.pos_emb))
        return (x[:, : hi * wi].reshape(b, hi, wi, c).permute(0, 3, 1, 2),
                x[:, hi * wi:].reshape(b, hl, wl, c).permute(0, 3, 1, 2))


def resnet(arch, in_ch):
    net = getattr(tv.models, arch)(weights=None)
    if in_ch != 3:
        net.conv1 = nn.Conv2d(in_ch, 64, 7, 2, 3, bias=False)
    with torch.no_grad():
        for m in net.modules():
            if isinstance(m, nn.BatchNorm2d):
                m.running_mean.normal_(0, 0.1)
                m.running_var.uniform_(0.5, 2.0)
                m.weight.uniform_(0.5, 1.5)
                m.bias.normal_(0, 0.1)
    return net


class Backbone(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        e = cfg.model.encoder
        self.cfg = cfg
        self.image_encoder = resnet(e.image_backbone, 3)
        self.lidar_encoder = resnet(e.lidar_backbone, 1)
        ch = (64, 128, 256, 512)
        self.transformers = nn.ModuleList([GPT(c, e) for c in ch])
        self.lidar_channel_to_img = nn.ModuleList([nn.Conv2d(c, c, 1) for c in ch])
        self.img_channel_to_lidar = nn.ModuleList([nn.Conv2d(c, c, 1) for c in ch])
        bc = e.bev_features_channels
        self.c5_conv = nn.Conv2d(512, bc, 1)
        self.up_conv5 = nn.Conv2d(bc, bc, 3, padding=1)
        self.up_conv4 = nn.Conv2d(bc, bc, 3, padding=1)

    def forward(self, image, lidar):
        e = self.cfg.model.encoder
        ie, le = self.image_encoder, self.lidar_encoder
        img = ie.relu(ie.bn1(ie.conv1(image)))
        lid = le.relu(le.bn1(le.conv1(lidar)))
        for i, name in enumerate(("layer1", "layer2", "layer3", "layer4")):
            if i == 0:
                img, lid = ie.maxpool(img), le.maxpool(lid)
            img, lid = getattr(ie, name)(img), getattr(le, name)(lid)
            ie_emb = F.adaptive_avg_pool2d(img, (e.img_vert_anchors, e.img_horz_anchors))
            le_emb = self.lidar_channel_to_img[i](F.adaptive_avg_pool2d(lid, (e.lidar_vert_anchors,
                                                                             e.lidar_horz_anchors)))
            io, lo = self.transformers[i](ie_emb, le_emb)
            lo = self.img_channel_to_lidar[i](lo)
            img = img + F.interpolate(io, size=img.shape[2:], mode="bilinear", align_corners=False)
            lid = lid + F.interpolate(lo, size=lid.shape[2:], mode="bilinear", align_corners=False)
        p5 = F.relu(self.c5_conv(lid))
        p4 = F.relu(self.up_conv5(F.interpolate(p5, scale_factor=e.bev_upsample_factor, mode="bilinear",
                                                align_corners=False)))
        s = e.bev_feature_size
        p3 = F.relu(self.up_conv4(F.interpolate(p4, size=(s, s), mode="bilinear", align_corners=False)))
        return p3, lid


class AgentHead(nn.Module):
    def __init__(self, d, ffn):
        super().__init__()
        self._mlp_states = nn.Sequential(nn.Linear(d, ffn), nn.ReLU(), nn.Linear(ffn, 5))
        self._mlp_label = nn.Sequential(nn.Linear(d, 1))

    def forward(self, q):
        s = self._mlp_states(q)
        s = torch.cat([s[..., :2].tanh() * 32, s[..., 2:3].tanh() * np.pi, s[..., 3:]], -1)
        return s, self._mlp_label(q).squeeze(-1)


class TorchTransfuser(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        e, d = cfg.model.encoder, cfg.model.d_model
        self.cfg = cfg
        self._backbone = Backbone(cfg)
        n = (cfg.data.lidar_resolution // 32) ** 2
        self._keyval_embedding = nn.Embedding(n + 1, d)
        self._query_embedding = nn.Embedding(1 + cfg.data.num_agents, d)
        self._bev_downscale = nn.Conv2d(512, d, 1)
        self._status_encoding = nn.Linear(8, d)
        bc = e.bev_features_channels
        self._bev_semantic_head = nn.Sequential(nn.Conv2d(bc, bc, 3, padding=1), nn.ReLU(),
                                                nn.Conv2d(bc, cfg.data.bev_num_classes, 1))
        layer = nn.TransformerDecoderLayer(d, cfg.model.num_heads, e.tf_d_ffn, dropout=0.0, batch_first=True)
        self._tf_decoder = nn.TransformerDecoder(layer, e.tf_num_layers)
        self._agent_head = AgentHead(d, e.tf_d_ffn)
        self.bev_proj = nn.Sequential(nn.Linear(d + bc, d), nn.ReLU(), nn.LayerNorm(d))

    def forward(self, camera, lidar, status):
        b = camera.shape[0]
        up, fused = self._backbone(camera, lidar)
        h, w = fused.shape[2:]
        bev = self._bev_downscale(fused).flatten(-2, -1).permute(0, 2, 1)
        keyval = torch.cat([bev, self._status_encoding(status)[:, None]], 1) + self._keyval_embedding.weight[None]
        kv_map = keyval[:, :-1].permute(0, 2, 1).reshape(b, -1, h, w)
        kv_map = F.interpolate(kv_map, size=up.shape[2:], mode="bilinear", align_corners=False)
        cross = torch.cat([kv_map, up], 1).flatten(-2, -1).permute(0, 2, 1)
        cross = self.bev_proj(cross).permute(0, 2, 1).reshape(b, -1, *up.shape[2:])
        q = self._tf_decoder(self._query_embedding.weight[None].repeat(b, 1, 1), keyval)
        states, labels = self._agent_head(q[:, 1:])
        sem = F.interpolate(self._bev_semantic_head(up), size=(self.cfg.data.bev_height, self.cfg.data.bev_width),
                            mode="bilinear", align_corners=False)
        return {
            "bev_feature": cross.permute(0, 2, 3, 1), "agent_tokens": q[:, 1:], "ego_token": q[:, :1],
            "scene_tokens": keyval, "ego_status": status, "agent_states": states, "agent_logits": labels,
            "bev_semantic_logits": sem.permute(0, 2, 3, 1),
        }


def test_encoder_matches_pytorch_transfuser():
    cfg = load_config(REPO / "configs" / "resad_tiny.py")
    # torchvision's BasicBlock ResNets exist at full width only; keep the images small instead.
    cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, encoder=dataclasses.replace(
        cfg.model.encoder, width_multiplier=1.0, gpt_layers=2, tf_num_layers=2)))
    torch.manual_seed(0)
    ref = TorchTransfuser(cfg).eval()
    feats = E.example_features(cfg, 2)
    nchw = lambda x: torch.from_numpy(np.asarray(x).transpose(0, 3, 1, 2).copy())  # noqa: E731
    with torch.no_grad():
        want = ref(nchw(feats["camera"]), nchw(feats["lidar_bev"]), torch.from_numpy(np.array(feats["ego_status"])))
    variables = E.import_torch_transfuser(
        {"agent._transfuser_model." + k: v for k, v in ref.state_dict().items()}, cfg,
        prefix="agent._transfuser_model.")
    got = jax.jit(E.TransfuserEncoder(cfg).apply)(variables, feats)
    print({k: float(np.abs(np.asarray(got[k]) - want[k].numpy()).max()) for k in E.CONTEXT_KEYS})
    for k in E.CONTEXT_KEYS:
        w = want[k].numpy()
        assert got[k].shape == w.shape, k
        np.testing.assert_allclose(np.asarray(got[k]), w, rtol=1e-4, atol=2e-4 * max(1.0, np.abs(w).max()),
                                   err_msg=k)


def test_import_rejects_mismatched_config():
    cfg = load_config(REPO / "configs" / "resad_tiny.py")
    cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, encoder=dataclasses.replace(
        cfg.model.encoder, width_multiplier=1.0)))
    sd = TorchTransfuser(cfg).state_dict()
    bad = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, d_model=32))
    with pytest.raises(ValueError, match="shape"):
        E.import_torch_transfuser(sd, bad)
    del sd["_tf_decoder.layers.0.norm2.weight"]
    with pytest.raises(KeyError, match="norm2"):
        E.import_torch_transfuser(sd, cfg)
