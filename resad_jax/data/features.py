"""Transfuser features and targets of a NAVSIM `Scene` (numpy only, no jax).

Re-implements NAVSIM's `TransfuserFeatureBuilder` / `TransfuserTargetBuilder` (NAVSIM-v1.1 and v2.2
agents/transfuser/transfuser_features.py; design notes ../shared/design/TRANSFUSER.md) so that the
arrays match the official ones (tests/test_features.py checks the navsim_mini fixtures).

Layout differences from NAVSIM (deliberate, per the project contract):
- `camera` is NHWC float32 [H, W, 3] (NAVSIM: CHW); `lidar_bev` is [R, R, 1] (NAVSIM: [1, R, R]);
  `bev_semantic` is int32 (NAVSIM: float32 holding class ids); `trajectory` is float32 (NAVSIM float64).

Features (`build_features(scene, data_config)`), all from the current frame (history index 3):
- `camera` float32 [camera_height, camera_width, 3] in [0, 1], RGB: CAM_L0[28:-28, 416:-416] |
  CAM_F0[28:-28, :] | CAM_R0[28:-28, 416:-416] stitched along the width, then resized with a numpy
  re-implementation of cv2.resize INTER_LINEAR (uint8 fixed point, 11-bit weights). The crop sizes
  scale with the image size (rows round(28 H / 1080), columns round(416 W / 1920)) when the images
  are not 1920x1080 (NAVSIM hard-codes the pixel counts; identical at 1920x1080).
- `lidar_bev` float32 [R, R, 1], R = lidar_resolution: histogram of the points with
  split_height < z < max_height over x, y in [-range, range] (bin edges linspace(-range, range, R+1),
  np.histogramdd semantics: a value equal to the last edge falls in the last bin), index [x_bin, y_bin],
  clipped at hist_max_per_pixel, divided by it. z thresholds are compared in the points' dtype
  (float32), as NAVSIM's numpy code does.
- `ego_status` float32 [8]: driving command one-hot (left, forward, right, unknown), vx, vy, ax, ay.

Targets (`build_targets(scene, data_config)`):
- `trajectory` float32 [8, 3]: poses of the 8 frames after the current one, relative to it.
- `agent_states` float32 [num_agents, 5] (x, y, heading, length, width) and `agent_labels` bool
  [num_agents]: `vehicle` boxes (the names of `agent_classes`; NAVSIM: vehicle only) with centre in
  [-range, range]^2, nearest first.
- `bev_semantic` int32 [bev_height, bev_width], index [x_px, y_px], pixel size
  2 * lidar_range_m / bev_width (0.25 m), x in [0, bev_height * pixel), y_px = y / pixel + bev_width / 2.
  Classes painted in order (later overwrite): 1 road (LANE + INTERSECTION polygons), 2 walkways,
  3 centerlines (LANE + LANE_CONNECTOR baseline paths, polylines of thickness 2 px), 4 static objects
  (czone_sign, barrier, traffic_cone, generic_object boxes), 5 vehicles, 6 pedestrians. Map objects
  are queried within `bev_radius_m` of the ego. The rasteriser (resad_jax/data/raster.py) is a port
  of OpenCV's fillPoly / polylines integer algorithms.

Scoring scenes (the PDM scenario JSON and `build_scoring_scene`) live in resad_jax/data/scoring.py;
the old names here still work for one release with a DeprecationWarning.
"""

from __future__ import annotations

import ctypes

import numpy as np

from resad_jax import geometry as geo
from resad_jax.data import raster

# NAVSIM's Transfuser crop at 1920 x 1080.
_REF_W, _REF_H = 1920, 1080
_CROP_ROWS = 28
_CROP_SIDE_COLS = 416

BEV_CLASSES = ("background", "road", "walkway", "centerline", "static_object", "vehicle", "pedestrian")
STATIC_OBJECT_NAMES = ("czone_sign", "barrier", "traffic_cone", "generic_object")
# The box names of NAVSIM's (nuPlan's) annotations: what data.agent_classes may name.
ANNOTATION_NAMES = ("vehicle", "pedestrian", "bicycle") + STATIC_OBJECT_NAMES
_RESIZE_BITS = 11
_RESIZE_SCALE = 1 << _RESIZE_BITS


class FeatureError(ValueError):
    """Bad input to a feature builder. The message names the scene token / file and what was expected."""


# =============================================================================================
# Camera
# =============================================================================================


