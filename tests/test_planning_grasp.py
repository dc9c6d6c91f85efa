"""Grasps: antipodal scoring ranks good grasps above bad ones (analytic occupancy and rays; f_occ / f_ray with
trained weights), the open gripper's f_occ check tells a can between the fingers from one in a finger, and an
oracle grasp planned with the shipped weights holds a can through a 10 cm lift under physics."""
import defcorn_env  # noqa: F401  (first: selects the offscreen GL backend)

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from defcorn_agent.oricorn.weights import load_weights
from defcorn_agent.oricorn.model import RayPrediction
from defcorn_agent.oricorn.state import ObjectState
from defcorn_agent.planning.collision import make_obstacles, points_in_solids
from defcorn_agent.planning.grasp import (
    GraspConfig, antipodal_scores, clear_first, finger_segment, gripper_logits, gripper_points, palm_points, plan_grasp,
    probe_points, ray_antipodal_scores, sample_hand_poses, score_grasps, segment_points, shape_logits,
)
from defcorn_agent.planning.scene import oracle_states, true_objects
from defcorn_env.objects import ObjectSpec, library_shape_ids

RADIUS, HEIGHT = 0.032, 0.12


def hand_pose(closing, approach, midpoint):
    """Hand rotation and translation whose fingers close along ``closing`` around ``midpoint``."""
    left, right = finger_segment()
    u, ez = (right - left) / np.linalg.norm(right - left), np.array([0.0, 0.0, 1.0])
    closing, approach = np.asarray(closing, float) / np.linalg.norm(closing), np.asarray(approach, float)
    rot = np.stack([closing, np.cross(approach, closing), approach], 1) @ np.stack([u, np.cross(ez, u), ez], 1).T
    return rot, np.asarray(midpoint) - rot @ (0.5 * (left + right))


# Upright cylinder on z = 0: closing through the axis (good), a chord near the rim, a tilted line.
POSES = [hand_pose([1, 0, 0], [0, 1, 0], [0, 0, HEIGHT / 2]),
         hand_pose([1, 0, 0], [0, 0, -1], [0, 0.75 * RADIUS, HEIGHT / 2]),
         hand_pose([1, 0, 1], [0, 1, 0], [0, 0, HEIGHT / 2]),
         hand_pose([1, 0, 0], [0, 1, 0], [0, 0.3, HEIGHT / 2])]      # misses the object


def cylinder(x):
    radial = RADIUS - jnp.linalg.norm(x[:, :2], axis=-1)
    return jnp.minimum(radial, jnp.minimum(x[:, 2], HEIGHT - x[:, 2])) / 0.005


def _points():
    rot, trans = (jnp.asarray(np.stack(v), jnp.float32) for v in zip(*POSES))
    return segment_points(rot, trans, 80)


def test_segment_runs_between_the_open_fingertips():
    left, right = finger_segment()
    assert 0.075 < np.linalg.norm(right - left) < 0.09  # two fingers open 4 cm, pads' inner surfaces
    pts = np.asarray(_points())
    np.testing.assert_allclose(pts[0].mean(0), [0, 0, HEIGHT / 2], atol=1e-6)


def test_antipodal_score_ranks_the_axis_grasp_first():
    scores, contacts, normals = antipodal_scores(cylinder, _points(), jnp.array([0, 0, HEIGHT / 2]), 0.5, 0.5)
    scores = np.asarray(scores)
    assert scores[0] > 0.95 and scores[1] == 0 and scores[2] == 0 and scores[3] == 0
    np.testing.assert_allclose(np.asarray(contacts[0]), [[-RADIUS, 0, HEIGHT / 2], [RADIUS, 0, HEIGHT / 2]], atol=2e-3)
    np.testing.assert_allclose(np.asarray(normals[0]), [[-1, 0, 0], [1, 0, 0]], atol=1e-3)


