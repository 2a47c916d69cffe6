"""The ego-status MLP: NAVSIM's blind baseline (`navsim/agents/ego_status_mlp_agent.py`).

Input: the ego status only (driving command one-hot, velocity, acceleration: the 8 values of
`features.ego_status_feature`); no camera, no LiDAR. Output: the 8 future poses [T, 3]. NAVSIM's
agent: 4 linear layers of 512 with ReLU, L1 loss on the poses, Adam lr 1e-4. Here the width is
`model.d_model` (the config sets 512) and the loss is the project's trajectory + heading loss
(`training.compute_losses`, MLP branch: metres without PRNorm, the raw trajectory without TRM).

`EgoStatusMLPModel` implements `resad_jax.model.interface.PlannerModel` (like `resad.ResADModel`), so
train.py, checkpoints, evaluate.py and the leaderboard treat it like any config
(`configs/ego_status_mlp.py`, `model.trajectory_head="ego_mlp"`). Its context has no perception: the
auxiliary agent / BEV outputs are zeros of the target shapes and their loss weights are 0 in the
config.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from resad_jax.residual import inertial_reference


class EgoStatusMLP(nn.Module):
    num_poses: int = 8
    hidden: int = 512
    layers: int = 4

    @nn.compact
    def __call__(self, ego_status):
        h = ego_status.astype(jnp.float32)
        for i in range(self.layers - 1):
            h = nn.relu(nn.Dense(self.hidden, name=f"fc{i}")(h))
        out = nn.Dense(self.num_poses * 3, name=f"fc{self.layers - 1}")(h)
        out = out.reshape(out.shape[:-1] + (self.num_poses, 3))
        # NAVSIM bounds the heading with tanh * pi
        return jnp.concatenate([out[..., :2], jnp.tanh(out[..., 2:]) * jnp.pi], -1)


class EgoStatusMLPModel:
    """The ego-status MLP as a `resad_jax.model.interface.PlannerModel` (no ranker: K = 1)."""

    def __init__(self, config):
        self.config = config
        self.module = EgoStatusMLP(num_poses=config.model.num_poses, hidden=config.model.d_model)

    def init(self, config, key):
        params = self.module.init(key, jnp.zeros((1, 8), jnp.float32))["params"]
        return {"params": {"ego_mlp": params}, "batch_stats": {}}

    def _context(self, variables, features):
        ego = features["ego_status"]
        b = ego.shape[0]
        d = self.config.data
        traj = self.module.apply({"params": variables["params"]["ego_mlp"]}, ego)
        return {"ego_status": ego, "mlp": traj,
                "agent_states": jnp.zeros((b, d.num_agents, 5), jnp.float32),
                "agent_logits": jnp.zeros((b, d.num_agents), jnp.float32),
                "bev_semantic_logits": jnp.zeros((b, d.bev_height, d.bev_width, d.bev_num_classes), jnp.float32)}

    def train_forward(self, variables, features, z_t, t, references, prnorm, key):
        return self._context(variables, features), variables.get("batch_stats") or {}

    def encode(self, variables, features, *, train=False, key=None):
        return self._context(variables, features), variables.get("batch_stats") or {}

    def sample(self, variables, context, ego_status, key, num_modes, num_steps, prnorm):
        traj = context["mlp"]
        if self.config.model.residual_modelling:
            ref = inertial_reference(ego_status[:, 4:6])
            traj = jnp.concatenate([traj[..., :2] + ref, traj[..., 2:]], -1)
        else:
            ref = jnp.zeros_like(traj[..., :2])
        cand = traj[:, None]
        return {"candidates": cand, "references": ref[:, None], "residuals": cand[..., :2] - ref[:, None]}

    def rank(self, variables, candidates, context, *, train=False, key=None, members=False):
        raise ValueError("the ego-status MLP has no ranker (set ranker.enabled=false)")

    def plan(self, variables, features, key, *, num_modes, num_steps, prnorm, noise=None):
        ctx, _ = self.encode(variables, features)
        return self.plan_from_context(variables, ctx, key, num_modes=num_modes, num_steps=num_steps, prnorm=prnorm)

    def plan_from_context(self, variables, context, key, *, num_modes, num_steps, prnorm, noise=None):
        s = self.sample(variables, context, context["ego_status"], key, 1, num_steps, prnorm)
        b = s["candidates"].shape[0]
        return {"trajectory": s["candidates"][:, 0], "candidates": s["candidates"], "references": s["references"],
                "scores": jnp.zeros((b, 1), jnp.float32), "index": jnp.zeros((b,), jnp.int32)}


def num_params(variables) -> int:
    return int(sum(x.size for x in jax.tree.leaves(variables["params"])))