def camera_crop_box(height: int, width: int, side: bool) -> tuple[int, int, int, int]:
    """(row0, row1, col0, col1) of NAVSIM's crop of one camera image of size height x width.

    At 1920x1080: rows 28:1052 for every camera, columns 416:1504 for l0 / r0 (all columns for f0).
    Other sizes scale the crop proportionally (rounded to whole pixels).
    """
    r = int(round(_CROP_ROWS * height / _REF_H))
    c = int(round(_CROP_SIDE_COLS * width / _REF_W)) if side else 0
    if height - 2 * r <= 0 or width - 2 * c <= 0:
        raise FeatureError(f"camera image {height}x{width} is too small for the Transfuser crop")
    return r, height - r, c, width - c


def stitch_cameras(l0: np.ndarray, f0: np.ndarray, r0: np.ndarray) -> np.ndarray:
    """uint8 [Hc, Wl + Wf + Wr, 3]: cropped l0 | f0 | r0 (NAVSIM `_get_camera_feature` before resize)."""
    parts = []
    for img, side in ((l0, True), (f0, False), (r0, True)):
        a, b, c, d = camera_crop_box(img.shape[0], img.shape[1], side)
        parts.append(img[a:b, c:d])
    if len({p.shape[0] for p in parts}) != 1:
        raise FeatureError(f"cropped camera heights differ: {[p.shape for p in parts]} (l0, f0, r0)")
    return np.concatenate(parts, axis=1)


def _linear_coeffs(src: int, dst: int):
    """cv2.resize INTER_LINEAR source indices and 11-bit weights along one axis."""
    scale = src / dst
    d = np.arange(dst, dtype=np.float64)
    f = ((d + 0.5) * scale - 0.5).astype(np.float32)
    s = np.floor(f).astype(np.int64)
    f = (f - s.astype(np.float32)).astype(np.float32)
    low = s < 0
    f[low] = 0
    s[low] = 0
    high = s >= src - 1
    f[high] = 0
    s[high] = src - 1
    w1 = np.rint(f * np.float32(_RESIZE_SCALE)).astype(np.int64)
    w0 = np.rint((np.float32(1.0) - f) * np.float32(_RESIZE_SCALE)).astype(np.int64)
    s1 = np.minimum(s + 1, src - 1)
    return s, s1, w0, w1


def _resize_from_rows(rows_img, ri0, ri1, b0, b1, col_take) -> np.ndarray:
    """Fixed-point arithmetic of cv2's 8-bit INTER_LINEAR on pre-gathered source rows.

    rows_img: uint8 [r, W, 3] holding the needed source rows; ri0 / ri1 index it per output row;
    col_take(rows, which) returns the uint8 [r, out_w, 3] columns x0 (which=0) or x1 (which=1) with
    weights a0 / a1 folded in by the caller. Horizontal pass: int S[x0]*a0 + S[x1]*a1
    (HResizeLinear<uchar, int, short>); vertical pass as VResizeLinearVec_32s8u:
    (((S0 >> 4) * b0) >> 16) + (((S1 >> 4) * b1) >> 16), then (v + 2) >> 2.
    """
    h = col_take(rows_img)  # int32 [r, out_w, 3]
    h >>= 4
    v = ((h[ri0] * b0[:, None, None].astype(np.int32)) >> 16) + ((h[ri1] * b1[:, None, None].astype(np.int32)) >> 16)
    v += 2
    v >>= 2
    return np.clip(v, 0, 255).astype(np.uint8)


def _row_plan(r0, r1):
    need = np.unique(np.concatenate([r0, r1]))
    return need, np.searchsorted(need, r0), np.searchsorted(need, r1)


def _arith(a: np.ndarray):
    """(start, step) when `a` is an arithmetic progression with step >= 1, else None."""
    if len(a) == 1:
        return int(a[0]), 1
    d = np.diff(a)
    if d[0] >= 1 and (d == d[0]).all():
        return int(a[0]), int(d[0])
    return None