def test_sampled_poses_put_the_fingertip_midpoint_in_the_ball():
    import jax

    rot, trans = sample_hand_poses(jax.random.PRNGKey(0), jnp.array([0.5, 0.0, 0.8]), 0.05, 256)
    gram = np.asarray(jnp.einsum("nij,nkj->nik", rot, rot))
    np.testing.assert_allclose(gram, np.broadcast_to(np.eye(3), (256, 3, 3)), atol=1e-5)
    mid = np.asarray(segment_points(rot, trans, 3)[:, 1])
    assert np.linalg.norm(mid - [0.5, 0.0, 0.8], axis=1).max() <= 0.05 + 1e-6


def test_f_occ_scores_rank_the_axis_grasp_of_a_can_first():
    params, config, _ = load_weights()
    spec = ObjectSpec("can", int(library_shape_ids("can", "test")[0]), "test", 1.0, "red", "matte").to_dict()
    objects = true_objects([spec], np.array([[0, 0, 0, 1, 0, 0, 0]], np.float32))
    states = oracle_states(params, config, objects)
    top = float(objects.meshes[0].bounds[1, 2])
    poses = [hand_pose([1, 0, 0], [0, 1, 0], [0, 0, top / 2]),
             hand_pose([1, 0, 0], [0, 0, -1], [0, 0.75 * RADIUS, top / 2])]
    rot, trans = (jnp.asarray(np.stack(v), jnp.float32) for v in zip(*poses))
    scores, _, _ = score_grasps(params, config, states, rot, trans, GraspConfig())
    print("f_occ antipodal scores (axis, chord):", np.asarray(scores))
    assert scores[0] > scores[1]


def cylinder_rays(origins, directions):
    """f_ray of the upright cylinder (radius RADIUS, z in [0, HEIGHT]) for horizontal rays."""
    o, d = origins[:, :2], directions[:, :2]
    a = jnp.sum(d * d, -1)
    b = 2 * jnp.sum(o * d, -1)
    disc = b * b - 4 * a * (jnp.sum(o * o, -1) - RADIUS ** 2)
    t = (-b - jnp.sqrt(jnp.maximum(disc, 0.0))) / (2 * a)
    z = origins[:, 2] + t * directions[:, 2]
    hit = (disc > 0) & (z > 0) & (z < HEIGHT)
    point = origins + t[:, None] * directions
    normal = jnp.concatenate([point[:, :2] / RADIUS, jnp.zeros_like(point[:, 2:])], -1)
    return RayPrediction(hit=jnp.where(hit, 10.0, -10.0), depth=t, normal=normal)


def test_ray_contacts_rank_the_axis_grasp_first_and_need_clear_pads():
    rot, trans = (jnp.asarray(np.stack(v), jnp.float32) for v in zip(*POSES))
    ends = segment_points(rot, trans, 2)
    scores, contacts, normals = ray_antipodal_scores(cylinder_rays, ends[:, 0], ends[:, 1], rot[:, :, 2],
                                                     palm_points(rot, trans, 5), jnp.array([0, 0, HEIGHT / 2]),
                                                     0.5, 0.5, 0.6, 0.003)
    scores = np.asarray(scores)
    assert scores[0] > 0.95 and scores[2] == 0 and scores[3] == 0   # the miss has no hit; the tilted line no pair
    np.testing.assert_allclose(np.asarray(contacts[0]), [[-RADIUS, 0, HEIGHT / 2], [RADIUS, 0, HEIGHT / 2]], atol=1e-4)
    # A pad inside the object (the segment shifted by most of a radius) is rejected.
    inside = ends + jnp.array([0.8 * RADIUS + 0.0415 - RADIUS, 0.0, 0.0])
    shifted, _, _ = ray_antipodal_scores(cylinder_rays, inside[:1, 0], inside[:1, 1], rot[:1, :, 2],
                                         palm_points(rot[:1], trans[:1], 5), jnp.array([0, 0, HEIGHT / 2]),
                                         0.5, 0.5, 0.6, 0.003)
    assert float(shifted[0]) == 0.0


