"""The `Scene` dataclass: one NAVSIM window of one log (numpy only, no jax).

A scene is `num_history_frames` (default 4, the current frame is the last of them, index 3) followed
by `num_future_frames` (default 10) key frames sampled at 2 Hz (0.5 s apart), as NAVSIM's
`SceneLoader` builds it (NAVSIM-v1 navsim/common/dataclasses.py `Scene.from_scene_dict_list`).

Field names are a cross-area contract (features, synthetic world, training); they are stable.

Frames and units
- Global frame: the map's projected CRS (UTM metres, x east, y north); headings CCW radians.
- Ego frame: origin at the rear-axle centre of that frame's ego, x forward, y left.
- `Frame.ego_pose` = global (x, y, heading) of the rear axle, float64 [3]; heading is the yaw of the
  `ego2global_rotation` quaternion (pyquaternion's `yaw_pitch_roll[0]` formula), as NAVSIM does.
- `Frame.ego_dynamic_state` = [vx, vy, ax, ay] (m/s, m/s^2) in the frame's own ego frame, float64 [4].
  `Frame.ego_velocity` / `Frame.ego_acceleration` return float32 [2] copies, like NAVSIM's EgoStatus.
- `Annotations.boxes` [N, 7] float64 = x, y, z, length, width, height, yaw in the frame's ego frame.
- Camera images: uint8 [H, W, 3] RGB (PIL); LiDAR: float32 [6, N] rows x, y, z, intensity, ring,
  lidar_info, in the ego (rear-axle) frame as stored (NAVSIM does not apply lidar2ego).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np

from resad_jax.geometry import absolute_to_relative_poses, normalize_angle  # noqa: F401  (re-exported: old home)
from resad_jax.data.format import read_jpeg, read_pcd

CAMERA_NAMES = ("CAM_F0", "CAM_L0", "CAM_L1", "CAM_L2", "CAM_R0", "CAM_R1", "CAM_R2", "CAM_B0")
DRIVING_COMMANDS = ("left", "forward", "right", "unknown")


def quaternion_yaw(q) -> float:
    """Yaw of a (w, x, y, z) quaternion, pyquaternion's formula (normalised first)."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.sqrt(np.sum(q * q))
    return float(np.arctan2(2.0 * (q[0] * q[3] - q[1] * q[2]), 1.0 - 2.0 * (q[2] ** 2 + q[3] ** 2)))


@dataclasses.dataclass
class Annotations:
    """Tracked objects of one frame (NAVSIM `Annotations`); all in that frame's ego frame.

    boxes [N, 7] float64 (x, y, z, l, w, h, yaw); names [N] str (vehicle, pedestrian, bicycle,
    traffic_cone, barrier, czone_sign, generic_object); velocity_3d [N, 3] float64 (treated as ego-frame
    velocity, as NAVSIM does); instance_tokens / track_tokens: list[str] of length N (track tokens are
    constant per object over a log).
    """

    boxes: np.ndarray
    names: np.ndarray
    velocity_3d: np.ndarray
    instance_tokens: list
    track_tokens: list

    def __len__(self) -> int:
        return int(self.boxes.shape[0])


@dataclasses.dataclass
class Camera:
    """One camera of one frame: calibration plus a lazily loaded JPEG.

    path: absolute path of the JPEG (None when the log lists no file). sensor2lidar_rotation [3, 3],
    sensor2lidar_translation [3], intrinsics [3, 3], distortion [5] float64 (as stored in the log).
    `load()` decodes with PIL -> uint8 [H, W, 3] RGB; raises `DataFormatError` naming the file.
    """

    name: str
    path: Path | None
    sensor2lidar_rotation: np.ndarray
    sensor2lidar_translation: np.ndarray
    intrinsics: np.ndarray
    distortion: np.ndarray

    def load(self) -> np.ndarray:
        if self.path is None:
            raise FileNotFoundError(f"camera {self.name}: the log lists no image file (expected cams[{self.name!r}]['data_path'])")
        return read_jpeg(self.path)