def _half_pixel_plan(r0, r1, b0, b1, c0, c1, a0, a1, starts):
    """Slices for the even-integer downscale case (every weight 1024/2048, so the 11-bit arithmetic
    reduces exactly to (p00 + p01 + p10 + p11 + 2) >> 2); None when it does not apply."""
    half = _RESIZE_SCALE // 2
    if not ((a0 == half).all() and (a1 == half).all() and (b0 == half).all() and (b1 == half).all()):
        return None
    if not ((r1 == r0 + 1).all() and (c1 == c0 + 1).all()):
        return None
    rows = _arith(r0)
    if rows is None:
        return None
    segs = []
    for k in range(len(starts) - 1):
        lo, hi = np.searchsorted(c0, [starts[k], starts[k + 1]])
        if hi == lo:
            segs.append(None)
            continue
        if c1[hi - 1] >= starts[k + 1]:  # a 2-pixel footprint straddles two cameras
            return None
        ar = _arith(c0[lo:hi] - starts[k])
        if ar is None:
            return None
        segs.append((int(lo), int(hi), ar))
    return rows, segs, len(r0)


def _resize_half_pixel(imgs, boxes, starts, plan):
    (r_start, r_step), segs, n_rows = plan
    width = max(s[1] for s in segs if s)
    out = np.empty((n_rows, width, 3), dtype=np.uint8)
    for img, box, seg in zip(imgs, boxes, segs):
        if seg is None:
            continue
        lo, hi, (c_start, c_step) = seg
        r = box[0] + r_start
        c = box[2] + c_start
        rs = slice(r, r + r_step * (n_rows - 1) + 1, r_step)
        rs1 = slice(r + 1, r + 1 + r_step * (n_rows - 1) + 1, r_step)
        n = hi - lo
        cs = slice(c, c + c_step * (n - 1) + 1, c_step)
        cs1 = slice(c + 1, c + 1 + c_step * (n - 1) + 1, c_step)
        acc = img[rs, cs, :3].astype(np.uint16)
        acc += img[rs, cs1, :3]
        acc += img[rs1, cs, :3]
        acc += img[rs1, cs1, :3]
        acc += 2
        acc >>= 2
        out[:, lo:hi] = acc
    return out


def resize_bilinear_u8(img: np.ndarray, out_h: int, out_w: int) -> np.ndarray:
    """uint8 [H, W, C] -> uint8 [out_h, out_w, C], matching cv2.resize(img, (out_w, out_h)) INTER_LINEAR.

    Half-pixel centres, edge clamping and 11-bit fixed-point weights as OpenCV's 8-bit path (the
    vertical pass rounds like its SIMD kernel). Exact 2x2 averages for integer downscales of 2 and 4.
    """
    if img.ndim != 3 or img.dtype != np.uint8:
        raise FeatureError(f"resize_bilinear_u8 expects uint8 [H, W, C], got {img.dtype} {img.shape}")
    r0, r1, b0, b1 = _linear_coeffs(img.shape[0], out_h)
    c0, c1, a0, a1 = _linear_coeffs(img.shape[1], out_w)
    need, ri0, ri1 = _row_plan(r0, r1)
    a0 = a0.astype(np.int32)[None, :, None]
    a1 = a1.astype(np.int32)[None, :, None]

    def col_take(rows):
        return np.take(rows, c0, axis=1).astype(np.int32) * a0 + np.take(rows, c1, axis=1).astype(np.int32) * a1

    return _resize_from_rows(img[need], ri0, ri1, b0, b1, col_take)


def camera_feature(l0: np.ndarray, f0: np.ndarray, r0: np.ndarray, height: int = 256, width: int = 1024) -> np.ndarray:
    """float32 [height, width, 3] in [0, 1]: resize(l0 | f0 | r0 crops) / 255 (NAVSIM camera_feature, NHWC)."""
    return camera_feature_u8(l0, f0, r0, height, width).astype(np.float32) / np.float32(255.0)


