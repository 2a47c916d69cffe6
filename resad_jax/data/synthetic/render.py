"""Sensors of the synthetic world: pinhole cameras (numpy + PIL) and a ray-cast LiDAR (numpy).

Frames and units: the ego frame is NAVSIM's (origin at the rear axle on the ground, x forward,
y left, z up, metres). The LiDAR sits at ``LIDAR2EGO_T`` = (1.55, 0, 1.87) with identity rotation;
clouds are returned in the **ego frame** (as NAVSIM uses merged clouds). Cameras use OpenCV axes
(x right, y down, z forward); their extrinsics are stored as NAVSIM does, ``sensor2lidar_rotation``
(3x3, columns = camera axes in the lidar frame) and ``sensor2lidar_translation``; the layout follows
nuPlan's rig (F0 forward, L0/R0 +-55 deg, L1/R1 +-110 deg, L2/R2 +-150 deg, B0 backward, about 1.65 m
high, 0.9 deg down-pitch). Intrinsics: f = 1545 px at 1920 wide, scaled with the image width;
principal point at the image centre. Images are rendered undistorted, so ``distortion`` is zero
(real nuPlan cameras have radial distortion; NAVSIM ignores it).

Camera render: the ground (road, lane markings, walkways, crosswalks, stop lines, carparks, grass)
is rasterised per frame with PIL into an ego-frame texture (``TEX_RES`` m/px) and looked up with a
per-camera, precomputed pixel -> ground-point table (inverse perspective mapping, flat ground);
the sky is a gradient; boxes (agents, buildings, traffic-light poles and heads coloured by their
state) are drawn as shaded cuboids, far to near (painter's algorithm), faces clipped at the near
plane. LiDAR: ``beams`` elevation angles in [-25, 5] deg x ``azimuth_steps`` azimuths, each ray
intersected with the ground plane and every box (slab test), nearest hit kept, range limit
``max_range``, Gaussian range noise ``noise_m``; returns inside the ego footprint are dropped.
"""

from __future__ import annotations

import math

import numpy as np
from PIL import Image, ImageDraw

from resad_jax import geometry as geo
from resad_jax.data.synthetic.world import LANES_PER_DIR, WorldMap

CAMERA_LAYOUT = {
    # name: (yaw deg, translation in the lidar frame)
    "CAM_F0": (0.0, (0.40, 0.00, -0.22)),
    "CAM_L0": (55.0, (0.25, 0.50, -0.22)),
    "CAM_R0": (-55.0, (0.25, -0.50, -0.22)),
    "CAM_L1": (110.0, (-0.65, 0.95, -0.22)),
    "CAM_R1": (-110.0, (-0.65, -0.95, -0.22)),
    "CAM_L2": (150.0, (-2.15, 0.85, -0.22)),
    "CAM_R2": (-150.0, (-2.15, -0.85, -0.22)),
    "CAM_B0": (180.0, (-2.65, 0.00, -0.27)),
}
RENDERED_CAMERAS = ("CAM_L0", "CAM_F0", "CAM_R0")
LIDAR2EGO_T = np.array([1.55, 0.0, 1.87])
PITCH_DEG = 0.9
FOCAL_1920 = 1545.0

TEX_RES = 0.2
TEX_X = (-60.0, 130.0)
TEX_Y = (-110.0, 110.0)
MAX_GROUND_DIST = 140.0

COLORS = dict(grass=(88, 112, 66), road=(68, 68, 72), carpark=(92, 92, 98), walkway=(168, 166, 160),
              white=(235, 235, 230), yellow=(230, 190, 40), haze=(175, 185, 195),
              sky_top=(80, 125, 200), sky_horizon=(170, 195, 225))


