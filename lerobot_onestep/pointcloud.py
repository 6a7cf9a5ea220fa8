"""Point-cloud observations: depth back-projection, workspace cropping and farthest point sampling.

The policy reads a point cloud as the feature `observation.point_cloud` of shape (num_points, 3) (xyz,
world coordinates in metres) or (num_points, 6) (xyz + rgb in [0, 1]), as in 3D Diffusion Policy (DP3,
Ze et al. 2024): one depth camera, back-projected, cropped to the workspace and farthest-point sampled to
a fixed count. These are pure NumPy functions of arrays; `lerobot_onestep.sim.pointcloud_camera` strings
them together for a MuJoCo camera.

Camera frame convention (MuJoCo's and OpenGL's): x to the right of the image, y up, the camera looking
along -z. Pixel (v, u) is row v (0 at the top of the image, as `mujoco.Renderer.render` returns it) and
column u (0 at the left).
"""

from __future__ import annotations

import math

import numpy as np

# LeRobot has no point-cloud feature type: the cloud is a STATE feature recognised by this key.
OBS_POINT_CLOUD = "observation.point_cloud"
POINT_CLOUD_CHANNELS = (3, 6)


def camera_intrinsics(fovy_deg: float, height: int, width: int) -> tuple[float, float, float, float]:
    """Pinhole intrinsics (fx, fy, cx, cy) in pixels of a camera with vertical field of view `fovy_deg`.

    f = (H / 2) / tan(fovy / 2), fx = fy = f (square pixels, MuJoCo's model), and the principal point is
    the image centre in pixel-centre coordinates: cx = (W - 1) / 2, cy = (H - 1) / 2.
    """
    if not 0 < fovy_deg < 180:
        raise ValueError(f"fovy_deg={fovy_deg!r} is invalid: expected a vertical field of view in (0, 180) degrees.")
    f = (height / 2) / math.tan(math.radians(fovy_deg) / 2)
    return f, f, (width - 1) / 2, (height - 1) / 2


def depth_to_points(depth: np.ndarray, intrinsics: tuple[float, float, float, float]) -> np.ndarray:
    """Back-project a planar depth map (H, W) to camera-frame points (H, W, 3).

    With d = depth[v, u] the distance along the optical axis (what an OpenGL depth buffer holds, and what
    `mujoco.Renderer` returns in metres with depth rendering on):
        x = (u - cx) d / fx,   y = -(v - cy) d / fy,   z = -d
    (y flips because rows grow downwards; z is negative in front of a camera that looks along -z).
    """
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise ValueError(f"depth must be a (H, W) map; got shape {depth.shape}.")
    fx, fy, cx, cy = intrinsics
    v, u = np.indices(depth.shape, dtype=np.float64)
    d = depth.astype(np.float64)
    return np.stack([(u - cx) * d / fx, -(v - cy) * d / fy, -d], axis=-1)


def camera_to_world(points: np.ndarray, cam_pos: np.ndarray, cam_xmat: np.ndarray) -> np.ndarray:
    """Map camera-frame points (..., 3) to the world frame: p_world = cam_pos + R p_cam.

    R = cam_xmat reshaped to (3, 3) is MuJoCo's camera orientation (`data.cam_xmat`): its columns are the
    camera's x (image right), y (image up) and z (backwards, away from what it sees) axes in world
    coordinates, so the viewing direction is -R[:, 2].
    """
    rotation = np.asarray(cam_xmat, dtype=np.float64).reshape(3, 3)
    return np.asarray(points, dtype=np.float64) @ rotation.T + np.asarray(cam_pos, dtype=np.float64)


def crop_to_workspace(points: np.ndarray, low, high) -> np.ndarray:
    """Boolean mask (N,) of the points (N, C) whose xyz lies in the box low <= xyz < high, per axis.

    Extra channels (colour) are ignored; a mask rather than the points so that colours or any other
    per-point array can be cropped with it.
    """
    xyz = np.asarray(points)[..., :3]
    low, high = np.asarray(low, dtype=np.float64), np.asarray(high, dtype=np.float64)
    if low.shape != (3,) or high.shape != (3,) or not (low < high).all():
        raise ValueError(
            f"Workspace box low={low.tolist()}, high={high.tolist()} is invalid: expected 3 values each, low < high."
        )
    return ((xyz >= low) & (xyz < high)).all(axis=-1)


def farthest_point_sample(points: np.ndarray, k: int, start_index: int = 0) -> np.ndarray:
    """Indices (k,) of k points (N, C) chosen by farthest point sampling on xyz, deterministically.

    Starting from points[start_index], each step adds the point farthest from those already chosen:
        i_{j+1} = argmax_i min_{l <= j} || p_i - p_{i_l} ||_2
    (ties go to the lowest index). With fewer than k points (N < k, e.g. after cropping), every point is
    taken once in FPS order and the list is padded by repeating that order cyclically, i.e. index j is
    order[j mod N]. Repeated points leave a max-pooled encoding (DP3) unchanged, so the padded cloud
    encodes exactly as the N points would.
    """
    xyz = np.asarray(points, dtype=np.float64)[..., :3]
    n = xyz.shape[0]
    if n == 0:
        raise ValueError("farthest_point_sample got an empty point cloud: nothing to sample (was the crop box empty?).")
    if not isinstance(k, (int, np.integer)) or k < 1:
        raise ValueError(f"k={k!r} is invalid: expected an integer >= 1.")
    if not 0 <= start_index < n:
        raise ValueError(f"start_index={start_index} is invalid: expected an index in [0, {n}).")
    m = min(k, n)
    order = np.empty(m, dtype=np.int64)
    order[0] = start_index
    x, y, z = np.ascontiguousarray(xyz.T)  # per-axis 1-D arrays: several times faster than (N, 3) rows
    nearest = (x - x[start_index]) ** 2 + (y - y[start_index]) ** 2 + (z - z[start_index]) ** 2
    for j in range(1, m):
        i = int(np.argmax(nearest))
        order[j] = i
        np.minimum(nearest, (x - x[i]) ** 2 + (y - y[i]) ** 2 + (z - z[i]) ** 2, out=nearest)
    if m < k:
        order = order[np.arange(k) % m]
    return order