def camera_feature_u8(l0: np.ndarray, f0: np.ndarray, r0: np.ndarray, height: int = 256, width: int = 1024) -> np.ndarray:
    """uint8 [height, width, 3]: the resized l0 | f0 | r0 stitch (camera_feature before / 255).

    Computes only the source pixels the bilinear resize reads (no full stitched copy); the result
    equals `resize_bilinear_u8(stitch_cameras(l0, f0, r0), height, width)` exactly. Images may carry
    a 4th (ignored) channel, as the zero-copy JPEG view does.
    """
    imgs = (l0, f0, r0)
    for name, img in zip(("CAM_L0", "CAM_F0", "CAM_R0"), imgs):
        if img.ndim != 3 or img.shape[2] not in (3, 4) or img.dtype != np.uint8:
            raise FeatureError(f"{name}: expected uint8 [H, W, 3] RGB, got {img.dtype} {img.shape}")
    boxes = [camera_crop_box(img.shape[0], img.shape[1], side) for img, side in zip(imgs, (True, False, True))]
    heights = {b[1] - b[0] for b in boxes}
    if len(heights) != 1:
        raise FeatureError(f"cropped camera heights differ (l0, f0, r0 shapes {[i.shape for i in imgs]})")
    hc = heights.pop()
    widths = [b[3] - b[2] for b in boxes]
    starts = np.cumsum([0] + widths)
    r0_, r1_, b0, b1 = _linear_coeffs(hc, height)
    c0_, c1_, a0, a1 = _linear_coeffs(int(starts[-1]), width)
    fast = _half_pixel_plan(r0_, r1_, b0, b1, c0_, c1_, a0, a1, starts)
    if fast is not None:
        return _resize_half_pixel(imgs, boxes, starts, fast)
    need, ri0, ri1 = _row_plan(r0_, r1_)
    h = np.zeros((len(need), width, 3), dtype=np.int32)
    for k, (img, box) in enumerate(zip(imgs, boxes)):
        rows = img[need + box[0]]  # [r, W, 3] contiguous row copy
        for cols, wts in ((c0_, a0), (c1_, a1)):
            lo, hi = np.searchsorted(cols, [starts[k], starts[k + 1]])  # cols is non-decreasing
            if hi > lo:
                part = np.take(rows, cols[lo:hi] - starts[k] + box[2], axis=1)[:, :, :3].astype(np.int32)
                part *= wts[lo:hi].astype(np.int32)[None, :, None]
                h[:, lo:hi] += part
    return _resize_from_rows(h, ri0, ri1, b0, b1, lambda x: x)


class _ArrowSchema(ctypes.Structure):
    pass


_ArrowSchema._fields_ = [
    ("format", ctypes.c_char_p), ("name", ctypes.c_char_p), ("metadata", ctypes.c_char_p),
    ("flags", ctypes.c_int64), ("n_children", ctypes.c_int64),
    ("children", ctypes.POINTER(ctypes.POINTER(_ArrowSchema))), ("dictionary", ctypes.POINTER(_ArrowSchema)),
    ("release", ctypes.c_void_p), ("private_data", ctypes.c_void_p),
]


class _ArrowArray(ctypes.Structure):
    pass


_ArrowArray._fields_ = [
    ("length", ctypes.c_int64), ("null_count", ctypes.c_int64), ("offset", ctypes.c_int64),
    ("n_buffers", ctypes.c_int64), ("n_children", ctypes.c_int64), ("buffers", ctypes.POINTER(ctypes.c_void_p)),
    ("children", ctypes.POINTER(ctypes.POINTER(_ArrowArray))), ("dictionary", ctypes.POINTER(_ArrowArray)),
    ("release", ctypes.c_void_p), ("private_data", ctypes.c_void_p),
]
_capsule_ptr = ctypes.pythonapi.PyCapsule_GetPointer
_capsule_ptr.restype = ctypes.c_void_p
_capsule_ptr.argtypes = [ctypes.py_object, ctypes.c_char_p]


def _pil_rgb_view(im):
    """Zero-copy uint8 [H, W, 4] (RGB + padding) view of a decoded PIL RGB image (Pillow's Arrow
    export of its 4-byte-per-pixel storage), plus the objects that keep the memory alive; None if
    unavailable."""
    try:
        sc, ac = im.__arrow_c_array__()
        schema = _ArrowSchema.from_address(_capsule_ptr(sc, b"arrow_schema"))
        arr = _ArrowArray.from_address(_capsule_ptr(ac, b"arrow_array"))
        w, h = im.size
        if schema.format != b"+w:4" or arr.n_children != 1 or arr.length != w * h or arr.offset != 0:
            return None
        child = arr.children[0].contents
        if child.n_buffers != 2 or child.length != 4 * w * h or child.offset != 0:
            return None
        buf = (ctypes.c_uint8 * (4 * w * h)).from_address(child.buffers[1])
        view = np.frombuffer(buf, dtype=np.uint8).reshape(h, w, 4)  # RGBX; channel 3 is padding
        return view, (im, sc, ac, buf)
    except Exception:  # noqa: BLE001 - older Pillow / other storage: caller falls back
        return None


