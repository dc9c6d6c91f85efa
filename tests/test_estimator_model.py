"""DEF estimator networks: config, state normalisation, camera helpers vs conventions, shapes, padded views."""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from defcorn_agent.estimator import model
from defcorn_agent.estimator.config import (
    VARIANTS, EstimatorConfig, default_config, flatten_state, small_config, unflatten_state,
)
from defcorn_agent.oricorn import ObjectState
from defcorn_agent.oricorn import default_config as oricorn_default_config
from defcorn_env import conventions

CONFIGS = {v: small_config(variant=v) for v in VARIANTS}
CENTRE = np.array([0.55, 0.0, 0.8], np.float32)


def scene_cameras(num_views: int, height: int, width: int, seed: int = 0):
    """(V, 4), (V, 4, 4) float32 cameras around CENTRE, looking at it."""
    rng = np.random.default_rng(seed)
    intrinsics, extrinsics = [], []
    for i in range(num_views):
        azimuth, elevation, distance = rng.uniform(-1.2, 1.2) + 0.5 * i, rng.uniform(0.3, 0.9), rng.uniform(0.6, 1.0)
        eye = CENTRE + distance * np.array([-np.cos(elevation) * np.cos(azimuth), -np.cos(elevation) * np.sin(azimuth),
                                            np.sin(elevation)])
        pose = np.eye(4)
        pose[:3, :3] = conventions.look_at_rotation(eye, CENTRE + rng.uniform(-0.05, 0.05, 3))
        pose[:3, 3] = eye
        intrinsics.append(conventions.intrinsics_from_fovy(rng.uniform(45, 55), height, width))
        extrinsics.append(pose)
    return np.array(intrinsics, np.float32), np.array(extrinsics, np.float32)


def random_states(rng, config: EstimatorConfig, n: int) -> ObjectState:
    c = CENTRE + rng.normal(size=(n, 3)) * 0.1
    return ObjectState(z=jnp.asarray(rng.normal(size=(n, 8, config.z_channels)), jnp.float32),
                       c=jnp.asarray(c, jnp.float32),
                       p=jnp.asarray(c[:, None] + rng.normal(size=(n, config.num_rep_points, 3)) * 0.03, jnp.float32))


@functools.lru_cache(maxsize=None)
def params_for(variant: str):
    return model.init_params(jax.random.PRNGKey(0), CONFIGS[variant])


@functools.partial(jax.jit, static_argnames="config")
def forward(params, rgb, intrinsics, extrinsics, view_mask, state, t, config):
    """features, segmentation logits, x0_hat (world ObjectState), confidence logits for noisy world states."""
    cameras = model.make_cameras(intrinsics, extrinsics, view_mask, CENTRE)
    features = model.image_features(params, rgb, cameras, config)
    x0, logits = model.denoise(params, features, cameras, state, t, config)
    return features, model.segment(params, features, config), x0, logits


def inputs(config: EstimatorConfig, num_views: int = 3, seed: int = 0):
    """rgb (V, H, W, 3) uint8, cameras, all-valid view mask, noisy world states of N slots."""
    rng = np.random.default_rng(seed)
    h, w = config.image_size
    intrinsics, extrinsics = scene_cameras(num_views, h, w, seed)
    rgb = rng.integers(0, 256, (num_views, h, w, 3), dtype=np.uint8)
    x_t = jnp.asarray(rng.normal(size=(config.num_slots, config.state_dim)), jnp.float32)
    return rgb, intrinsics, extrinsics, np.ones(num_views, bool), unflatten_state(x_t, CENTRE, config)


# ------------------------------------------------------------------------------------ config and state
def test_config_defaults_match_oricorn_and_validate():
    cfg, ori = default_config(), oricorn_default_config()
    assert (cfg.z_channels, cfg.num_rep_points) == (ori.z_channels, ori.num_rep_points) == (32, 32)
    assert (cfg.image_size, cfg.num_slots, cfg.num_blocks, cfg.num_heads, cfg.qkv_size, cfg.diffusion_steps) == (
        (64, 112), 16, 2, 4, 32, 5)
    assert cfg.state_dim == 3 + 3 * 32 + 8 * 32
    assert small_config().z_channels == 16
    with pytest.raises(ValueError, match="variant"):
        default_config(variant="regression")
    with pytest.raises(ValueError, match="multiples"):
        default_config(image_size=(62, 112))
    with pytest.raises(ValueError, match="qkv_size"):
        default_config(qkv_size=30)


