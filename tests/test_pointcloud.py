"""Point clouds: back-projection, camera frame, cropping, FPS, MuJoCo depth cameras and dataset round trip."""

from __future__ import annotations

import math
import os

import numpy as np
import pytest
import torch

os.environ.setdefault("MUJOCO_GL", "egl")

from lerobot_onestep.pointcloud import (  # noqa: E402
    OBS_POINT_CLOUD,
    camera_intrinsics,
    camera_to_world,
    crop_to_workspace,
    depth_to_points,
    farthest_point_sample,
)

from conftest import ACTION_DIM, STATE_DIM, TINY_MODEL, lerobot_cli, run_cli  # noqa: E402

# ========= back-projection and camera frame =========


def test_intrinsics_from_vertical_fov():
    fx, fy, cx, cy = camera_intrinsics(90.0, height=64, width=48)
    assert fx == fy == pytest.approx(32.0)  # (H / 2) / tan(45 deg)
    assert (cx, cy) == (23.5, 31.5)
    with pytest.raises(ValueError, match="fovy_deg=180"):
        camera_intrinsics(180, 8, 8)


def test_flat_plane_at_known_depth_and_a_known_pixel():
    depth = np.full((5, 5), 2.0)
    intrinsics = camera_intrinsics(90.0, 5, 5)  # f = 2.5, principal point (2, 2)
    points = depth_to_points(depth, intrinsics)
    assert points.shape == (5, 5, 3)
    np.testing.assert_allclose(points[..., 2], -2.0)  # in front of the camera is -z
    np.testing.assert_allclose(points[2, 2], [0.0, 0.0, -2.0])
    # top-right pixel: right of the axis (+x) and above it (+y, rows grow downwards)
    np.testing.assert_allclose(points[0, 4], [2 * 2.0 / 2.5, 2 * 2.0 / 2.5, -2.0])
    # the image's top edge (v = -0.5) sits at fovy / 2 above the axis
    top_edge = (intrinsics[3] + 0.5) / intrinsics[1]
    assert top_edge == pytest.approx(math.tan(math.radians(45)))


def test_camera_to_world_on_known_poses():
    # Camera 1 m above the origin looking straight down (MuJoCo's identity orientation looks along -z).
    p = camera_to_world(np.array([[0.0, 0.0, -1.0], [0.5, 0.0, -1.0]]), [0, 0, 1], np.eye(3).ravel())
    np.testing.assert_allclose(p, [[0, 0, 0], [0.5, 0, 0]])
    # Camera at (1, 2, 3) looking along +x with image-up +z: its right is then -y.
    right, up, back = [0, -1, 0], [0, 0, 1], [-1, 0, 0]
    xmat = np.array([right, up, back]).T.ravel()  # columns are the camera axes in world coordinates
    p = camera_to_world(np.array([[0.0, 0.0, -2.0], [1.0, 0.5, -2.0]]), [1, 2, 3], xmat)
    np.testing.assert_allclose(p, [[3, 2, 3], [3, 1, 3.5]])


def test_crop_mask_and_invalid_box():
    points = np.array([[0, 0, 0, 0.1, 0.2, 0.3], [1, 0, 0, 0, 0, 0], [0.5, 0.5, 0.5, 1, 1, 1], [-0.1, 0, 0, 0, 0, 0]])
    mask = crop_to_workspace(points, (0, 0, 0), (1, 1, 1))
    assert mask.tolist() == [True, False, True, False]  # low inclusive, high exclusive; rgb ignored
    with pytest.raises(ValueError, match="low < high"):
        crop_to_workspace(points, (0, 0, 1), (1, 1, 1))


# ========= farthest point sampling =========


def test_fps_is_deterministic_and_spreads_out():
    line = np.stack([np.linspace(0, 1, 101), np.zeros(101), np.zeros(101)], axis=1)
    assert farthest_point_sample(line, 3).tolist() == [0, 100, 50]
    assert farthest_point_sample(line, 3, start_index=100).tolist() == [100, 0, 50]
    rng = np.random.default_rng(0)
    cloud = rng.normal(size=(2000, 3))
    a, b = farthest_point_sample(cloud, 64), farthest_point_sample(cloud.copy(), 64)
    assert np.array_equal(a, b) and len(set(a.tolist())) == 64
    # FPS points are far more spread out than the first 64 points
    def min_pairwise(p):
        d = np.linalg.norm(p[:, None] - p[None], axis=-1)
        return d[~np.eye(len(p), dtype=bool)].min()

    assert min_pairwise(cloud[a]) > 3 * min_pairwise(cloud[:64])


