"""The NAVSIM / OpenScene file formats: the frame-dict schema and the codecs of the three file kinds
(log pickle, camera JPEG, LiDAR binary PCD). numpy + PIL + pickle; no navsim / nuplan imports.

`resad_jax.data.scene` (the `Frame` / `Camera` sensor loaders) and `resad_jax.data.navsim` (the
`SceneLoader`) both read through this module, so neither imports the other for a codec;
`resad_jax.data.navsim` re-exports every name here. Errors name the file and what was expected
(`DataFormatError`, from `resad_jax.data.gpkg`).
"""

from __future__ import annotations

import pickle
import warnings
from pathlib import Path

import numpy as np

from resad_jax.data.gpkg import DataFormatError

# Keys NAVSIM reads from each frame dict (NAVSIM-v1 dataclasses.py); `anns` is optional (test data).
REQUIRED_FRAME_KEYS = (
    "token",
    "timestamp",
    "log_name",
    "scene_token",
    "map_location",
    "roadblock_ids",
    "traffic_lights",
    "ego2global_translation",
    "ego2global_rotation",
    "ego_dynamic_state",
    "driving_command",
    "cams",
    "lidar_path",
)
ANNOTATION_KEYS = ("gt_boxes", "gt_names", "gt_velocity_3d", "instance_tokens", "track_tokens")
CAMERA_KEYS = ("data_path", "sensor2lidar_rotation", "sensor2lidar_translation", "cam_intrinsic", "distortion")
PCD_FIELDS = ("x", "y", "z", "intensity", "ring", "lidar_info")
_PCD_KEYS = ("version", "fields", "size", "type", "count", "width", "height", "viewpoint", "points", "data")


# --------------------------------------------------------------------------------------------------
# Sensor files
# --------------------------------------------------------------------------------------------------


def read_pcd(path) -> np.ndarray:
    """Binary PCD -> float32 [6, N] (x, y, z, intensity, ring, lidar_info), as nuPlan's
    `LidarPointCloud.from_buffer(..., "pcd").points` returns it.

    Accepts the header nuPlan's parser accepts (keys VERSION FIELDS SIZE TYPE COUNT WIDTH HEIGHT
    VIEWPOINT POINTS DATA, COUNT 1, DATA binary) with fields in any order as long as the six named
    fields are present; TYPE F/U/I of size 1/2/4/8. Raises FileNotFoundError / DataFormatError
    naming the file and what was expected.
    """
    path = Path(path)
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: LiDAR point cloud not found (expected a binary .pcd file)") from None
    return parse_pcd(raw, str(path))