def read_camera_rgb(frame, name: str):
    """(uint8 [H, W, 3 or 4] with RGB in channels 0..2, keepalive) of camera `name` of `frame`.

    Fast path: PIL decode + zero-copy view of Pillow's pixel storage (saves the ~15 ms RGBX -> RGB
    packing of np.asarray per 1080p image); identical pixels. Falls back to `frame.load_camera`
    (resad_jax.data.navsim.read_jpeg, which names the file in its errors) for anything unusual.
    """
    cam = frame.cameras.get(name)
    path = getattr(cam, "path", None)
    if path is not None:
        try:
            from PIL import Image

            im = Image.open(path)
            if im.format == "JPEG" and im.mode == "RGB":
                im.load()
                got = _pil_rgb_view(im)
                if got is not None:
                    return got
        except Exception:  # noqa: BLE001 - the fallback reports the error with the file name
            pass
    arr = frame.load_camera(name)
    return arr, None


# =============================================================================================
# LiDAR
# =============================================================================================


def lidar_bev_histogram(
    points: np.ndarray,
    resolution: int = 256,
    range_m: float = 32.0,
    split_height: float = 0.2,
    max_height: float = 100.0,
    hist_max_per_pixel: int = 5,
) -> np.ndarray:
    """float32 [R, R, 1] LiDAR BEV feature from points [N, >= 3] (x, y, z ego frame).

    Keeps z < max_height and z > split_height (compared in the points' dtype), counts points per
    cell of the grid with edges linspace(-range, range, R + 1) on x (rows) and y (columns) with
    np.histogramdd semantics (right-open bins, the last bin closed; points outside are dropped),
    clips at `hist_max_per_pixel` and divides by it.
    """
    counts = lidar_bev_counts(points, resolution, range_m, split_height, max_height, hist_max_per_pixel)
    return lidar_counts_to_feature(counts, hist_max_per_pixel)


def lidar_counts_to_feature(counts: np.ndarray, hist_max_per_pixel: int = 5) -> np.ndarray:
    """uint8 clipped counts [R, R] -> float32 [R, R, 1] = counts / hist_max (float64 division, as NAVSIM)."""
    return (counts.astype(np.float64) / hist_max_per_pixel).astype(np.float32)[:, :, None]


def lidar_bev_counts(
    points: np.ndarray,
    resolution: int = 256,
    range_m: float = 32.0,
    split_height: float = 0.2,
    max_height: float = 100.0,
    hist_max_per_pixel: int = 5,
) -> np.ndarray:
    """uint8 [R, R]: per-cell point counts clipped at `hist_max_per_pixel` (see `lidar_bev_histogram`)."""
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise FeatureError(f"lidar points: expected [N, >=3] (x, y, z), got shape {pts.shape}")
    if not 0 < hist_max_per_pixel < 256:
        raise FeatureError(f"lidar_hist_max_per_pixel must be in 1..255, got {hist_max_per_pixel}")
    dt = pts.dtype if np.issubdtype(pts.dtype, np.floating) else np.float64
    z = pts[:, 2]
    pts = pts[z < np.asarray(max_height, dtype=dt)]
    pts = pts[pts[:, 2] > np.asarray(split_height, dtype=dt)]
    edges = np.linspace(-range_m, range_m, resolution + 1)
    idx = []
    keep = np.ones(len(pts), dtype=bool)
    for d in range(2):
        v = pts[:, d].astype(np.float64)
        i = np.searchsorted(edges, v, side="right")
        i[v == edges[-1]] -= 1
        keep &= (i >= 1) & (i <= resolution)
        idx.append(i - 1)
    flat = idx[0][keep] * resolution + idx[1][keep]
    hist = np.bincount(flat, minlength=resolution * resolution).reshape(resolution, resolution)
    return np.minimum(hist, hist_max_per_pixel).astype(np.uint8)


# =============================================================================================
# Ego status, trajectory, agents
# =============================================================================================


def ego_status_feature(driving_command, velocity, acceleration) -> np.ndarray:
    """float32 [8]: command one-hot (4), ego velocity (vx, vy), ego acceleration (ax, ay)."""
    cmd = np.asarray(driving_command, dtype=np.float32).reshape(-1)
    if cmd.shape != (4,):
        raise FeatureError(f"driving_command: expected 4 values (one-hot), got shape {cmd.shape}")
    return np.concatenate(
        [cmd, np.asarray(velocity, np.float32).reshape(2), np.asarray(acceleration, np.float32).reshape(2)]
    ).astype(np.float32)


def relative_poses(origin, poses) -> np.ndarray:
    """float64 [T, 3]: global poses relative to `origin` (NAVSIM convert_absolute_to_relative_se2_array,
    `geometry.absolute_to_relative_poses`)."""
    return geo.absolute_to_relative_poses(origin, np.asarray(poses, dtype=np.float64).reshape(-1, 3))