def test_fps_picks_every_cluster_before_a_second_point_of_one():
    rng = np.random.default_rng(0)
    centres = np.array([[0, 0, 0], [10, 0, 0], [0, 10, 0], [0, 0, 10]], dtype=float)
    cloud = np.concatenate([c + 0.01 * rng.normal(size=(50, 3)) for c in centres])
    picked = farthest_point_sample(cloud, 4)
    assert sorted(picked // 50) == [0, 1, 2, 3]


def test_fps_pads_a_small_cloud_by_repeating_it():
    cloud = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    idx = farthest_point_sample(cloud, 7)
    assert len(idx) == 7 and set(idx.tolist()) == {0, 1, 2}
    assert idx.tolist() == idx[:3].tolist() * 2 + idx[:1].tolist()
    with pytest.raises(ValueError, match="empty point cloud"):
        farthest_point_sample(np.zeros((0, 3)), 4)


# ========= MuJoCo depth cameras =========

SCENE = """
<mujoco>
  <worldbody>
    <geom type="plane" size="2 2 0.1"/>
    <geom type="box" pos="0.2 0.1 0.1" size="0.1 0.1 0.1"/>
    <camera name="tilted" pos="0.6 -0.9 0.8" xyaxes="0.9 0.4 0 -0.25 0.55 0.8" fovy="50"/>
  </worldbody>
</mujoco>
"""


def test_mujoco_depth_back_projects_onto_the_surfaces_mj_ray_hits():
    import mujoco

    model = mujoco.MjModel.from_xml_string(SCENE)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    h, w = 24, 32
    with mujoco.Renderer(model, height=h, width=w) as renderer:
        renderer.enable_depth_rendering()
        renderer.update_scene(data, camera="tilted")
        depth = renderer.render()
    cam = model.camera("tilted").id
    intrinsics = camera_intrinsics(float(model.cam_fovy[cam]), h, w)
    world = camera_to_world(depth_to_points(depth, intrinsics), data.cam_xpos[cam], data.cam_xmat[cam])
    fx, fy, cx, cy = intrinsics
    rotation = data.cam_xmat[cam].reshape(3, 3)
    geom = np.zeros(1, dtype=np.int32)
    checked = 0
    for v in range(0, h, 3):
        for u in range(0, w, 3):
            direction = rotation @ np.array([(u - cx) / fx, -(v - cy) / fy, -1.0])
            t = mujoco.mj_ray(model, data, data.cam_xpos[cam], direction, None, 1, -1, geom)
            if t < 0:
                continue
            np.testing.assert_allclose(world[v, u], data.cam_xpos[cam] + t * direction, atol=2e-3)
            if geom[0] == 0:
                assert abs(world[v, u, 2]) < 1e-3  # the floor is z = 0
            checked += 1
    assert checked > 50


@pytest.fixture(scope="module")
def metaworld_env():
    from lerobot_onestep.sim.metaworld_env import MetaWorldEnv

    env = MetaWorldEnv("push-v3")
    env.reset(seed=0)
    yield env
    env.close()


def test_metaworld_point_cloud_is_fixed_size_in_the_box_and_sees_the_object(metaworld_env):
    from lerobot_onestep.sim.pointcloud_camera import (
        METAWORLD_WORKSPACE_HIGH,
        METAWORLD_WORKSPACE_LOW,
        MetaWorldPointCloud,
    )

    camera = MetaWorldPointCloud(metaworld_env, num_points=256, image_size=96)
    cloud = camera()
    assert cloud.shape == (256, 3) and cloud.dtype == np.float32
    assert crop_to_workspace(cloud, METAWORLD_WORKSPACE_LOW, METAWORLD_WORKSPACE_HIGH).all()
    assert np.array_equal(cloud, camera())  # same state, same cloud
    puck = metaworld_env.raw_observation[4:7]
    assert (np.linalg.norm(cloud - puck, axis=1) < 0.04).any()
    # the table top (z = 0) is cropped away: every point is above it
    assert cloud[:, 2].min() >= METAWORLD_WORKSPACE_LOW[2]
    camera.close()

    coloured = MetaWorldPointCloud(metaworld_env, num_points=64, image_size=84, use_color=True)()
    assert coloured.shape == (64, 6) and 0 <= coloured[:, 3:].min() and coloured[:, 3:].max() <= 1


def test_metaworld_point_cloud_rejects_an_unknown_camera(metaworld_env):
    from lerobot_onestep.sim.pointcloud_camera import MetaWorldPointCloud

    with pytest.raises(ValueError, match="Unknown Meta-World camera 'front'"):
        MetaWorldPointCloud(metaworld_env, cameras="front")


# ========= datasets and lerobot-train =========

NUM_POINTS = 32


def write_point_cloud_dataset(root, n_episodes: int = 2, length: int = 20, seed: int = 0):
    """A dataset with a state, an action and a (NUM_POINTS, 3) point cloud around a moving centre."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    features = {
        "observation.state": {"dtype": "float32", "shape": (STATE_DIM,), "names": [f"s{i}" for i in range(STATE_DIM)]},
        OBS_POINT_CLOUD: {"dtype": "float32", "shape": (NUM_POINTS, 3), "names": ["points", "xyz"]},
        "action": {"dtype": "float32", "shape": (ACTION_DIM,), "names": [f"a{i}" for i in range(ACTION_DIM)]},
    }
    ds = LeRobotDataset.create(repo_id="local/onestep_pc", fps=10, features=features, root=root, use_videos=False)
    rng = np.random.default_rng(seed)
    clouds = []
    for _ in range(n_episodes):
        for k in range(length):
            s = np.sin(0.3 * k + np.arange(STATE_DIM)).astype(np.float32)
            cloud = (s[:3] + 0.05 * rng.normal(size=(NUM_POINTS, 3))).astype(np.float32)
            clouds.append(cloud)
            ds.add_frame({"observation.state": s, OBS_POINT_CLOUD: cloud, "action": s[:ACTION_DIM], "task": "reach"})
        ds.save_episode()
    ds.finalize()
    return root, np.stack(clouds)


@pytest.fixture(scope="module")
def point_cloud_dataset(tmp_path_factory):
    return write_point_cloud_dataset(tmp_path_factory.mktemp("data") / "pc_ds")


def test_point_cloud_dataset_round_trips_and_reaches_the_policy_unnormalised(point_cloud_dataset):
    from lerobot.configs.types import FeatureType
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot.utils.feature_utils import dataset_to_policy_features

    from lerobot_onestep import OneStepFlowConfig
    from lerobot_onestep.modeling_onestep_flow import OneStepFlowPolicy

    root, clouds = point_cloud_dataset
    ds = LeRobotDataset("local/onestep_pc", root=root)
    assert torch.equal(ds[5][OBS_POINT_CLOUD], torch.from_numpy(clouds[5]))
    features = dataset_to_policy_features(ds.meta.features)
    assert features[OBS_POINT_CLOUD].type is FeatureType.STATE and features[OBS_POINT_CLOUD].shape == (NUM_POINTS, 3)
    cfg = OneStepFlowConfig(
        input_features={k: ft for k, ft in features.items() if ft.type is not FeatureType.ACTION},
        output_features={"action": features["action"]},
        point_cloud_num_points=NUM_POINTS,
        **TINY_MODEL,
    )
    policy = OneStepFlowPolicy(cfg).eval()
    pre, post = make_pre_post_processors(cfg, dataset_stats=ds.meta.stats)
    frame = {key: ds[5][key] for key in ("observation.state", OBS_POINT_CLOUD)} | {"task": "reach"}
    out = pre(frame)
    # LeRobot batches the state, not the cloud; the policy takes an unbatched cloud as batch 1
    assert torch.equal(out[OBS_POINT_CLOUD], torch.from_numpy(clouds[5]))
    assert not torch.equal(out["observation.state"][0], frame["observation.state"])  # state is min-max scaled
    assert post(policy.select_action(out)).shape == (1, ACTION_DIM)


@pytest.mark.slow
def test_lerobot_train_on_a_point_cloud_dataset(point_cloud_dataset, tmp_path):
    from lerobot.policies.factory import get_policy_class
    from lerobot.utils.import_utils import register_third_party_plugins

    register_third_party_plugins()
    root, _ = point_cloud_dataset
    out = tmp_path / "run"
    run_cli(
        [
            lerobot_cli("lerobot-train"),
            "--policy.type=onestep_flow",
            "--dataset.repo_id=local/onestep_pc",
            f"--dataset.root={root}",
            f"--output_dir={out}",
            "--steps=3",
            "--save_freq=3",
            "--log_freq=1",
            "--batch_size=4",
            "--num_workers=0",
            "--policy.device=cpu",
            "--policy.n_layers=1",
            "--policy.n_heads=2",
            "--policy.dim_model=32",
            f"--policy.point_cloud_num_points={NUM_POINTS}",
            "--policy.point_cloud_hidden_dims=[16,32]",
            "--wandb.enable=false",
        ],
        cwd=tmp_path,
    )
    ckpt = out / "checkpoints" / "last" / "pretrained_model"
    policy = get_policy_class("onestep_flow").from_pretrained(ckpt)
    assert policy.config.point_cloud_hidden_dims == (16, 32)
    assert OBS_POINT_CLOUD in policy.model.encoder.input_keys
    # The normaliser carries no statistics for the cloud (the input check step does name it, with its shape).
    import json

    steps = json.loads((ckpt / "policy_preprocessor.json").read_text())["steps"]
    normaliser = [step for step in steps if "normalizer" in step.get("registry_name", "")]
    assert normaliser and all(OBS_POINT_CLOUD not in json.dumps(step) for step in normaliser)
    stats_files = [p for p in ckpt.glob("policy_preprocessor*.safetensors")]
    from safetensors.torch import load_file

    assert all(not any(k.startswith(OBS_POINT_CLOUD) for k in load_file(f)) for f in stats_files)