def parse_pcd(raw: bytes, name: str = "<pcd>") -> np.ndarray:
    header = {}
    off = 0
    while True:
        nl = raw.find(b"\n", off)
        if nl < 0:
            raise DataFormatError(f"{name}: PCD header ended before a 'DATA' line (expected a binary PCD header)")
        try:
            line = raw[off:nl].decode("ascii").strip()
        except UnicodeDecodeError:
            raise DataFormatError(f"{name}: PCD header is not ASCII text (expected 'VERSION 0.7', 'FIELDS ...')") from None
        off = nl + 1
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        key = parts[0].lower()
        if key not in _PCD_KEYS:
            raise DataFormatError(f"{name}: unexpected PCD header key {parts[0]!r} (expected one of {list(_PCD_KEYS)})")
        header[key] = parts[1:]
        if key == "data":
            break
    missing = [k for k in _PCD_KEYS if k not in header]
    if missing:
        raise DataFormatError(f"{name}: PCD header lacks {missing} (expected keys {list(_PCD_KEYS)})")
    if header["data"] != ["binary"]:
        raise DataFormatError(f"{name}: PCD 'DATA {' '.join(header['data'])}' (expected 'DATA binary')")
    fields, sizes, types, counts = header["fields"], header["size"], header["type"], header["count"]
    if not len(fields) == len(sizes) == len(types) == len(counts):
        raise DataFormatError(f"{name}: PCD FIELDS/SIZE/TYPE/COUNT have different lengths")
    if any(c != "1" for c in counts):
        raise DataFormatError(f"{name}: PCD COUNT {' '.join(counts)} (expected all 1)")
    absent = [f for f in PCD_FIELDS if f not in fields]
    if absent:
        raise DataFormatError(f"{name}: PCD FIELDS {' '.join(fields)} lack {absent} (expected {' '.join(PCD_FIELDS)})")
    try:
        n = int(header["points"][0])
        dt = np.dtype([(f, {"F": "<f", "U": "<u", "I": "<i"}[t] + s) for f, s, t in zip(fields, sizes, types)])
    except (KeyError, TypeError, ValueError, IndexError) as e:
        raise DataFormatError(f"{name}: bad PCD POINTS/SIZE/TYPE ({e}); expected TYPE F/U/I with SIZE 1/2/4/8") from None
    need = n * dt.itemsize
    if len(raw) - off < need:
        raise DataFormatError(
            f"{name}: PCD data truncated: {len(raw) - off} bytes after the header, expected {need} "
            f"({n} points x {dt.itemsize} bytes)"
        )
    rec = np.frombuffer(raw, dtype=dt, count=n, offset=off)
    return np.array([rec[f] for f in PCD_FIELDS], dtype=np.float32)


def read_jpeg(path) -> np.ndarray:
    """JPEG -> uint8 [H, W, 3] RGB via PIL (NAVSIM: `np.array(Image.open(path))`; non-RGB modes are
    converted to RGB here). Raises FileNotFoundError / DataFormatError naming the file."""
    from PIL import Image, UnidentifiedImageError

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: camera image not found (expected a JPEG file)")
    try:
        with Image.open(path) as im:
            im.load()
            if im.mode != "RGB":
                im = im.convert("RGB")
            arr = np.asarray(im, dtype=np.uint8)
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as e:
        raise DataFormatError(f"{path}: cannot decode the camera image (expected a JPEG, RGB): {e}") from e
    return arr


def read_log(path) -> list:
    """A per-log pickle -> list of frame dicts. Raises naming the file on a missing / truncated / wrong file."""
    path = Path(path)
    try:
        with open(path, "rb") as f, warnings.catch_warnings():
            # OpenScene logs were pickled with numpy 1.x (numpy.core.*); numpy 2 warns on that name.
            warnings.filterwarnings("ignore", message=r"numpy\.core", category=DeprecationWarning)
            frames = pickle.load(f)
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: log pickle not found (expected navsim_logs/<split>/<log>.pkl)") from None
    except (EOFError, pickle.UnpicklingError, AttributeError, ImportError, IndexError, ValueError, TypeError) as e:
        raise DataFormatError(
            f"{path}: truncated or unreadable log pickle (expected a pickled list of frame dicts): "
            f"{type(e).__name__}: {e}"
        ) from e
    if not isinstance(frames, list) or not all(isinstance(fr, dict) for fr in frames):
        raise DataFormatError(f"{path}: log pickle holds {type(frames).__name__} (expected a list of frame dicts)")
    return frames


def check_frame_keys(frame: dict, where: str) -> None:
    """Raise DataFormatError naming `where` if a key NAVSIM reads is missing from the frame dict."""
    missing = [k for k in REQUIRED_FRAME_KEYS if k not in frame]
    if missing:
        raise DataFormatError(f"{where}: frame dict lacks keys {missing} (expected {list(REQUIRED_FRAME_KEYS)})")
    anns = frame.get("anns")
    if anns is not None:
        m = [k for k in ANNOTATION_KEYS if k not in anns]
        if m:
            raise DataFormatError(f"{where}: frame['anns'] lacks keys {m} (expected {list(ANNOTATION_KEYS)})")