def test_flatten_normalises_and_round_trips():
    cfg = CONFIGS["def"]
    s = random_states(np.random.default_rng(0), cfg, 5)
    x = flatten_state(s, CENTRE, cfg)
    assert x.shape == (5, cfg.state_dim)
    np.testing.assert_allclose(x[:, :3], (s.c - CENTRE) / cfg.scene_scale, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(x[:, 3:6], (s.p[:, 0] - CENTRE) / cfg.scene_scale, rtol=1e-5, atol=1e-6)
    back = unflatten_state(x, CENTRE, cfg)
    for a, b in zip(jax.tree_util.tree_leaves(back), jax.tree_util.tree_leaves(s)):
        np.testing.assert_allclose(a, b, atol=1e-6)
    assert jnp.abs(x).max() < 5.0  # ~unit range for objects near the centre


# ------------------------------------------------------------------------------------ camera helpers
def test_projection_and_rays_match_conventions():
    intrinsics, extrinsics = scene_cameras(3, 48, 80, seed=3)
    points = np.random.default_rng(1).normal(size=(200, 3)) * 0.5 + CENTRE
    for k, e in zip(intrinsics, extrinsics):
        uv_ref, depth_ref = conventions.project(points, k, e)
        uv, depth = model.project_points(jnp.asarray(points, jnp.float32), k, e)
        ok = np.abs(depth_ref) > 0.05   # includes points behind the camera
        assert ok.sum() > 150
        np.testing.assert_allclose(depth, depth_ref, atol=1e-5)
        np.testing.assert_allclose(np.asarray(uv)[ok], uv_ref[ok], rtol=1e-4, atol=1e-2)
        origin_ref, dirs_ref = conventions.pixel_rays(k, e, 48, 80)
        origin, dirs = model.pixel_rays(jnp.asarray(k), jnp.asarray(e), 48, 80)
        np.testing.assert_allclose(origin, origin_ref, atol=1e-6)
        np.testing.assert_allclose(dirs, dirs_ref, atol=1e-5)
    uv, _ = model.project_points(jnp.asarray(extrinsics[0, :3, 3]), intrinsics[0], extrinsics[0])
    assert np.all(np.isfinite(uv))  # the camera centre itself: depth 0, uv stays finite


def test_bilinear_interpolates_between_pixel_centres():
    fmap = jnp.arange(4 * 5 * 2, dtype=jnp.float32).reshape(4, 5, 2)
    uv = jnp.array([[2.5, 1.5], [3.0, 1.5], [2.5, 2.0], [0.1, 0.1], [4.9, 3.9]])
    out = np.asarray(model.bilinear(fmap, uv))
    np.testing.assert_allclose(out[0], fmap[1, 2])
    np.testing.assert_allclose(out[1], (fmap[1, 2] + fmap[1, 3]) / 2)
    np.testing.assert_allclose(out[2], (fmap[1, 2] + fmap[2, 2]) / 2)
    np.testing.assert_allclose(out[3], fmap[0, 0])       # borders replicate
    np.testing.assert_allclose(out[4], fmap[3, 4])


def test_gather_features_max_pools_over_views_that_see_the_point():
    h, w = 8, 14
    intrinsics, extrinsics = scene_cameras(3, h, w, seed=2)
    maps = jnp.asarray(np.random.default_rng(0).normal(size=(3, h, w, 4)), jnp.float32)
    cams = model.make_cameras(intrinsics, extrinsics, np.array([True, True, False]), CENTRE)
    behind = extrinsics[0, :3, 3] - 0.5 * extrinsics[0, :3, 2]   # behind view 0, likely seen by view 1
    points = jnp.asarray(np.stack([CENTRE, CENTRE + [0.0, 0.0, 30.0], behind]), jnp.float32)
    out = np.asarray(model.gather_features(maps, cams, points, near=0.01))
    per_view = []
    for v in range(2):
        uv, depth = model.project_points(points, intrinsics[v], extrinsics[v])
        inside = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h) & (depth > 0.01)
        per_view.append(np.where(np.asarray(inside)[:, None], model.bilinear(maps[v], uv), -np.inf))
    expected = np.max(per_view, axis=0)
    seen = np.isfinite(expected[:, 0])
    assert seen[0] and not seen[1]                       # the centre is seen, a point 30 m up is not
    np.testing.assert_allclose(out[:, 4], seen.astype(float))
    np.testing.assert_allclose(out[:, :4], np.where(seen[:, None], expected, 0.0), atol=1e-6)