def test_clear_grasps_go_first_and_colliding_ones_only_as_a_fallback():
    candidates = np.array([5, 3, 9, 1, 7])
    logits = np.array([-0.5, -2.0, 0.3, -1.5, -1.0], np.float32)
    np.testing.assert_array_equal(clear_first(candidates, logits, 0.0, -1.0), [3, 1, 7, 5])
    np.testing.assert_array_equal(clear_first(candidates, logits, 0.0, 0.0), [5, 3, 1, 7])  # no clearance: score order
    np.testing.assert_array_equal(clear_first(candidates, logits, 0.0, 0.0, fallback=0.5), [5, 3, 1, 7])  # some free
    np.testing.assert_array_equal(clear_first(candidates, logits, -3.0, -3.0, fallback=-0.8), [3, 1, 7])  # none free
    assert len(clear_first(candidates, logits, -3.0, -3.0)) == 0


def test_gripper_points_cover_fingers_and_hand():
    points, centre, radius = gripper_points(256)
    left, _ = finger_segment()
    assert points.shape == (256, 3) and np.sum(points[:, 2] > left[2] - 0.06) == 128
    assert np.linalg.norm(points - centre, axis=1).max() <= radius + 1e-6 and 0.05 < radius < 0.2


def test_points_in_solids_is_exact_with_a_margin():
    obstacles = make_obstacles(ObjectState(z=jnp.zeros((1, 8, 4)), c=jnp.zeros((1, 3)), p=jnp.zeros((1, 2, 3))),
                               [0.01], box_centers=[[0, 0, 0.5]], box_halves=[[0.1, 0.1, 0.02]], floor_height=None)
    probe = lambda *pts: bool(points_in_solids(jnp.asarray(pts, jnp.float32)[None], obstacles, 0.005)[0])  # noqa: E731
    assert probe([0, 0, 0.5]) and probe([0.09, -0.09, 0.523]) and not probe([0, 0, 0.53]) and not probe([0.2, 0, 0.5])


@pytest.fixture(scope="module")
def can_on_table():
    params, config, _ = load_weights()
    spec = ObjectSpec("can", int(library_shape_ids("can", "test")[0]), "test", 1.0, "red", "matte").to_dict()
    objects = true_objects([spec], np.array([[0.5, 0, 0.7, 1, 0, 0, 0]], np.float32))
    obstacles = make_obstacles(oracle_states(params, config, objects), objects.radius, box_centers=[[0.5, 0, 0.68]],
                               box_halves=[[0.3, 0.3, 0.02]])
    return params, config, objects, obstacles


def test_open_gripper_occupancy_check_tells_between_from_inside(can_on_table):
    params, config, objects, obstacles = can_on_table
    top = float(objects.meshes[0].bounds[1, 2])
    mid = [0.5, 0.0, 0.7 + 0.6 * (top - 0.7)]
    poses = [hand_pose([1, 0, 0], [0, 0, -1], mid),                                   # fingers either side
             hand_pose([1, 0, 0], [0, 0, -1], [0.5 + 0.0415, 0.0, mid[2]]),           # a finger in the can
             hand_pose([1, 0, 0], [0, 0, -1], [0.8, 0.0, 0.69])]                      # fingertips in the table
    rot, trans = (np.stack(v).astype(np.float32) for v in zip(*poses))
    logits = gripper_logits(params, config, None, obstacles, rot, trans, GraspConfig(check_chunk=4))
    print("gripper f_occ logits (between, inside, table):", logits)
    assert logits[0] <= 0 < logits[1] and np.isinf(logits[2])