def trajectory_target(global_poses: np.ndarray, current_index: int = 3, num_poses: int = 8) -> np.ndarray:
    """float32 [num_poses, 3]: frames current+1 .. current+num_poses relative to the current frame."""
    g = np.asarray(global_poses, dtype=np.float64)
    if g.shape[0] < current_index + num_poses + 1:
        raise FeatureError(f"trajectory target needs {current_index + num_poses + 1} frames, got {g.shape[0]}")
    return relative_poses(g[current_index], g[current_index + 1 : current_index + 1 + num_poses]).astype(np.float32)


def check_agent_classes(classes) -> tuple[str, ...]:
    """`classes` as a tuple; FeatureError unless it is a non-empty tuple of NAVSIM annotation names (a
    typo would silently keep no agents)."""
    classes = tuple(classes)
    if not classes or any(c not in ANNOTATION_NAMES for c in classes):
        raise FeatureError(f"data.agent_classes must be a non-empty tuple of NAVSIM annotation names "
                           f"({', '.join(ANNOTATION_NAMES)}), got {classes!r}")
    return classes


def agent_targets(boxes: np.ndarray, names, num_agents: int = 30, range_m: float = 32.0,
                  classes=("vehicle",)):
    """(agent_states float32 [num_agents, 5], agent_labels bool [num_agents]) from boxes [N, 7].

    boxes: x, y, z, length, width, height, yaw (ego frame). Keeps the boxes whose name is in `classes`
    (NAVSIM's Transfuser: `vehicle` only) and whose centre is in [-range, range]^2 (inclusive), sorted
    by centre distance (float32, np.argsort), first num_agents.
    """
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    names = np.asarray(names).reshape(-1)
    if len(names) != len(boxes):
        raise FeatureError(f"annotations: {len(boxes)} boxes but {len(names)} names")
    classes = check_agent_classes(classes)
    sel = np.isin(names, np.asarray(classes)) & (boxes[:, 0] >= -range_m) & (boxes[:, 0] <= range_m)
    sel &= (boxes[:, 1] >= -range_m) & (boxes[:, 1] <= range_m)
    arr = boxes[sel][:, [0, 1, 6, 3, 4]].astype(np.float32)
    states = np.zeros((num_agents, 5), dtype=np.float32)
    labels = np.zeros(num_agents, dtype=bool)
    if len(arr):
        dist = np.linalg.norm(arr[:, :2], axis=-1)
        order = np.argsort(dist)[:num_agents]
        arr = arr[order]
        states[: len(arr)] = arr
        labels[: len(arr)] = True
    return states, labels


# =============================================================================================
# BEV semantic map
# =============================================================================================


def box_corners_nuplan(x: float, y: float, heading: float, length: float, width: float) -> np.ndarray:
    """float64 [4, 2] corners FL, RL, RR, FR as nuPlan's OrientedBox.geometry (lon then lat translation;
    `geometry.box_corners_nuplan`)."""
    return geo.box_corners_nuplan(np.array([x, y, heading, length, width], dtype=np.float64), xp=np)


