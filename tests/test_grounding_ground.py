"""Grounding: nearest-hit pixel ownership (f_ray and sampled f_occ) on analytic spheres, feature pooling and
argmax with synthetic per-object features, the jitted entry point, and trained oriCORN on a rendered scene."""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from defcorn_agent.estimator.render import render_masks
from defcorn_agent.grounding.evaluate import ownership_counts, record_states, valid_views
from defcorn_agent.grounding.commands import CommandError
from defcorn_agent.grounding.ground import (
    GroundingConfig, GroundingError, assign_target_and_goal, ground, ground_command, object_embeddings,
    phrase_scores, pixel_ownership, render_occupancy,
)
from defcorn_agent.oricorn import ObjectState, init_params, small_config
from defcorn_agent.oricorn.equivariant import safe_norm
from defcorn_agent.oricorn.model import RayPrediction
from defcorn_agent.oricorn.weights import load_weights
from defcorn_env import conventions
from defcorn_env.datagen.scenes import default_scene_config, generate_scene_record

HEIGHT, WIDTH = 40, 56
TARGET = np.array([0.5, 0.0, 0.1])
TEMPERATURE = 2e-3
CENTRES = TARGET + np.array([[0.0, -0.06, 0.0], [0.0, 0.05, 0.01], [0.07, 0.0, 0.03], [-0.05, 0.0, -0.02], [0, 0, 0]])
RADII = np.array([0.04, 0.05, 0.03, 0.045, 0.0])
MASK = np.array([True, True, True, True, False])   # slot 4 is padding


def cameras(num_views: int = 3):
    intrinsics, extrinsics = [], []
    for i in range(num_views):
        azimuth = 2.0 * np.pi * i / num_views + 0.3
        eye = TARGET + np.array([0.45 * np.cos(azimuth), 0.45 * np.sin(azimuth), 0.2])
        pose = np.eye(4)
        pose[:3, :3] = conventions.look_at_rotation(eye, TARGET)
        pose[:3, 3] = eye
        intrinsics.append(conventions.intrinsics_from_fovy(45.0, HEIGHT, WIDTH))
        extrinsics.append(pose)
    return np.array(intrinsics, np.float32), np.array(extrinsics, np.float32)


def sphere_states(centres, radii) -> ObjectState:
    """Spheres (N,): c the centre, every p a point at the radius from c."""
    c = jnp.asarray(centres, jnp.float32)
    p = c[:, None] + jnp.asarray(radii, jnp.float32)[:, None, None] * jnp.array([[1.0, 0.0, 0.0]] * 4)
    return ObjectState(z=jnp.zeros((c.shape[0], 8, 2)), c=c, p=p)


def sphere_ray(state: ObjectState, origins, directions) -> RayPrediction:
    radius = safe_norm(state.p[0] - state.c)
    t_star = jnp.sum((state.c - origins) * directions, axis=-1)
    dist = safe_norm(origins + t_star[:, None] * directions - state.c)
    depth = t_star - jnp.sqrt(jnp.maximum(radius ** 2 - dist ** 2, 0.0))
    return RayPrediction(hit=(radius - dist) / TEMPERATURE, depth=depth, normal=jnp.zeros_like(origins))


def sphere_occ(state: ObjectState, queries):
    return (safe_norm(state.p[0] - state.c) - safe_norm(queries - state.c)) / TEMPERATURE


def true_owner(intrinsics, extrinsics, centres=CENTRES, radii=RADII, mask=MASK) -> np.ndarray:
    """(V, H, W) analytic nearest sphere hit by each pixel's ray (0 none, k slot k - 1)."""
    out = []
    for k, e in zip(intrinsics, extrinsics):
        origin, rays = conventions.pixel_rays(k, e, HEIGHT, WIDTH)
        t = np.einsum("hwi,ni->hwn", rays, centres - origin)
        miss2 = np.sum((origin + t[..., None] * rays[..., None, :] - centres) ** 2, axis=-1)
        depth = np.where((miss2 < radii ** 2) & mask, t - np.sqrt(np.maximum(radii ** 2 - miss2, 0.0)), np.inf)
        out.append(np.where(np.isfinite(depth).any(-1), np.argmin(depth, -1) + 1, 0))
    return np.stack(out)