def test_oracle_grasp_holds_a_can_through_the_lift():
    import gymnasium as gym

    from defcorn_agent.agent import AgentConfig

    from defcorn_agent.planning.ik import PandaIK
    from defcorn_agent.planning.latent_robot import build_latent_robot
    from defcorn_agent.planning.scene import scene_obstacles

    params, config, _ = load_weights()
    env = gym.make("defcorn/PickPlace-v0", num_views=2, height=32, width=32, scene_kind="table").unwrapped
    obs, info = env.reset(seed=6, options={"template": "fetch"})  # "Fetch the can."
    k = info["command"]["target_index"]
    objects = true_objects(info["object_specs"], info["object_poses"])
    obstacles = scene_obstacles(oracle_states(params, config, objects), objects.radius, None, obs["boxes"])
    latent = build_latent_robot(params, config, obs["robot_base"])
    # the agent's grasp settings (4,096 samples, the best 128 checked): with 1,024 samples and 32 checked, the
    # continued decoders' best-scoring grasp of this can closes beside it
    grasp = plan_grasp(params, config, latent, obstacles, [k], float(objects.radius[k]), PandaIK(obs["robot_base"]),
                       obs["qpos"][:7], AgentConfig().grasp)
    stages = grasp.configurations
    env.step({"path": np.concatenate([stages["pregrasp"][None], stages["approach"]]), "gripper": 0})  # open, at rest
    _, _, _, _, info = env.step({"path": stages["grasp"][None], "gripper": 1})
    assert info["held"], "the fingers closed on the can"
    _, reward, _, _, info = env.step({"path": stages["lift"][None], "gripper": 1})
    assert info["held"] and reward == 1.0  # fetch: lifted 10 cm and held
    env.close()


def test_ray_contacts_also_need_pads_clear_of_the_probe_occupancy():
    """f_ray under-estimates hollow shapes: a wall that only the probe occupancy sees at a pad rejects the grasp."""
    rot, trans = (jnp.asarray(np.stack(v), jnp.float32) for v in zip(*POSES[:1]))
    ends = segment_points(rot, trans, 2)
    args = (cylinder_rays, ends[:, 0], ends[:, 1], rot[:, :, 2], palm_points(rot, trans, 5),
            jnp.array([0, 0, HEIGHT / 2]), 0.5, 0.5, 0.6, 0.003)
    probes = probe_points(rot, trans, 0.003)
    assert probes.shape[1] == probe_points(rot, trans).shape[1] + 6  # one margin probe per pad and height
    left_pad = ends[0, 0]
    wall = lambda x: 10.0 * (0.006 - jnp.linalg.norm(x - left_pad, axis=-1))  # noqa: E731  (a wall at the left pad)
    free = lambda x: -jnp.ones(x.shape[0])  # noqa: E731
    assert float(ray_antipodal_scores(*args, free, probes)[0][0]) > 0.95
    assert float(ray_antipodal_scores(*args, wall, probes)[0][0]) == 0.0
    # The f_occ contacts take their clearance from probe_fn when given one.
    pts = segment_points(rot, trans, 80)
    assert float(antipodal_scores(cylinder, pts, jnp.array([0, 0, HEIGHT / 2]), 0.5, 0.5, probes)[0][0]) > 0.95
    assert float(antipodal_scores(cylinder, pts, jnp.array([0, 0, HEIGHT / 2]), 0.5, 0.5, probes, wall)[0][0]) == 0.0


def test_shape_logits_count_the_representative_points_as_occupied(can_on_table):
    params, config, _, obstacles = can_on_table
    can = jax.tree.map(lambda x: x[0, 0], obstacles.objects)
    away = jnp.array([[0.9, 0.4, 0.75]], jnp.float32)
    moved = ObjectState(z=can.z, c=can.c, p=jnp.broadcast_to(away, can.p.shape))
    near, far = away + jnp.array([0.0, 0.0, 0.006]), away + jnp.array([0.0, 0.0, 0.03])
    queries = jnp.concatenate([near, far])
    occ = np.asarray(shape_logits(params, moved, queries, config, 0.0))
    aug = np.asarray(shape_logits(params, moved, queries, config, 0.01))
    assert np.all(occ < 0) and aug[0] > 0 and aug[1] < 0   # inside only within rep_radius of p