def test_scene_centre_from_cameras_finds_the_aim_point():
    intrinsics, extrinsics = scene_cameras(4, 16, 28, seed=5)
    centre = model.scene_center_from_cameras(jnp.asarray(extrinsics), jnp.ones(4, bool))
    assert np.linalg.norm(centre - CENTRE) < 0.06          # targets jitter by 0.05 per axis
    garbage = extrinsics.copy()
    garbage[2:] = np.nan
    one = model.make_cameras(intrinsics, garbage, np.array([True, False, False, False])).center
    assert np.all(np.isfinite(one)) and np.linalg.norm(one - extrinsics[0, :3, 3]) < 1.1


# ------------------------------------------------------------------------------------ networks
@pytest.mark.parametrize("variant", VARIANTS)
def test_forward_shapes_and_time_input(variant):
    cfg = CONFIGS[variant]
    params = params_for(variant)
    rgb, intrinsics, extrinsics, mask, state = inputs(cfg)
    features, seg, x0, logits = forward(params, rgb, intrinsics, extrinsics, mask, state, 40, cfg)
    h, w = cfg.image_size
    assert features.shape == (3, h, w, cfg.feature_dim) and seg.shape == (3, h, w)
    assert x0.z.shape == (cfg.num_slots, 8, cfg.z_channels) and x0.c.shape == (cfg.num_slots, 3)
    assert x0.p.shape == (cfg.num_slots, cfg.num_rep_points, 3) and logits.shape == (cfg.num_slots,)
    assert all(np.all(np.isfinite(a)) for a in jax.tree_util.tree_leaves((features, seg, x0, logits)))
    # The diffusion variants depend on t, NonDM does not (perturbed: AdaNorm starts at zero).
    rng = np.random.default_rng(1)
    noisy = jax.tree_util.tree_map(lambda a: np.asarray(a) + rng.normal(0, 0.1, a.shape).astype(np.float32), params)
    logits_40, logits_3 = (forward(noisy, rgb, intrinsics, extrinsics, mask, state, t, cfg)[3] for t in (40, 3))
    assert np.allclose(logits_40, logits_3) == (variant == "nondm")
    if variant == "nondm":
        assert model.learned_queries(params, cfg).shape == (cfg.num_slots, cfg.state_dim)
    else:
        with pytest.raises(ValueError, match="learned queries"):
            model.learned_queries(params, cfg)


@pytest.mark.parametrize("variant", ["def", "detr3d"])
def test_padded_views_are_ignored(variant):
    cfg = CONFIGS[variant]
    params = params_for(variant)
    rgb, intrinsics, extrinsics, _, state = inputs(cfg, seed=1)
    mask = np.array([True, True, False])
    base = forward(params, rgb, intrinsics, extrinsics, mask, state, 40, cfg)
    rng = np.random.default_rng(7)
    junk_rgb, junk_k, junk_e = rgb.copy(), intrinsics.copy(), extrinsics.copy()
    junk_rgb[2] = rng.integers(0, 256, junk_rgb[2].shape)
    junk_k[2], junk_e[2] = np.nan, rng.normal(size=(4, 4))
    junk = forward(params, junk_rgb, junk_k, junk_e, mask, state, 40, cfg)
    for a, b in zip(jax.tree_util.tree_leaves(base), jax.tree_util.tree_leaves(junk)):
        np.testing.assert_array_equal(a, b)
    assert np.all(np.asarray(base[0][2]) == 0.0)           # padded view's features are zero
    # The same junk in a valid view does change the slots.
    changed = forward(params, junk_rgb, intrinsics, extrinsics, np.ones(3, bool), state, 40, cfg)
    unpadded = forward(params, rgb, intrinsics, extrinsics, np.ones(3, bool), state, 40, cfg)
    assert not np.allclose(changed[3], unpadded[3])
