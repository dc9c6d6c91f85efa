import defcorn_env  # noqa: F401

import mujoco
import numpy as np
import pytest

from defcorn_env.errors import InvalidSceneError
from defcorn_env.scenes import SceneSpec, build_scene, sample_scene
from defcorn_env.scenes.settle import max_penetration, touching


@pytest.fixture(scope="module", params=["table", "shelf"])
def sampled(request):
    return sample_scene(7, request.param, num_objects=5)


def test_scene_json_round_trip(sampled):
    scene, _ = sampled
    again = SceneSpec.from_json(scene.to_json())
    assert again == scene
    assert again.to_json() == scene.to_json()


def test_same_seed_same_scene():
    a, _ = sample_scene(3, "table", num_objects=3)
    b, _ = sample_scene(3, "table", num_objects=3)
    c, _ = sample_scene(4, "table", num_objects=3)
    assert a.to_json() == b.to_json()
    assert a.to_json() != c.to_json()


def test_settled_scene_rests_without_overlap_or_floating(sampled):
    scene, report = sampled
    assert report.ok and scene.settled and len(scene.objects) == 5
    built = build_scene(scene)  # with the robot this time
    data = mujoco.MjData(built.model)
    mujoco.mj_forward(built.model, data)
    assert max_penetration(built.model, data, built.object_bodies) < 0.004
    assert touching(built.model, data, built.object_bodies).all()
    for _ in range(250):  # half a second more: nothing moves
        mujoco.mj_step(built.model, data)
    positions, _ = built.object_poses(data)
    np.testing.assert_allclose(positions, np.array([o.pos for o in scene.objects]), atol=0.01)
    for placed in scene.objects:
        surface = scene.surfaces[placed.surface]
        assert surface.min_xy[0] - 0.02 <= placed.pos[0] <= surface.max_xy[0] + 0.02
        assert abs(placed.pos[2] - surface.height) < 0.02


def test_shelf_has_two_or_three_boards_and_robot_loads():
    kinds = set()
    for seed in range(6):
        scene, _ = sample_scene(seed, "shelf", num_objects=1)
        boards = [b for b in scene.boxes if b.name.startswith("shelf_board")]
        assert 2 <= len(boards) == len(scene.surfaces) <= 3
        kinds.add(len(boards))
    built = build_scene(scene)
    assert built.has_robot and len(built.arm_qpos) == 7 and len(built.finger_actuators) == 2
    assert kinds == {2, 3}


def test_geom_instances_map_objects(sampled):
    scene, _ = sampled
    built = build_scene(scene)
    ids = built.geom_instance
    assert set(np.unique(ids)) == set(range(len(scene.objects) + 1))
    for k, body in enumerate(built.object_bodies):
        assert np.all(ids[built.model.geom_bodyid == body] == k + 1)


@pytest.mark.parametrize("kwargs", [dict(kind="kitchen"), dict(num_objects=0), dict(num_objects=8)])
def test_bad_scene_requests_raise(kwargs):
    with pytest.raises(InvalidSceneError):
        sample_scene(0, **kwargs)


def test_malformed_scene_json_raises():
    with pytest.raises(InvalidSceneError):
        SceneSpec.from_json("{not json")
    with pytest.raises(InvalidSceneError):
        SceneSpec.from_dict({"kind": "table"})