class CameraRig:
    """The 8 cameras for an image size: ``.K`` [3, 3], ``.R_s2l`` [3, 3], ``.t_s2l`` [3] per name,
    camera -> ego rotation ``.R_c2e`` and position ``.pos_e``; ``project(name, pts_ego [N, 3])``."""

    def __init__(self, width: int, height: int):
        self.width, self.height = int(width), int(height)
        f = FOCAL_1920 * self.width / 1920.0
        self.cams = {}
        th = math.radians(PITCH_DEG)
        for name, (yaw_deg, t) in CAMERA_LAYOUT.items():
            psi = math.radians(yaw_deg)
            fwd = np.array([math.cos(psi) * math.cos(th), math.sin(psi) * math.cos(th), -math.sin(th)])
            right = np.array([math.sin(psi), -math.cos(psi), 0.0])
            down = np.cross(fwd, right)
            R = np.stack([right, down, fwd], axis=1)  # columns: camera axes in the lidar frame
            K = np.array([[f, 0.0, self.width / 2.0], [0.0, f, self.height / 2.0], [0.0, 0.0, 1.0]])
            t = np.asarray(t, dtype=np.float64)
            self.cams[name] = dict(K=K, R_s2l=R, t_s2l=t, R_c2e=R, pos_e=LIDAR2EGO_T + t)

    def calibration(self, name: str) -> dict:
        c = self.cams[name]
        return dict(sensor2lidar_rotation=c["R_s2l"].copy(), sensor2lidar_translation=c["t_s2l"].copy(),
                    cam_intrinsic=c["K"].copy(), distortion=np.zeros(5))

    def to_camera(self, name: str, pts_ego: np.ndarray) -> np.ndarray:
        c = self.cams[name]
        return (np.asarray(pts_ego, float) - c["pos_e"]) @ c["R_c2e"]

    def project(self, name: str, pts_ego: np.ndarray):
        """Pixel coordinates [N, 2] (u right, v down) and depth [N] of ego-frame points [N, 3]."""
        pc = self.to_camera(name, pts_ego)
        K = self.cams[name]["K"]
        z = pc[:, 2]
        uv = (pc[:, :2] / np.maximum(z[:, None], 1e-9)) * np.array([K[0, 0], K[1, 1]]) + K[:2, 2]
        return uv, z


def _dashes(xy: np.ndarray, dash: float = 3.0, gap: float = 6.0) -> list:
    seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    out = []
    a = 0.0
    while a < s[-1]:
        b = min(a + dash, s[-1])
        q = np.linspace(a, b, 4)
        out.append(np.stack([np.interp(q, s, xy[:, 0]), np.interp(q, s, xy[:, 1])], 1))
        a += dash + gap
    return out


class GroundPainter:
    """Draw list of the world's ground features (world frame), and per-frame ego textures."""

    def __init__(self, world: WorldMap):
        items = []  # (kind, xy, colour, width_m or None for polygons)
        for p in world.road_segments:
            items.append(("poly", p, COLORS["road"], None))
        for i in world.intersections.values():
            items.append(("poly", i.polygon, COLORS["road"], None))
        for gc in world.group_connectors.values():
            items.append(("poly", gc.polygon, COLORS["road"], None))
        for p in world.carparks:
            items.append(("poly", p, COLORS["carpark"], None))
        for p in world.walkways:
            items.append(("poly", p, COLORS["walkway"], None))
        for cw in world.crosswalks:
            a, b = cw.start, cw.end
            L = float(np.linalg.norm(b - a))
            along = (b - a) / L
            nrm = np.array([-along[1], along[0]])
            for k in np.arange(1.0, L - 1.0, 1.2):
                c = a + along * k
                q = np.array([c - nrm * 1.9, c - nrm * 1.9 + along * 0.6, c + nrm * 1.9 + along * 0.6,
                              c + nrm * 1.9])
                items.append(("poly", q, COLORS["white"], None))
        for sl in world.stop_lines.values():
            a0, a1, a2, a3 = sl.polygon
            items.append(("poly", np.array([a1 + (a0 - a1) * 0.3, a1, a2, a3 + (a2 - a3) * 0.7]),
                          COLORS["white"], None))
        for g in world.groups.values():
            lanes = [world.lanes[l] for l in g.lanes]
            items.append(("line", lanes[0].left, COLORS["yellow"], 0.25))
            items.append(("line", lanes[-1].right, COLORS["white"], 0.2))
            for ln in lanes[:-1]:
                for d in _dashes(ln.right):
                    items.append(("line", d, COLORS["white"], 0.18))
        self.items = items
        self.centres = np.stack([it[1].mean(0) for it in items])
        self.radii = np.array([np.linalg.norm(it[1] - it[1].mean(0), axis=1).max() for it in items])

    def texture(self, ego_xy, ego_heading) -> np.ndarray:
        """uint8 [Hx, Wy, 3] ground texture in the ego frame: row = (TEX_X[1] - x) / res,
        col = (TEX_Y[1] - y) / res."""
        H = int(round((TEX_X[1] - TEX_X[0]) / TEX_RES))
        W = int(round((TEX_Y[1] - TEX_Y[0]) / TEX_RES))
        img = Image.new("RGB", (W, H), COLORS["grass"])
        dr = ImageDraw.Draw(img)
        reach = math.hypot(max(abs(TEX_X[0]), TEX_X[1]), TEX_Y[1])
        near = np.nonzero(np.linalg.norm(self.centres - ego_xy[None], axis=1) < reach + self.radii)[0]
        for i in near:
            kind, xy, col, wm = self.items[i]
            x, y = geo.rotate_to_ego_frame(xy - ego_xy[None], ego_heading, xp=np).T
            px = list(zip(((TEX_Y[1] - y) / TEX_RES).tolist(), ((TEX_X[1] - x) / TEX_RES).tolist()))
            if kind == "poly":
                dr.polygon(px, fill=col)
            else:
                dr.line(px, fill=col, width=max(1, int(round(wm / TEX_RES))))
        return np.asarray(img)


