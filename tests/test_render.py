import defcorn_env  # noqa: F401

import mujoco
import numpy as np
import pytest
import trimesh
from scipy.ndimage import distance_transform_edt

from defcorn_env import robot
from defcorn_env.conventions import project, quat_to_matrix, unproject
from defcorn_env.errors import InvalidCameraError
from defcorn_env.render import CameraSpec, SceneRenderer, sample_cameras
from defcorn_env.scenes import build_scene, sample_scene

H, W = 96, 128


@pytest.fixture(scope="module", params=["table", "shelf"])
def rendered(request):
    scene, _ = sample_scene(21, request.param, num_objects=5, num_views=4)
    built = build_scene(scene)
    data = mujoco.MjData(built.model)
    data.qpos[built.arm_qpos] = robot.HOME_QPOS
    mujoco.mj_forward(built.model, data)
    renderer = SceneRenderer(built.model, H, W, built.geom_instance)
    views = renderer.render(data, list(built.camera_names) + [robot.HAND_CAMERA], depth=True, masks=True)
    renderer.close()
    return built, data, views


def test_shapes_and_types(rendered):
    _, _, views = rendered
    assert views.rgb.shape == (5, H, W, 3) and views.rgb.dtype == np.uint8
    assert views.depth.shape == (5, H, W) and views.masks.shape == (5, H, W)
    assert views.intrinsics.shape == (5, 4) and views.extrinsics.shape == (5, 4, 4)
    assert views.masks.max() <= 5


def test_true_centroids_project_into_their_masks(rendered):
    built, data, views = rendered
    positions, quats = built.object_poses(data)
    checked = 0
    for v in range(len(views.rgb) - 1):  # fixed cameras
        for k, (asset, pos, quat) in enumerate(zip(built.assets, positions, quats)):
            centroid = quat_to_matrix(quat) @ asset.centroid + pos
            (u, vv), depth = (x[0] for x in project(centroid[None], views.intrinsics[v], views.extrinsics[v]))
            mask = views.masks[v] == k + 1
            if mask.sum() < 15 or not (0 <= u < W and 0 <= vv < H) or depth <= 0:
                continue  # not visible in this view
            i, j = int(vv), int(u)
            if views.masks[v, i, j] not in (0, k + 1):
                continue  # another object hides the centroid's pixel
            distance = distance_transform_edt(~mask)[i, j]
            assert distance <= 2.0, f"view {v} object {k}: centroid pixel {distance:.1f} px from its mask"
            checked += 1
    assert checked >= 5


def test_depth_unprojects_onto_the_object_surface(rendered):
    built, data, views = rendered
    positions, quats = built.object_poses(data)
    v = 0
    for k, (asset, pos, quat) in enumerate(zip(built.assets, positions, quats)):
        ii, jj = np.nonzero(views.masks[v] == k + 1)
        if len(ii) < 20:
            continue
        pick = np.random.default_rng(k).choice(len(ii), 30)
        pixels = np.stack([jj[pick] + 0.5, ii[pick] + 0.5], axis=1)
        world = unproject(pixels, views.depth[v, ii[pick], jj[pick]], views.intrinsics[v], views.extrinsics[v])
        local = (world - pos) @ quat_to_matrix(quat)
        _, dist, _ = trimesh.proximity.closest_point(asset.mesh, local)
        assert np.median(dist) < 0.004, f"object {k}: depth points {np.median(dist) * 1e3:.1f} mm off the mesh"


def test_hand_camera_follows_the_hand(rendered):
    built, data, views = rendered
    hand = data.body(robot.HAND_BODY)
    np.testing.assert_allclose(views.extrinsics[-1][:3, 3], data.cam_xpos[built.model.camera(robot.HAND_CAMERA).id], atol=1e-5)
    approach = hand.xmat.reshape(3, 3)[:, 2]  # link7 z: the gripper's approach direction
    assert views.extrinsics[-1][:3, 2] @ approach > 0.99


def test_materials_render_differently():
    """The same mug as matte, shiny and transparent gives visibly different pixels."""
    from dataclasses import replace

    from defcorn_env.objects import ObjectSpec
    from defcorn_env.scenes import PlacedObject

    scene, _ = sample_scene(2, "table", num_objects=1, num_views=2)
    crops = {}
    for material in ("matte", "shiny", "transparent"):
        placed = scene.objects[0]
        spec = ObjectSpec("can", 0, "train", 1.0, "red", material)
        one = replace(scene, objects=(PlacedObject(spec, placed.pos, placed.quat),))
        built = build_scene(one)
        data = mujoco.MjData(built.model)
        mujoco.mj_forward(built.model, data)
        renderer = SceneRenderer(built.model, H, W, built.geom_instance)
        views = renderer.render(data, list(built.camera_names), masks=True)
        renderer.close()
        crops[material] = views.rgb[views.masks == 1].astype(float)
    means = {m: c.mean(0) for m, c in crops.items()}
    assert np.abs(means["matte"] - means["transparent"]).max() > 15
    assert np.abs(means["matte"] - means["shiny"]).max() > 5 or crops["shiny"].std() > crops["matte"].std() + 3


def test_camera_sampler_bounds_and_errors():
    rng = np.random.default_rng(0)
    centre = np.array([0.55, 0.0, 0.8])
    for n in (2, 5):
        cams = sample_cameras(rng, n, centre)
        assert len(cams) == n and len({c.name for c in cams}) == n
        for cam in cams:
            offset = np.array(cam.eye) - np.array(cam.target)
            assert 0.6 < np.linalg.norm(offset) < 1.1 and offset[2] > 0 and offset[0] < 0
    with pytest.raises(InvalidCameraError):
        sample_cameras(rng, 6, centre)
    with pytest.raises(InvalidCameraError):
        CameraSpec("bad", (np.nan, 0, 0), (0, 0, 0))
