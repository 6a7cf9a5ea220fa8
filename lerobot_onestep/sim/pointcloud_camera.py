"""Point clouds of a Meta-World scene from MuJoCo depth cameras, DP3-style (render, crop, sample).

`MetaWorldPointCloud(env)()` renders a metric depth image offscreen from each named camera, back-projects
it to world coordinates with the camera's vertical field of view, position and orientation, keeps the
points inside the workspace box (which also drops the table top) and farthest-point samples a fixed
number of them: the `observation.point_cloud` the DP3 encoder of `onestep_flow` reads.

The workspace box, measured on Meta-World v3's scene (all 50 tasks, seed 0):
- The table top is the plane z = 0 (its box spans x in [-0.7, 0.7], y in [0.2, 1.0]); back-projected
  table pixels land within 1 mm of it, so z >= 5 mm drops the table while keeping objects resting on it.
- Retaining walls 12 cm high stand at y = 0.21, y = 0.99 and x = +-0.69; y in [0.3, 0.975) and
  x in [-0.5, 0.5) leave them out (the back wall took half the points before).
- Task objects lie in x in [-0.46, 0.34], with their fronts at y < 0.975; the hand stays below
  z = 0.5, the robot's upper arm reaches above it.
"""

from __future__ import annotations

import os
from collections.abc import Sequence

# MuJoCo picks its OpenGL backend when it is first imported; EGL renders offscreen without a display.
os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from ..pointcloud import (  # noqa: E402
    camera_intrinsics,
    camera_to_world,
    crop_to_workspace,
    depth_to_points,
    farthest_point_sample,
)
from .metaworld_env import MetaWorldEnv  # noqa: E402

METAWORLD_WORKSPACE_LOW = (-0.5, 0.3, 0.005)
METAWORLD_WORKSPACE_HIGH = (0.5, 0.975, 0.5)


class MetaWorldPointCloud:
    """Fixed-size world-frame point clouds (num_points, 3) or (num_points, 6) of a `MetaWorldEnv`'s scene.

    Args:
        env: The Meta-World env whose current state (`env._env.model` / `env._env.data`) is rendered.
        cameras: Camera name, or names whose clouds are merged before sampling (see
            `MetaWorldEnv`'s cameras: "corner", "corner2", "corner3", "topview", ...).
        num_points: Points per cloud after farthest point sampling; fewer points in the box are padded
            by repetition (see `farthest_point_sample`).
        image_size: Side of the square depth image rendered per camera.
        workspace_low: Lower corner (x, y, z) of the crop box in metres, world frame.
        workspace_high: Upper corner of the crop box.
        use_color: Append each point's rendered rgb in [0, 1], giving (num_points, 6).
    """

    def __init__(
        self,
        env: MetaWorldEnv,
        cameras: str | Sequence[str] = "corner3",
        num_points: int = 512,
        image_size: int = 128,
        workspace_low: Sequence[float] = METAWORLD_WORKSPACE_LOW,
        workspace_high: Sequence[float] = METAWORLD_WORKSPACE_HIGH,
        use_color: bool = False,
    ):
        self.model, self.data = env._env.model, env._env.data
        self.cameras = (cameras,) if isinstance(cameras, str) else tuple(cameras)
        known = [self.model.camera(i).name for i in range(self.model.ncam)]
        for camera in self.cameras:
            if camera not in known:
                raise ValueError(f"Unknown Meta-World camera {camera!r}; expected one of {known}.")
        if not self.cameras:
            raise ValueError(f"cameras={cameras!r} is invalid: expected at least one camera name.")
        if not isinstance(num_points, int) or num_points < 1:
            raise ValueError(f"num_points={num_points!r} is invalid: expected an integer >= 1.")
        self.num_points = num_points
        self.image_size = image_size
        self.workspace_low = np.asarray(workspace_low, dtype=np.float64)
        self.workspace_high = np.asarray(workspace_high, dtype=np.float64)
        crop_to_workspace(np.zeros((0, 3)), self.workspace_low, self.workspace_high)  # validates the box
        self.use_color = use_color
        self._renderer = mujoco.Renderer(self.model, height=image_size, width=image_size)

    def camera_points(self, camera: str) -> np.ndarray:
        """All of one camera's pixels as world-frame points (H * W, 3), or (H * W, 6) with colour."""
        cam_id = self.model.camera(camera).id
        renderer = self._renderer
        renderer.enable_depth_rendering()
        renderer.update_scene(self.data, camera=camera)
        depth = renderer.render()  # metres along the optical axis
        renderer.disable_depth_rendering()
        intrinsics = camera_intrinsics(float(self.model.cam_fovy[cam_id]), self.image_size, self.image_size)
        in_camera_frame = depth_to_points(depth, intrinsics)
        points = camera_to_world(in_camera_frame, self.data.cam_xpos[cam_id], self.data.cam_xmat[cam_id]).reshape(-1, 3)
        if self.use_color:
            renderer.update_scene(self.data, camera=camera)
            renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
            renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
            rgb = renderer.render().reshape(-1, 3) / 255.0
            points = np.concatenate([points, rgb], axis=1)
        return points

    def __call__(self) -> np.ndarray:
        """The current scene's cloud (num_points, 3 or 6), float32, in world coordinates (metres)."""
        points = np.concatenate([self.camera_points(camera) for camera in self.cameras])
        points = points[crop_to_workspace(points, self.workspace_low, self.workspace_high)]
        if len(points) == 0:
            raise RuntimeError(
                f"No point of cameras {list(self.cameras)} lies in the workspace box "
                f"low={self.workspace_low.tolist()}, high={self.workspace_high.tolist()}."
            )
        return points[farthest_point_sample(points, self.num_points)].astype(np.float32)

    def close(self) -> None:
        self._renderer.close()