class CameraRenderer:
    """Per-camera precomputed ground lookup and the box painter."""

    def __init__(self, rig: CameraRig, names=RENDERED_CAMERAS):
        self.rig = rig
        self.names = tuple(names)
        W, H = rig.width, rig.height
        u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
        self.lut = {}
        for name in self.names:
            cam = rig.cams[name]
            K = cam["K"]
            d_c = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
            d_e = d_c @ cam["R_c2e"].T
            h = cam["pos_e"][2]
            with np.errstate(divide="ignore", invalid="ignore"):
                t = np.where(d_e[..., 2] < -1e-6, -h / d_e[..., 2], np.inf)
            gx = cam["pos_e"][0] + t * d_e[..., 0]
            gy = cam["pos_e"][1] + t * d_e[..., 1]
            dist = np.hypot(gx - cam["pos_e"][0], gy - cam["pos_e"][1])
            ground = np.isfinite(t) & (dist < MAX_GROUND_DIST)
            row = np.where(ground, (TEX_X[1] - gx) / TEX_RES, -1).astype(np.int64)
            col = np.where(ground, (TEX_Y[1] - gy) / TEX_RES, -1).astype(np.int64)
            Ht = int(round((TEX_X[1] - TEX_X[0]) / TEX_RES))
            Wt = int(round((TEX_Y[1] - TEX_Y[0]) / TEX_RES))
            inside = ground & (row >= 0) & (row < Ht) & (col >= 0) & (col < Wt)
            fog = np.clip(1.0 - np.exp(-np.where(ground, dist, 1e3) / 180.0), 0, 1)[..., None]
            # sky gradient by elevation of the ray
            elev = np.clip(d_e[..., 2] / np.linalg.norm(d_e, axis=-1), 0, 1)[..., None] ** 0.6
            sky = (1 - elev) * np.array(COLORS["sky_horizon"]) + elev * np.array(COLORS["sky_top"])
            base = np.where(ground[..., None], np.array(COLORS["haze"], float), sky)
            self.lut[name] = dict(ground=ground, inside=inside, row=row[inside], col=col[inside],
                                  fog=fog, base=base.astype(np.float32))

    def render(self, name: str, texture: np.ndarray, boxes: list) -> np.ndarray:
        """uint8 [H, W, 3] image of camera `name`.

        boxes: list of dict(center [3] ego frame (x, y, z of the box bottom centre), yaw, l, w, h,
        color (r, g, b)) - z is the bottom of the box."""
        L = self.lut[name]
        H, W = self.rig.height, self.rig.width
        img = L["base"].copy()
        g = np.full((H, W, 3), COLORS["grass"], np.float32)
        g[L["inside"]] = texture[L["row"], L["col"]]
        fog = L["fog"]
        img = np.where(L["ground"][..., None], g * (1 - fog) + img * fog, img)
        im = Image.fromarray(np.clip(img, 0, 255).astype(np.uint8), "RGB")
        self._draw_boxes(name, im, boxes)
        return np.asarray(im)

    def _draw_boxes(self, name, im, boxes):
        if not boxes:
            return
        rig = self.rig
        cam = rig.cams[name]
        K = cam["K"]
        dr = ImageDraw.Draw(im)
        order = []
        for b in boxes:
            d = math.hypot(b["center"][0] - cam["pos_e"][0], b["center"][1] - cam["pos_e"][1])
            if d > 150:
                continue
            order.append((d, b))
        order.sort(key=lambda x: -x[0])
        sun = np.array([0.4, 0.3, 0.87])
        for _, b in order:
            corners, faces, normals = _cuboid(b)
            pc = (corners - cam["pos_e"]) @ cam["R_c2e"]
            if np.all(pc[:, 2] < 0.2):
                continue
            col = np.asarray(b["color"], float)
            for f, nrm in zip(faces, normals):
                fc = corners[f].mean(0)
                if np.dot(nrm, cam["pos_e"] - fc) <= 0:
                    continue
                poly = _clip_near(pc[f], 0.2)
                if len(poly) < 3:
                    continue
                uv = poly[:, :2] / poly[:, 2:3] * np.array([K[0, 0], K[1, 1]]) + K[:2, 2]
                if (uv[:, 0].max() < 0 or uv[:, 0].min() > rig.width or uv[:, 1].max() < 0
                        or uv[:, 1].min() > rig.height):
                    continue
                shade = 0.55 + 0.45 * max(0.0, float(np.dot(nrm, sun)))
                fcol = b.get("face_colors", {}).get(int(np.argmax(np.abs(nrm)) * 2 + (nrm.max() > 0.5)), None)
                c = tuple(int(x) for x in np.clip(col * shade, 0, 255)) if fcol is None else fcol
                dr.polygon([tuple(p) for p in uv.tolist()], fill=c)