@dataclasses.dataclass
class Frame:
    """One 2 Hz key frame of a log.

    token: nuPlan lidar_pc token (16 hex); timestamp: int, microseconds (unix).
    ego_pose float64 [3]: global x, y, heading of the rear axle.
    ego_dynamic_state float64 [4]: vx, vy, ax, ay in this frame's ego frame.
    driving_command int64 [4]: one-hot (left, forward, right, unknown), as stored in the log.
    traffic_lights: list of (lane_connector_id: int, is_red: bool).
    roadblock_ids: list[str], the route's roadblock (lane group / lane-group connector) ids.
    annotations: `Annotations` or None (test-only data has none).
    cameras: dict name -> `Camera` (8 cameras in NAVSIM logs).
    lidar_path: absolute path of the merged point cloud (.pcd) or None.
    info: the frame dict exactly as stored in the log pickle (every key; used by the writer).
    """

    token: str
    timestamp: int
    ego_pose: np.ndarray
    ego_dynamic_state: np.ndarray
    driving_command: np.ndarray
    traffic_lights: list
    roadblock_ids: list
    annotations: Annotations | None
    cameras: dict
    lidar_path: Path | None
    info: dict = dataclasses.field(default_factory=dict, repr=False)

    @property
    def ego_velocity(self) -> np.ndarray:
        """float32 [2] (vx, vy) in the ego frame (NAVSIM EgoStatus dtype)."""
        return np.asarray(self.ego_dynamic_state[:2], dtype=np.float32)

    @property
    def ego_acceleration(self) -> np.ndarray:
        """float32 [2] (ax, ay) in the ego frame (NAVSIM EgoStatus dtype)."""
        return np.asarray(self.ego_dynamic_state[2:4], dtype=np.float32)

    def load_camera(self, name: str) -> np.ndarray:
        """uint8 [H, W, 3] RGB image of camera `name` (e.g. "CAM_F0"), decoded on demand."""
        if name not in self.cameras:
            raise KeyError(f"frame {self.token}: no camera {name!r} (has {sorted(self.cameras)})")
        return self.cameras[name].load()

    def load_lidar(self) -> np.ndarray:
        """float32 [6, N] merged point cloud (x, y, z, intensity, ring, lidar_info), ego frame as stored."""
        if self.lidar_path is None:
            raise FileNotFoundError(f"frame {self.token}: the log lists no lidar file (expected 'lidar_path')")
        return read_pcd(self.lidar_path)


@dataclasses.dataclass
class SceneMetadata:
    """Log / scene identifiers (NAVSIM `SceneMetadata` plus the nuPlan ids stored in every frame).

    initial_token: the scene token (= token of the current frame, index num_history_frames - 1).
    scene_token / scene_name: the nuPlan scene the log window comes from.
    """

    log_name: str
    scene_token: str
    map_name: str
    initial_token: str
    num_history_frames: int
    num_future_frames: int
    log_token: str = ""
    scene_name: str = ""
    vehicle_name: str = ""
    split: str = ""


@dataclasses.dataclass
class Scene:
    """One NAVSIM scene: `frames` (history incl. current, then future) + map + metadata.

    token: the scene token (= frames[current_index].token).
    frames: list of `Frame`, length num_history_frames + num_future_frames (4 + 10 by default).
    map_api: the `NuPlanMap` of metadata.map_name (shared, cached per process), or None.
    """

    token: str
    frames: list
    metadata: SceneMetadata
    map_api: Any = None

    @property
    def current_index(self) -> int:
        return self.metadata.num_history_frames - 1

    @property
    def current_frame(self) -> Frame:
        return self.frames[self.current_index]

    @property
    def history_frames(self) -> list:
        return self.frames[: self.metadata.num_history_frames]

    @property
    def future_frames(self) -> list:
        return self.frames[self.metadata.num_history_frames :]

    @property
    def global_ego_poses(self) -> np.ndarray:
        """float64 [F, 3] global rear-axle (x, y, heading) of every frame."""
        return np.stack([f.ego_pose for f in self.frames]).astype(np.float64)

    @property
    def timestamps(self) -> np.ndarray:
        """int64 [F] microseconds."""
        return np.array([f.timestamp for f in self.frames], dtype=np.int64)

    @property
    def frame_tokens(self) -> list:
        return [f.token for f in self.frames]

    def get_future_trajectory(self, num_trajectory_frames: int | None = None) -> np.ndarray:
        """float64 [T, 3] poses of frames current+1 .. current+T relative to the current frame.

        T defaults to num_future_frames (NAVSIM `Scene.get_future_trajectory`); the Transfuser target
        uses T = 8 (4 s at 2 Hz).
        """
        if num_trajectory_frames is None:
            num_trajectory_frames = self.metadata.num_future_frames
        start = self.current_index
        if start + num_trajectory_frames >= len(self.frames):
            raise ValueError(
                f"scene {self.token}: {num_trajectory_frames} future frames requested, "
                f"only {len(self.frames) - start - 1} available"
            )
        poses = self.global_ego_poses[start : start + num_trajectory_frames + 1]
        return absolute_to_relative_poses(poses[0], poses[1:])

    def get_history_trajectory(self, num_trajectory_frames: int | None = None) -> np.ndarray:
        """float64 [H, 3] poses of the last H history frames (incl. current) relative to the current frame."""
        if num_trajectory_frames is None:
            num_trajectory_frames = self.metadata.num_history_frames
        start = self.metadata.num_history_frames - num_trajectory_frames
        poses = self.global_ego_poses[start : self.metadata.num_history_frames]
        return absolute_to_relative_poses(poses[-1], poses)

    def agent_input_ego_poses(self) -> np.ndarray:
        """float64 [H, 3] history ego poses relative to the current frame (NAVSIM AgentInput ego_pose)."""
        return self.get_history_trajectory()
