"""Perception from the views: the hull finds a rendered scene's objects, refinement raises the mask IoU,
bad input is a typed error naming the problem."""
import dataclasses

import jax
import numpy as np
import pytest

from defcorn_agent.oricorn.weights import load_weights
from defcorn_agent.perception import (NothingSeenError, Perception, PerceptionConfig, PerceptionInputError,
                                      perturbed_sets)
from defcorn_agent.segmentation import boundary_target
from defcorn_env.datagen.scenes import SceneDataConfig, generate_scene_record
from defcorn_env.scenes.spec import SceneSpec
from defcorn_env.tasks.motion import box_array

SEED = 7003  # a TEST-split table scene of 7 objects, 3 views


@pytest.fixture(scope="module")
def oricorn():
    params, config, _ = load_weights()
    return params, config


@pytest.fixture(scope="module")
def scene():
    record = generate_scene_record(SceneDataConfig(split="test", kinds=("table",), objects=(7, 7), views=(3, 3)), SEED)
    views = np.flatnonzero(record["view_mask"])
    masks = record["masks"][views]
    return {"images": record["rgb"][views], "intrinsics": record["intrinsics"][views],
            "extrinsics": record["extrinsics"][views], "boxes": box_array(SceneSpec.from_json(str(record["scene_json"]))),
            "foreground": (masks > 0).astype(np.float32), "boundary": np.asarray(boundary_target(masks), np.float32),
            "centroids": record["centroid"][record["object_mask"]]}


def _views(scene):
    return scene["images"], scene["intrinsics"], scene["extrinsics"], scene["boxes"]


def _errors(hyp, centroids):
    """Each true object's distance to the nearest kept slot of hypothesis 0, and the kept count."""
    centres = np.asarray(hyp.states.c[0])[hyp.mask[0]]
    return np.linalg.norm(centroids[:, None] - centres[None], axis=-1).min(axis=1), len(centres)


def test_the_hull_of_the_true_masks_finds_every_object(oricorn, scene):
    perception = Perception(*oricorn, PerceptionConfig(num_samples=1, hypotheses=1, refine_steps=0), segmenter=False)
    hyp = perception(*_views(scene), foreground=scene["foreground"], boundary=scene["boundary"])
    errors, kept = _errors(hyp, scene["centroids"])
    assert hyp.source == "hull" and hyp.states.c.shape[:2] == (1, 16) and hyp.foreground.shape == (3, 64, 112)
    assert np.sum(errors < 0.03) >= len(errors) - 1, errors
    assert kept <= len(errors) + 1


def test_the_hull_of_the_shipped_segmentation_finds_the_objects(oricorn, scene):
    perception = Perception(*oricorn, PerceptionConfig(num_samples=1, hypotheses=1, refine_steps=0))
    hyp = perception(*_views(scene))
    errors, kept = _errors(hyp, scene["centroids"])
    assert np.sum(errors < 0.03) >= len(errors) - 2, errors
    assert kept <= len(errors) + 2
    assert list(hyp.stage_seconds) == ["inputs", "segmentation", "hull", "objects", "shape fit", "seeds", "ranking"]
    assert abs(sum(hyp.stage_seconds.values()) - hyp.seconds) < 0.01 * hyp.seconds + 1e-3