def _cuboid(b):
    cx, cy, cz = b["center"]
    l, w, h, yaw = b["l"], b["w"], b["h"], b["yaw"]
    c, s = math.cos(yaw), math.sin(yaw)
    xy = geo.box_corners(np.array([cx, cy, yaw, l, w], dtype=np.float64), xp=np)  # FL, RL, RR, FR
    corners = np.concatenate([np.c_[xy, np.full(4, cz)], np.c_[xy, np.full(4, cz + h)]])
    # faces (counter-clockwise seen from outside): bottom 0-3, top 4-7
    faces = [[0, 3, 7, 4], [1, 0, 4, 5], [2, 1, 5, 6], [3, 2, 6, 7], [4, 7, 6, 5]]
    fx, fy = np.array([c, s, 0.0]), np.array([-s, c, 0.0])
    normals = [fx, fy, -fx, -fy, np.array([0.0, 0.0, 1.0])]
    return corners, faces, normals


def _clip_near(poly: np.ndarray, znear: float) -> np.ndarray:
    """Sutherland-Hodgman clip of a polygon [V, 3] (camera frame) to z >= znear."""
    out = []
    n = len(poly)
    for i in range(n):
        a, b = poly[i], poly[(i + 1) % n]
        ina, inb = a[2] >= znear, b[2] >= znear
        if ina:
            out.append(a)
        if ina != inb:
            t = (znear - a[2]) / (b[2] - a[2])
            out.append(a + t * (b - a))
    return np.array(out) if out else np.zeros((0, 3))


# ---------------------------------------------------------------------------------------------
# LiDAR
# ---------------------------------------------------------------------------------------------