def to_local_coords(points: np.ndarray, ego_pose) -> np.ndarray:
    """Global [N, 2] -> ego frame (`geometry.to_ego_frame`: NAVSIM's `_geometry_local_coords` operation
    order, float64)."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    return geo.to_ego_frame(p, np.array([float(v) for v in ego_pose], dtype=np.float64), xp=np)


def coords_to_pixel(coords: np.ndarray, pixel_size: float, bev_width: int) -> np.ndarray:
    """int32 [N, 2] OpenCV points (x_px, y_px) = trunc(x / pixel, y / pixel + bev_width / 2) (NAVSIM)."""
    c = np.asarray(coords, dtype=np.float64).reshape(-1, 2)
    return (c / pixel_size + np.array([[0.0, bev_width / 2.0]])).astype(np.int32)


def bev_semantic_map(
    road_polygons=(),
    walkway_polygons=(),
    centerlines=(),
    boxes=None,
    names=None,
    bev_height: int = 128,
    bev_width: int = 256,
    pixel_size: float = 0.25,
) -> np.ndarray:
    """int32 [bev_height, bev_width] BEV semantic target from ego-frame geometry.

    road_polygons / walkway_polygons: lists of float [V, 2] ego-frame exterior rings; centerlines:
    list of float [P, 2] ego-frame polylines; boxes [N, 7] (x, y, z, l, w, h, yaw) with names [N].
    Each class is rasterised on its own uint8 mask of shape [bev_width, bev_height] (OpenCV rows = y
    pixels, columns = x pixels), transposed to [x_px, y_px] and painted in class order 1..6.
    """
    out = np.zeros((bev_height, bev_width), dtype=np.int32)

    def poly_mask(polys):
        m = np.zeros((bev_width, bev_height), dtype=np.uint8)
        for poly in polys:
            raster.fill_poly(m, [coords_to_pixel(poly, pixel_size, bev_width)], 255)
        return m.T > 0

    def line_mask(lines):
        m = np.zeros((bev_width, bev_height), dtype=np.uint8)
        for line in lines:
            raster.polylines(m, [coords_to_pixel(line, pixel_size, bev_width)], False, 255, thickness=2)
        return m.T > 0

    boxes = np.zeros((0, 7)) if boxes is None else np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    names = np.zeros(0, dtype=str) if names is None else np.asarray(names).reshape(-1)

    def box_polys(kinds):
        return [
            box_corners_nuplan(b[0], b[1], b[-1], b[3], b[4]) for b, n in zip(boxes, names) if str(n) in kinds
        ]

    out[poly_mask(road_polygons)] = 1
    out[poly_mask(walkway_polygons)] = 2
    out[line_mask(centerlines)] = 3
    out[poly_mask(box_polys(STATIC_OBJECT_NAMES))] = 4
    out[poly_mask(box_polys(("vehicle",)))] = 5
    out[poly_mask(box_polys(("pedestrian",)))] = 6
    return out


def map_geometry_for_bev(map_api, ego_pose, radius: float = 32.0):
    """(road_polygons, walkway_polygons, centerlines) in the ego frame, as NAVSIM queries them.

    Road = LANE + INTERSECTION polygons, walkways = WALKWAYS polygons, centerlines = baseline paths of
    LANE + LANE_CONNECTOR objects, each within the square of half-size `radius` around the ego.
    """
    if map_api is None:
        return [], [], []
    xy = (float(ego_pose[0]), float(ego_pose[1]))
    road_objs = map_api.get_proximal_map_objects(xy, radius, ["LANE", "INTERSECTION"])
    walk_objs = map_api.get_proximal_map_objects(xy, radius, ["WALKWAYS"])
    line_objs = map_api.get_proximal_map_objects(xy, radius, ["LANE", "LANE_CONNECTOR"])
    road = [to_local_coords(o.polygon, ego_pose) for lay in ("LANE", "INTERSECTION") for o in road_objs[lay]
            if o.polygon is not None]
    walk = [to_local_coords(o.polygon, ego_pose) for o in walk_objs["WALKWAYS"] if o.polygon is not None]
    lines = [to_local_coords(o.baseline_path, ego_pose) for lay in ("LANE", "LANE_CONNECTOR") for o in line_objs[lay]
             if o.baseline_path is not None]
    return road, walk, lines


# =============================================================================================
# Scene wrappers
# =============================================================================================


def _cfg(config, name, default):
    return getattr(config, name, default) if config is not None else default


def _current(scene):
    return scene.frames[scene.current_index]


def build_features(scene, config=None, *, with_camera: bool = True, with_lidar: bool = True) -> dict:
    """Transfuser features of `scene` (see module docstring). `config` is a `DataConfig` (or None = NAVSIM).

    Returns dict(camera float32 [H, W, 3], lidar_bev float32 [R, R, 1], ego_status float32 [8]).
    Sensor files are read here (lazily from the Scene); errors name the scene token and the file.
    """
    return expand_record(compact_features(scene, config, with_camera=with_camera, with_lidar=with_lidar), config)


def compact_features(scene, config=None, *, with_camera: bool = True, with_lidar: bool = True) -> dict:
    """Like `build_features` but camera as uint8 [H, W, 3] (`camera_u8`) and LiDAR as uint8 clipped
    counts [R, R] (`lidar_counts`): the exact, 4x / 4x smaller form the feature cache stores."""
    frame = _current(scene)
    out = {}
    if with_camera:
        imgs, keep = [], []
        for name in ("CAM_L0", "CAM_F0", "CAM_R0"):
            try:
                img, k = read_camera_rgb(frame, name)
            except Exception as e:  # noqa: BLE001 - re-raised with the scene token
                raise FeatureError(f"scene {scene.token}: camera {name}: {e}") from e
            imgs.append(img)
            keep.append(k)
        try:
            out["camera_u8"] = camera_feature_u8(
                *imgs, height=_cfg(config, "camera_height", 256), width=_cfg(config, "camera_width", 1024)
            )
        except FeatureError as e:
            raise FeatureError(f"scene {scene.token}: {e}") from e
    if with_lidar:
        try:
            pc = frame.load_lidar()
        except Exception as e:  # noqa: BLE001
            raise FeatureError(f"scene {scene.token}: lidar: {e}") from e
        if pc.ndim != 2 or pc.shape[0] < 3:
            raise FeatureError(f"scene {scene.token}: lidar {frame.lidar_path}: expected [6, N], got {pc.shape}")
        out["lidar_counts"] = lidar_bev_counts(
            pc[:3].T,
            resolution=_cfg(config, "lidar_resolution", 256),
            range_m=_cfg(config, "lidar_range_m", 32.0),
            split_height=_cfg(config, "lidar_split_height_m", 0.2),
            max_height=_cfg(config, "lidar_max_height_m", 100.0),
            hist_max_per_pixel=_cfg(config, "lidar_hist_max_per_pixel", 5),
        )
    out["ego_status"] = ego_status_feature(frame.driving_command, frame.ego_velocity, frame.ego_acceleration)
    return out


def expand_record(rec: dict, config=None) -> dict:
    """Compact record (camera_u8, lidar_counts, ...) -> the model's feature dict (camera, lidar_bev, ...).

    Other keys pass through unchanged; the conversion reproduces `build_features` bit for bit.
    """
    out = {}
    for k, v in rec.items():
        if k == "camera_u8":
            out["camera"] = v.astype(np.float32) / np.float32(255.0)
        elif k == "lidar_counts":
            out["lidar_bev"] = lidar_counts_to_feature(v, _cfg(config, "lidar_hist_max_per_pixel", 5))
        else:
            out[k] = v
    return out


def build_targets(scene, config=None, *, num_poses: int = 8) -> dict:
    """Transfuser targets of `scene`: trajectory [8, 3], agent_states [A, 5], agent_labels [A], bev_semantic."""
    frame = _current(scene)
    range_m = _cfg(config, "lidar_range_m", 32.0)
    bev_h, bev_w = _cfg(config, "bev_height", 128), _cfg(config, "bev_width", 256)
    pixel = 2.0 * range_m / bev_w
    ann = frame.annotations
    if ann is None:
        raise FeatureError(f"scene {scene.token}: the current frame has no annotations ('anns'), targets need them")
    traj = trajectory_target(scene.global_ego_poses, scene.current_index, num_poses)
    states, labels = agent_targets(ann.boxes, ann.names, _cfg(config, "num_agents", 30), range_m,
                                   _cfg(config, "agent_classes", ("vehicle",)))
    road, walk, lines = map_geometry_for_bev(scene.map_api, frame.ego_pose, _cfg(config, "bev_radius_m", 32.0))
    bev = bev_semantic_map(road, walk, lines, ann.boxes, ann.names, bev_h, bev_w, pixel)
    return {"trajectory": traj, "agent_states": states, "agent_labels": labels, "bev_semantic": bev}


def build_sample(scene, config=None) -> dict:
    """Features and targets of one scene in one dict (model key names)."""
    return expand_record(compact_sample(scene, config), config)


def compact_sample(scene, config=None) -> dict:
    """`compact_features` + `build_targets` (what the feature cache stores per scene)."""
    out = compact_features(scene, config)
    out.update(build_targets(scene, config))
    return out


# =============================================================================================
# Scoring scene: moved to resad_jax.data.scoring (the one data -> pdm door)
# =============================================================================================

_MOVED_TO_SCORING = ("SCORING_MAP_RADIUS_M", "scoring_map_dict", "scoring_agents", "scene_to_json_dict",
                     "build_scoring_scene")


def __getattr__(name):
    """Deprecated names: the scoring-scene adapter lives in `resad_jax.data.scoring` now."""
    if name in _MOVED_TO_SCORING:
        import warnings

        from resad_jax.data import scoring  # lazy: scoring imports this module

        warnings.warn(f"resad_jax.data.features.{name} moved to resad_jax.data.scoring.{name}; the old name "
                      f"goes away in the next release", DeprecationWarning, stacklevel=2)
        return getattr(scoring, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
