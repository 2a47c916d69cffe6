"""Pictures: BEV renders of a planned scene, the front camera with the pick projected, the K sweep plot.

matplotlib is imported lazily (only these functions need it). Everything is in the ego frame at
t = 0 (x forward = up in the BEV picture, y left = left).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from resad_jax import geometry as geo
from resad_jax.pdm.constants import EGO_LENGTH, EGO_REAR_AXLE_TO_CENTER, EGO_WIDTH


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def render_bev(path, scoring, candidates, scores, index, references=None, ground_truth=None, title: str = "",
               radius_m: float = 40.0, agent_step: int = 0):
    """BEV of one scene.

    Args:
      scoring: one ScoringScene (numpy leaves): drivable areas, lanes, centerline, agents.
      candidates: [K, T, 3] planned candidates (metres, rad); scores: [K] ranker selection scores
        (colour); index: the pick; references: [K, T, 2] inertial references (dashed) - the residual
        arrows go from each reference's end point to its candidate's end point; ground_truth [T, 3].
      agent_step: the 10 Hz index of `scoring.agent_boxes` to draw (0 = t = 0).
    Writes a PNG at `path` (parents created).
    """
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 7), dpi=100)

    def draw_polys(polys, masks, valid, **kw):
        for poly, m, v in zip(np.asarray(polys), np.asarray(masks), np.asarray(valid)):
            if v and m.any():
                p = poly[m]
                ax.fill(-p[:, 1], p[:, 0], **kw)

    draw_polys(scoring.area_polygons, scoring.area_vertex_mask, scoring.area_valid, color="#dddddd", zorder=0)
    draw_polys(scoring.lane_polygons, scoring.lane_vertex_mask, scoring.lane_valid, facecolor="none",
               edgecolor="#bbbbbb", linewidth=0.5, zorder=1)
    cl = np.asarray(scoring.centerline)[np.asarray(scoring.centerline_mask, bool)]
    if len(cl):
        ax.plot(-cl[:, 1], cl[:, 0], color="#88aa88", linewidth=1, linestyle=":", zorder=2, label="route centreline")
    boxes = np.asarray(scoring.agent_boxes)[agent_step]
    valid = np.asarray(scoring.agent_valid)[agent_step]
    for b, v in zip(boxes, valid):
        if v:
            c = geo.box_corners(np.asarray(b[:5]), xp=np)
            ax.fill(-c[:, 1], c[:, 0], color="#5577cc", alpha=0.7, zorder=3)
    ego = geo.box_corners(np.array([EGO_REAR_AXLE_TO_CENTER, 0.0, 0.0, EGO_LENGTH, EGO_WIDTH]), xp=np)  # rear-axle frame
    ax.fill(-ego[:, 1], ego[:, 0], color="#222222", zorder=4)
    cands = np.asarray(candidates)
    s = np.asarray(scores, np.float64)
    s_norm = (s - s.min()) / max(s.max() - s.min(), 1e-9)
    cmap = plt.get_cmap("viridis")
    if references is not None:
        refs = np.asarray(references)
        for r, c in zip(refs, cands):
            ax.plot(-r[:, 1], r[:, 0], color="#999999", linewidth=0.6, linestyle="--", zorder=5)
            ax.annotate("", xy=(-c[-1, 1], c[-1, 0]), xytext=(-r[-1, 1], r[-1, 0]),
                        arrowprops=dict(arrowstyle="->", color="#cc4444", lw=0.6), zorder=6)
    for k in np.argsort(s_norm):
        ax.plot(-cands[k, :, 1], cands[k, :, 0], color=cmap(s_norm[k]), linewidth=1.0, alpha=0.8, zorder=7)
    pick = cands[int(index)]
    ax.plot(-pick[:, 1], pick[:, 0], color="#ff2222", linewidth=2.5, marker="o", markersize=3, zorder=9, label="pick")
    if ground_truth is not None:
        gt = np.asarray(ground_truth)
        ax.plot(-gt[:, 1], gt[:, 0], color="#00aa00", linewidth=2.0, linestyle="-.", zorder=8, label="ground truth")
    ax.set_xlim(-radius_m, radius_m)
    ax.set_ylim(-radius_m / 4, radius_m * 1.5)
    ax.set_aspect("equal")
    ax.set_xlabel("-y (m, right)")
    ax.set_ylabel("x (m, forward)")
    ax.set_title(title, fontsize=8)
    ax.legend(loc="lower right", fontsize=6)
    sm = plt.cm.ScalarMappable(cmap=cmap, norm=plt.Normalize(s.min(), s.max()))
    fig.colorbar(sm, ax=ax, fraction=0.04, label="ranker score")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, bbox_inches="tight")
    plt.close(fig)
    return path


def project_to_image(points_ego, camera, lidar2ego=None):
    """Projects ego-frame points [N, 3] (rear axle, z = 0 on the ground) into a NAVSIM camera.

    camera: sensor2lidar rotation / translation and intrinsics (no distortion applied).
    lidar2ego: the frame's 4x4 lidar -> ego transform (frame.info["lidar2ego"]); None takes the lidar
    frame as the ego frame. Returns (uv [N, 2] pixels, in_front [N] bool)."""
    pts = np.asarray(points_ego, np.float64)
    if lidar2ego is not None:
        l2e = np.asarray(lidar2ego, np.float64)
        pts = (pts - l2e[:3, 3]) @ l2e[:3, :3]  # ego -> lidar
    rot = np.asarray(camera.sensor2lidar_rotation, np.float64)
    trans = np.asarray(camera.sensor2lidar_translation, np.float64)
    cam = (pts - trans) @ rot  # lidar -> camera: R^T (p - t)
    in_front = cam[:, 2] > 0.5
    k = np.asarray(camera.intrinsics, np.float64)
    uvw = cam @ k.T
    uv = uvw[:, :2] / np.maximum(uvw[:, 2:3], 1e-6)
    return uv, in_front


def render_front_camera(path, image, camera, trajectory, ground_height_m: float = 0.0, lidar2ego=None):
    """The front camera image with `trajectory` [T, 3] (ego frame) drawn on the ground plane (PIL)."""
    from PIL import Image, ImageDraw

    img = Image.fromarray(np.asarray(image, np.uint8)).convert("RGB")
    traj = np.asarray(trajectory, np.float64)
    pts = np.concatenate([np.zeros((1, 2)), traj[:, :2]], 0)
    pts3 = np.concatenate([pts, np.full((len(pts), 1), ground_height_m)], 1)
    uv, ok = project_to_image(pts3, camera, lidar2ego)
    draw = ImageDraw.Draw(img)
    prev = None
    for p, o in zip(uv, ok):
        if o:
            if prev is not None:
                draw.line([tuple(prev), tuple(p)], fill=(255, 40, 40), width=6)
            r = 6
            draw.ellipse([p[0] - r, p[1] - r, p[0] + r, p[1] + r], fill=(255, 220, 0))
            prev = p
        else:
            prev = None
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    img.save(path)
    return path


def plot_k_sweep(path, ks, scores, p_m=None, score_name: str = "PDMS", title: str = ""):
    """Score (and P_m) against K_infer, log-x. Writes a PNG."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5, 3.5), dpi=100)
    ax.plot(ks, scores, marker="o", label=score_name)
    if p_m is not None:
        ax.plot(ks, p_m, marker="s", linestyle="--", label="P_m (mean over candidates)")
    ax.set_xscale("log")
    ax.set_xticks(ks)
    ax.set_xticklabels([str(k) for k in ks])
    ax.set_xlabel("K_infer")
    ax.set_ylabel("score")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(title, fontsize=8)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, bbox_inches="tight")
    plt.close(fig)
    return path