def test_refinement_from_perturbed_seeds_raises_the_mask_iou(oricorn, scene):
    config = PerceptionConfig(num_samples=2, hypotheses=1, refine_steps=0, seed_shift=0.02, seed_turn=0.0)
    fixed = dict(foreground=scene["foreground"], boundary=scene["boundary"])
    base = Perception(*oricorn, config, segmenter=False)
    seeds = base(*_views(scene), **fixed)
    moved = perturbed_sets(jax.random.PRNGKey(3), jax.tree.map(lambda x: x[0], seeds.states), 2, 0.02, 0.0)
    assert float(np.abs(np.asarray(moved.c[1] - seeds.states.c[0])).max()) > 0.01   # set 1 was moved
    from defcorn_agent.estimator.refine import refine

    out = refine(base._ray_fn, jax.tree.map(lambda x: x[1:, :8], moved), seeds.mask[:, :8], scene["foreground"],
                 scene["intrinsics"], scene["extrinsics"], steps=15, stride=4, top_h=1)
    history = np.asarray(out.history[0])
    assert float(out.iou[0]) > history[0] + 0.02, (history[0], float(out.iou[0]))
    refined = Perception(*oricorn, dataclasses.replace(config, refine_steps=5, refine_stride=4), segmenter=False)
    hyp = refined(*_views(scene), **fixed)
    assert hyp.count == 1 and 0 < hyp.scores[0] <= 1


def test_bad_views_are_typed_errors(oricorn, scene):
    perception = Perception(*oricorn, PerceptionConfig(num_samples=1, hypotheses=1, refine_steps=0), segmenter=False)
    images, intrinsics, extrinsics, boxes = _views(scene)
    fixed = dict(foreground=scene["foreground"])
    with pytest.raises(PerceptionInputError, match="3 images need intrinsics"):
        perception(images, intrinsics[:2], extrinsics, boxes, **fixed)
    bad = intrinsics.copy()
    bad[0, 0] = np.nan
    with pytest.raises(PerceptionInputError, match="NaN"):
        perception(images, bad, extrinsics, boxes, **fixed)
    singular = extrinsics.copy()
    singular[1, :3, :3] = 0
    with pytest.raises(PerceptionInputError, match="rotation"):
        perception(images, intrinsics, singular, boxes, **fixed)
    with pytest.raises(PerceptionInputError, match="uint8"):
        perception(images.astype(np.float32), intrinsics, extrinsics, boxes, **fixed)
    with pytest.raises(PerceptionInputError, match="foreground masks are"):
        perception(images, intrinsics, extrinsics, boxes, foreground=scene["foreground"][:, :32])
    with pytest.raises(PerceptionInputError, match="furniture boxes"):
        perception(images, intrinsics, extrinsics, None, **fixed)
    with pytest.raises(NothingSeenError, match="no foreground"):
        perception(images, intrinsics, extrinsics, boxes, foreground=np.zeros_like(scene["foreground"]))
    with pytest.raises(ValueError, match="method"):
        PerceptionConfig(method="magic")


def test_the_robot_seen_in_the_views_is_not_an_object(oricorn):
    # PickPlace-v0 seed 211: the shipped segmentation marks the Panda's base as foreground, and the hull then
    # holds a 17 cm "object" at the robot (its arm's approaches collided with it); the robot's capsules,
    # from the observation's joints and base, carve nothing
    import gymnasium as gym

    from defcorn_agent.planning.latent_robot import robot_capsules
    from defcorn_env import conventions as C

    env = gym.make("defcorn/PickPlace-v0", num_views=3, height=64, width=112, scene_kind="table")
    obs, _ = env.reset(seed=211)
    env.close()
    perception = Perception(*oricorn, PerceptionConfig())
    views = obs[C.OBS_IMAGES], obs[C.OBS_INTRINSICS], obs[C.OBS_EXTRINSICS], obs[C.OBS_BOXES]
    base = obs[C.OBS_ROBOT_BASE]

    def at_robot(hyp):  # (kept slots,) whether each is within 15 cm of the robot's base, horizontally
        return np.linalg.norm(np.asarray(hyp.states.c[0])[hyp.mask[0], :2] - base[:2], axis=1) < 0.15

    assert at_robot(perception(*views)).any()   # the premise: without the exclusion, the robot is taken for one
    capsules = robot_capsules(base, obs[C.OBS_QPOS])
    hyp = perception(*views, exclude=capsules)
    assert not at_robot(hyp).any() and hyp.mask[0].sum() >= 2