@pytest.fixture(scope="module")
def scene():
    intrinsics, extrinsics = cameras()
    states = sphere_states(CENTRES, RADII)
    render = jax.jit(render_masks, static_argnums=(0, 5, 6, 7))(sphere_ray, states, MASK, intrinsics, extrinsics,
                                                                 HEIGHT, WIDTH, 1)
    owner = np.asarray(pixel_ownership(render, np.ones(3, bool)))
    return intrinsics, extrinsics, states, owner, true_owner(intrinsics, extrinsics)


def test_ray_ownership_is_the_nearest_hit(scene):
    *_, owner, truth = scene
    assert owner.shape == (3, HEIGHT, WIDTH) and owner.dtype == np.int32
    assert np.mean(owner == truth) > 0.995
    assert set(np.unique(truth)) == {0, 1, 2, 3, 4}
    intrinsics, extrinsics, *_ = scene
    alone = [(true_owner(intrinsics, extrinsics, mask=np.arange(5) == k) > 0).sum() for k in range(4)]
    assert any((truth == k + 1).sum() < 0.9 * alone[k] for k in range(4))   # occlusion: nearest-hit matters


def test_padded_views_and_slots_own_nothing(scene):
    intrinsics, extrinsics, states, owner, _ = scene
    render = render_masks(sphere_ray, states, MASK, intrinsics, extrinsics, HEIGHT, WIDTH)
    masked = np.asarray(pixel_ownership(render, np.array([True, False, True])))
    np.testing.assert_array_equal(masked[1], 0)
    np.testing.assert_array_equal(masked[[0, 2]], owner[[0, 2]])
    assert not np.any(owner == 5)


def test_occupancy_path_agrees_with_ray_path(scene):
    intrinsics, extrinsics, states, owner, truth = scene
    run = jax.jit(render_occupancy, static_argnums=(0, 5, 6, 7, 8, 9, 10))
    render = run(sphere_occ, states, MASK, intrinsics, extrinsics, HEIGHT, WIDTH, 1, 48, 0.02, 4096)  # chunks
    occ_owner = np.asarray(pixel_ownership(render, np.ones(3, bool)))
    foreground = (owner > 0) | (occ_owner > 0)
    agreement = np.mean(occ_owner[foreground] == owner[foreground])
    assert agreement > 0.95, agreement
    assert np.mean(occ_owner == truth) > 0.98
    # First occupied sample: at most one sample spacing (2 r_max / (K - 1)) behind the true entry depth.
    ray_depth = np.asarray(render_masks(sphere_ray, states, MASK, intrinsics, extrinsics, HEIGHT, WIDTH).depth)
    both = (owner == occ_owner) & (owner > 0)
    k = owner[both] - 1
    v, i, j = np.nonzero(both)
    gap = np.asarray(render.depth)[k, v, i, j] - ray_depth[k, v, i, j]
    spacing = 2 * (RADII.max() + 0.02) / 47
    assert np.all(gap > -1e-4) and np.all(gap < spacing + 1e-4)


def synthetic_features(truth: np.ndarray, dim: int = 16, noise: float = 0.5, seed: int = 0):
    """Per-pixel unit features: object k's own direction f_k (plus noise) on its true pixels, f_0 elsewhere."""
    rng = np.random.default_rng(seed)
    basis = np.linalg.qr(rng.normal(size=(dim, dim)))[0][:truth.max() + 1]     # f_0, f_1, ... orthonormal
    feats = basis[truth] + noise * rng.normal(size=truth.shape + (dim,)) / np.sqrt(dim)
    return (feats / np.linalg.norm(feats, axis=-1, keepdims=True)).astype(np.float32), basis.astype(np.float32)


