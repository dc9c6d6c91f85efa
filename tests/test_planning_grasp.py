"""Antipodal grasp scoring ranks good grasps above bad ones (analytic occupancy; f_occ with trained weights)."""
import defcorn_env  # noqa: F401  (first: selects the offscreen GL backend)

import jax.numpy as jnp
import numpy as np
import pytest

from defcorn_agent.oricorn.weights import SHIPPED_WEIGHTS, load_weights
from defcorn_agent.planning.grasp import (
    GraspConfig, antipodal_scores, finger_segment, sample_hand_poses, score_grasps, segment_points,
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


@pytest.mark.skipif(not SHIPPED_WEIGHTS.exists(), reason="trained oriCORN weights (assets/oricorn) not shipped yet")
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