class Lidar:
    """Spinning LiDAR: ``beams`` x ``azimuth_steps`` rays from ``LIDAR2EGO_T`` (ego frame)."""

    def __init__(self, beams: int = 32, azimuth_steps: int = 360, max_range: float = 80.0,
                 noise_m: float = 0.02, elev_deg=(-25.0, 5.0)):
        self.beams, self.azimuth_steps = beams, azimuth_steps
        self.max_range, self.noise_m = max_range, noise_m
        el = np.radians(np.linspace(elev_deg[0], elev_deg[1], beams))
        az = np.arange(azimuth_steps) * (2 * np.pi / azimuth_steps)
        E, A = np.meshgrid(el, az, indexing="ij")
        self.dirs = np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], -1).reshape(-1, 3)
        self.ring = np.repeat(np.arange(beams), azimuth_steps).astype(np.float32)
        self.origin = LIDAR2EGO_T.copy()

    def scan(self, boxes: list, rng: np.random.Generator, ego_box=None) -> np.ndarray:
        """float32 [6, N] = x, y, z, intensity, ring, lidar_info (0) in the ego frame.

        boxes: dicts like CameraRenderer.render's, with optional `intensity`. ego_box: a box dict;
        returns inside its footprint are dropped (the ego body; it does not occlude rays - the
        real sensor sits above the roof)."""
        o, D = self.origin, self.dirs
        R = D.shape[0]
        t_best = np.full(R, np.inf)
        inten = np.zeros(R)
        with np.errstate(divide="ignore", invalid="ignore"):
            tg = np.where(D[:, 2] < -1e-9, -o[2] / D[:, 2], np.inf)
        t_best = np.minimum(t_best, tg)
        inten[np.isfinite(tg)] = 0.08
        allb = list(boxes)
        if allb:
            cx = np.array([b["center"][0] for b in allb])
            cy = np.array([b["center"][1] for b in allb])
            cz = np.array([b["center"][2] for b in allb])
            yaw = np.array([b["yaw"] for b in allb])
            hl = np.array([b["l"] / 2 for b in allb])
            hw = np.array([b["w"] / 2 for b in allb])
            hh = np.array([b["h"] for b in allb])
            bi = np.array([b.get("intensity", 0.4) for b in allb])
            keep = np.hypot(cx - o[0], cy - o[1]) < self.max_range + np.hypot(hl, hw)
            idx = np.nonzero(keep)[0]
            c, s = np.cos(yaw[idx]), np.sin(yaw[idx])
            # ray origin / direction in each box frame: [B, 3] and [R, B, 3]
            ox = (o[0] - cx[idx]) * c + (o[1] - cy[idx]) * s
            oy = -(o[0] - cx[idx]) * s + (o[1] - cy[idx]) * c
            oz = o[2] - (cz[idx] + hh[idx] / 2)
            dx = D[:, 0:1] * c + D[:, 1:2] * s
            dy = -D[:, 0:1] * s + D[:, 1:2] * c
            dz = np.broadcast_to(D[:, 2:3], dx.shape)
            tmin = np.zeros_like(dx)
            tmax = np.full_like(dx, np.inf)
            with np.errstate(divide="ignore", invalid="ignore"):
                for oo, dd, half in ((ox, dx, hl[idx]), (oy, dy, hw[idx]), (oz, dz, hh[idx] / 2)):
                    t1 = (-half - oo) / dd
                    t2 = (half - oo) / dd
                    lo = np.minimum(t1, t2)
                    hi = np.maximum(t1, t2)
                    par = np.abs(dd) < 1e-12
                    outside = par & (np.abs(oo) > half)
                    lo = np.where(par, np.where(outside, np.inf, -np.inf), lo)
                    hi = np.where(par, np.where(outside, -np.inf, np.inf), hi)
                    tmin = np.maximum(tmin, lo)
                    tmax = np.minimum(tmax, hi)
            hit = (tmin <= tmax) & (tmax > 0)
            th = np.where(hit, tmin, np.inf)
            k = np.argmin(th, axis=1)
            tb = th[np.arange(R), k]
            closer = tb < t_best
            t_best = np.where(closer, tb, t_best)
            inten = np.where(closer, bi[idx][k], inten)
        valid = np.isfinite(t_best) & (t_best <= self.max_range)
        t = t_best[valid] + rng.normal(0.0, self.noise_m, int(valid.sum()))
        pts = o[None] + t[:, None] * D[valid]
        if ego_box is not None:  # the ego's own body: no returns inside its footprint
            lx, ly = geo.rotate_to_ego_frame(pts[:, :2] - np.asarray(ego_box["center"][:2]), ego_box["yaw"], xp=np).T
            mine = (np.abs(lx) <= ego_box["l"] / 2) & (np.abs(ly) <= ego_box["w"] / 2)
            keep = ~mine
            valid_idx = np.nonzero(valid)[0][keep]
            pts, t = pts[keep], t[keep]
            valid = np.zeros_like(valid)
            valid[valid_idx] = True
        out = np.zeros((6, len(t)), np.float32)
        out[:3] = pts.T
        out[3] = inten[valid] + rng.uniform(0, 0.05, len(t))
        out[4] = self.ring[valid]
        return out