def test_pooling_and_argmax_pick_the_object_whose_pixels_match(scene):
    *_, owner, truth = scene
    features, basis = synthetic_features(truth)
    embeddings, pixels = object_embeddings(jnp.asarray(owner), jnp.asarray(features), 5)
    np.testing.assert_array_equal(pixels, [(owner == k).sum() for k in range(1, 6)])
    for k in range(4):   # the mean over all views of the owned pixels, normalised
        mean = features[owner == k + 1].mean(0)
        np.testing.assert_allclose(embeddings[k], mean / np.linalg.norm(mean), atol=1e-5)
    scores = np.asarray(phrase_scores(jnp.asarray(basis[1:5]), embeddings, pixels, MASK))
    np.testing.assert_array_equal(np.argmax(scores, axis=1), [0, 1, 2, 3])
    assert np.all(np.diag(scores) > 0.8) and scores[0, 4] == -np.inf
    # Features shifted to the wrong objects move the answer with them.
    swapped = np.where(truth == 1, 2, np.where(truth == 2, 1, truth))
    wrong, _ = synthetic_features(swapped)
    scores = phrase_scores(jnp.asarray(basis[1:3]), *object_embeddings(jnp.asarray(owner), jnp.asarray(wrong), 5), MASK)
    np.testing.assert_array_equal(np.argmax(scores, axis=1), [1, 0])


def test_strided_pooling_block_averages_the_features(scene):
    *_, truth = scene
    features, _ = synthetic_features(truth)
    owner = truth[:, 1::2, 1::2]
    embeddings, pixels = object_embeddings(jnp.asarray(owner), jnp.asarray(features), 5, stride=2)
    blocks = features.reshape(3, HEIGHT // 2, 2, WIDTH // 2, 2, -1).mean((2, 4))
    mean = blocks[owner == 2].mean(0)
    np.testing.assert_allclose(embeddings[1], mean / np.linalg.norm(mean), atol=1e-5)
    assert int(pixels[1]) == (owner == 2).sum()


def test_unseen_objects_score_minus_infinity(scene):
    *_, owner, truth = scene
    features, basis = synthetic_features(truth)
    hidden = np.where(owner == 3, 0, owner)                   # object 2 owns no pixel
    scores = phrase_scores(jnp.asarray(basis[3]), *object_embeddings(jnp.asarray(hidden), jnp.asarray(features), 5),
                           MASK)
    assert scores[0, 2] == -np.inf and np.argmax(scores[0]) != 2


def test_assign_target_and_goal():
    scores = np.array([[0.9, 0.2, 0.1], [0.8, 0.7, -np.inf]])
    assert assign_target_and_goal(scores[:1]) == (0, None)
    assert assign_target_and_goal(scores) == (0, 1)           # never the same object twice
    assert assign_target_and_goal(np.array([[0.5, 0.45, 0.0], [0.9, 0.1, 0.0]])) == (1, 0)


@pytest.fixture(scope="module")
def random_oricorn():
    """Untrained small oriCORN and the spheres' c, p with random z: (config, params, states)."""
    config = small_config()
    z = jax.random.normal(jax.random.PRNGKey(1), (5, 8, config.z_channels))
    return config, init_params(jax.random.PRNGKey(0), config), sphere_states(CENTRES, RADII).replace(z=z)


def test_ground_jits_both_paths_with_oricorn_params(scene, random_oricorn):
    intrinsics, extrinsics, *_ = scene
    config, params, states = random_oricorn
    features = np.random.default_rng(0).normal(size=(3, HEIGHT, WIDTH, 6)).astype(np.float32)
    text = np.eye(6, dtype=np.float32)[:2]
    for options in (GroundingConfig(stride=2, threshold=0.0), GroundingConfig(method="occ", stride=2, threshold=0.0)):
        out = ground(params, text, states, MASK, features, intrinsics, extrinsics, config=config, options=options)
        assert out.index.shape == (2,) and out.scores.shape == (2, 5) and out.pixels.shape == (5,)
        assert out.ownership.shape == (3, HEIGHT // 2, WIDTH // 2)
        assert int(out.pixels.sum()) == 3 * (HEIGHT // 2) * (WIDTH // 2)   # threshold 0: every ray hits something
        assert np.all(np.asarray(out.scores)[:, 4] == -np.inf)
        single = ground(params, text[0], states, MASK, features, intrinsics, extrinsics, config=config, options=options)
        assert single.index.shape == () and single.scores.shape == (5,)
        np.testing.assert_allclose(single.scores, out.scores[0], atol=1e-6)
    before = ground._cache_size()
    ground(params, text, states, MASK, features + 1.0, intrinsics, extrinsics, config=config, options=options)
    assert ground._cache_size() == before                      # new values, same shapes: no recompilation


def test_grounding_config_and_command_errors(scene, random_oricorn):
    intrinsics, extrinsics, *_ = scene
    config, params, states = random_oricorn
    with pytest.raises(GroundingError, match="method"):
        GroundingConfig(method="mesh")
    with pytest.raises(GroundingError):
        GroundingConfig(occ_samples=1)

    @dataclasses.dataclass
    class Clip:
        width: int

        def encode_text(self, texts):
            return np.eye(4, dtype=np.float32)[: len(texts)]

        def dense_features(self, images):
            return np.ones(images.shape[:3] + (self.width,), np.float32)

    images = np.zeros((3, HEIGHT, WIDTH, 3), np.uint8)
    cams = (intrinsics, extrinsics, params, states, MASK)
    with pytest.raises(GroundingError, match="as wide as"):
        ground_command("Fetch the red ball.", Clip(3), images, *cams, config=config)
    with pytest.raises(CommandError):
        ground_command("Juggle the red ball.", Clip(4), images, *cams, config=config)
    with pytest.raises(GroundingError, match="views"):
        ground_command("Fetch the red ball.", Clip(4), images[:2], *cams, config=config)
    with pytest.raises(GroundingError, match="own pixels"):   # random oriCORN at threshold 0.999: nothing is hit
        ground_command("Fetch the red ball.", Clip(4), images, *cams, config=config,
                       options=GroundingConfig(threshold=0.999, stride=4))


def test_trained_oricorn_owns_the_rendered_objects_pixels():
    params, config, _ = load_weights()
    scene_config = dataclasses.replace(default_scene_config(), split="test", image_size=(48, 84))
    counts, paths_agree, hits = np.zeros(3, np.int64), [], []
    for seed in (3, 4):
        record = valid_views(generate_scene_record(scene_config, seed))
        states, slots = record_states(params, config, record), np.flatnonzero(record["object_mask"])
        features, basis = synthetic_features(record["masks"].astype(np.int64))
        args = (params, basis[slots + 1], states, record["object_mask"], features, record["intrinsics"],
                record["extrinsics"])
        by_ray = ground(*args, config=config, options=GroundingConfig(stride=2))
        by_occ = ground(*args, config=config, options=GroundingConfig(method="occ", stride=2, occ_samples=16))
        own, occ = np.asarray(by_ray.ownership), np.asarray(by_occ.ownership)
        counts += ownership_counts(own, record["masks"], 2)
        either = (own > 0) | (occ > 0)
        paths_agree.append(np.mean(own[either] == occ[either]))
        visible = np.array([(record["masks"] == k + 1).sum() >= 20 for k in slots])
        hits.extend((np.asarray(by_ray.index) == slots)[visible])
    recall, precision = counts[0] / counts[1], counts[0] / counts[2]
    print(f"trained oriCORN: ownership vs env masks recall {recall:.3f} precision {precision:.3f}; "
          f"f_occ vs f_ray {np.mean(paths_agree):.3f}; top-1 with mask features {np.mean(hits):.3f}")
    # The shipped weights (792 steps) measured recall 0.88, precision 0.68 (f_ray silhouettes run wide)
    # and f_occ / f_ray agreement 0.62 (f_occ is the weaker decoder: 0.78 held-out accuracy); an untrained
    # f_ray owns pixels at random (recall and precision near the object fraction).
    assert recall > 0.75 and precision > 0.6, (recall, precision)
    assert np.mean(paths_agree) > 0.55 and np.mean(hits) >= 0.9
