"""Soft silhouettes through f_ray: camera rays vs conventions, an analytic sphere f_ray, union, padding, instances."""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from defcorn_agent.estimator.render import camera_rays, instance_map, pool_masks, render_masks
from defcorn_agent.oricorn import ObjectState
from defcorn_agent.oricorn.equivariant import safe_norm
from defcorn_agent.oricorn.model import RayPrediction
from defcorn_env import conventions

HEIGHT, WIDTH = 48, 64
TARGET = np.array([0.5, 0.0, 0.1])
TEMPERATURE = 2e-3   # metres: width of the sphere's soft edge


def cameras(num_views: int = 3):
    """(V, 4), (V, 4, 4) float32 cameras 0.5-0.6 m from TARGET, looking at points near it."""
    intrinsics, extrinsics = [], []
    for i in range(num_views):
        azimuth = 2.0 * np.pi * i / num_views + 0.3
        eye = TARGET + np.array([0.5 * np.cos(azimuth), 0.5 * np.sin(azimuth), 0.25 + 0.05 * i])
        pose = np.eye(4)
        pose[:3, :3] = conventions.look_at_rotation(eye, TARGET + np.array([0.0, 0.02 * i, -0.03]))
        pose[:3, 3] = eye
        intrinsics.append(conventions.intrinsics_from_fovy(50.0, HEIGHT, WIDTH))
        extrinsics.append(pose)
    return np.array(intrinsics, np.float32), np.array(extrinsics, np.float32)


def sphere_states(centres, radii) -> ObjectState:
    """Spheres as states with leading (N,): c the centre, p[0] a surface point (its distance to c is the radius)."""
    c = jnp.asarray(centres, jnp.float32)
    p = c[:, None] + jnp.asarray(radii, jnp.float32)[:, None, None] * jnp.array([[1.0, 0.0, 0.0]])
    return ObjectState(z=jnp.zeros((c.shape[0], 8, 2)), c=c, p=p)


def sphere_ray(state: ObjectState, origins, directions, temperature: float = TEMPERATURE) -> RayPrediction:
    """Analytic f_ray of a sphere: logit (r - distance from c to the ray line) / temperature, entry depth, normal."""
    radius = safe_norm(state.p[0] - state.c)
    t_star = jnp.sum((state.c - origins) * directions, axis=-1)
    offset = origins + t_star[:, None] * directions - state.c
    dist = safe_norm(offset)
    depth = t_star - jnp.sqrt(jnp.maximum(radius ** 2 - dist ** 2, 0.0))
    normal = (origins + depth[:, None] * directions - state.c) / radius
    return RayPrediction(hit=(radius - dist) / temperature, depth=depth, normal=normal)


def render(states, mask, intrinsics, extrinsics, stride=1):
    return jax.jit(render_masks, static_argnums=(0, 5, 6, 7))(sphere_ray, states, jnp.asarray(mask), intrinsics,
                                                              extrinsics, HEIGHT, WIDTH, stride)


def test_camera_rays_match_conventions():
    intrinsics, extrinsics = cameras()
    origins, dirs = jax.jit(camera_rays, static_argnums=(2, 3))(intrinsics, extrinsics, HEIGHT, WIDTH)
    assert origins.shape == (3, 3) and dirs.shape == (3, HEIGHT, WIDTH, 3)
    for v in range(3):
        origin, expected = conventions.pixel_rays(intrinsics[v], extrinsics[v], HEIGHT, WIDTH)
        np.testing.assert_allclose(origins[v], origin, atol=1e-6)
        np.testing.assert_allclose(dirs[v], expected, atol=2e-6)


def test_strided_rays_pass_through_block_centres_and_pool_matches():
    intrinsics, extrinsics = cameras(1)
    origins, dirs = camera_rays(intrinsics, extrinsics, HEIGHT, WIDTH + 1, stride=4)
    assert dirs.shape == (1, HEIGHT // 4, WIDTH // 4, 3)
    jj, ii = np.meshgrid(4.0 * np.arange(WIDTH // 4) + 2.0, 4.0 * np.arange(HEIGHT // 4) + 2.0)
    points = conventions.unproject(np.stack([jj.ravel(), ii.ravel()], 1), np.ones(jj.size), intrinsics[0], extrinsics[0])
    expected = points - extrinsics[0, :3, 3]
    expected /= np.linalg.norm(expected, axis=1, keepdims=True)
    np.testing.assert_allclose(dirs[0].reshape(-1, 3), expected, atol=2e-6)
    masks = np.arange(2 * 5 * 7, dtype=np.float32).reshape(2, 5, 7)
    np.testing.assert_allclose(pool_masks(jnp.asarray(masks), 2), masks[:, :4, :6].reshape(2, 2, 2, 3, 2).mean((2, 4)))


def test_sphere_renders_as_disc_at_its_projection():
    intrinsics, extrinsics = cameras(1)
    centre, radius = TARGET + np.array([0.03, -0.02, 0.01]), 0.04
    out = render(sphere_states([centre], [radius]), [True], intrinsics, extrinsics)
    assert out.foreground.shape == (1, HEIGHT, WIDTH)
    assert out.objects.shape == out.depth.shape == (1, 1, HEIGHT, WIDTH)
    disc = np.asarray(out.foreground[0]) > 0.5
    uv, depth = conventions.project(centre[None], intrinsics[0], extrinsics[0])
    ii, jj = np.nonzero(disc)
    np.testing.assert_allclose([jj.mean() + 0.5, ii.mean() + 0.5], uv[0], atol=0.5)
    distance = np.linalg.norm(centre - extrinsics[0, :3, 3])
    image_radius = intrinsics[0, 0] * np.tan(np.arcsin(radius / distance))
    assert abs(disc.sum() / (np.pi * image_radius ** 2) - 1.0) < 0.05
    # Per pixel: inside iff the ray's angle to the centre is below the sphere's angular radius.
    origin, rays = conventions.pixel_rays(intrinsics[0], extrinsics[0], HEIGHT, WIDTH)
    to_centre = (centre - origin) / distance
    angle, half = np.arccos(np.clip(rays @ to_centre, -1, 1)), np.arcsin(radius / distance)
    clear = np.abs(angle - half) > 0.01
    assert clear.mean() > 0.9
    np.testing.assert_array_equal(disc[clear], (angle < half)[clear])
    # Depth: where the ray enters the sphere.
    hit = disc & clear
    entry = origin + np.asarray(out.depth[0, 0])[hit][:, None] * rays[hit]
    np.testing.assert_allclose(np.linalg.norm(entry - centre, axis=1), radius, atol=1e-4)


def test_union_over_objects_ignores_padded_slots():
    intrinsics, extrinsics = cameras(2)
    centres = [TARGET + [0.0, -0.04, 0.0], TARGET + [0.0, 0.04, 0.0], TARGET + [0.0, 0.0, 0.05]]
    states = sphere_states(centres, [0.05, 0.05, 0.08])
    soft = functools.partial(sphere_ray, temperature=2e-2)   # soft edges, so the union is not just a max
    run = jax.jit(render_masks, static_argnums=(0, 5, 6))
    both = run(soft, states, jnp.array([True, True, False]), intrinsics, extrinsics, HEIGHT, WIDTH)
    np.testing.assert_array_equal(both.objects[2], 0.0)
    a, b = both.objects[0], both.objects[1]
    np.testing.assert_allclose(both.foreground, 1 - (1 - a) * (1 - b), atol=1e-6)
    assert float(jnp.max(jnp.abs(both.foreground - jnp.maximum(a, b)))) > 0.05
    alone = run(soft, jax.tree.map(lambda x: x[:2], states), jnp.array([True, True]), intrinsics, extrinsics,
                HEIGHT, WIDTH)
    np.testing.assert_allclose(both.foreground, alone.foreground, atol=1e-6)
    with_third = run(soft, states, jnp.array([True, True, True]), intrinsics, extrinsics, HEIGHT, WIDTH)
    assert float(jnp.sum(with_third.foreground)) > float(jnp.sum(both.foreground)) + 10.0


def test_instance_map_nearest_hit_wins():
    intrinsics, extrinsics = cameras(1)
    eye = extrinsics[0, :3, 3]
    far = TARGET
    near = eye + 0.6 * (far - eye)     # on the same line of sight, in front
    states = sphere_states([far, near, TARGET + [0.0, 0.0, 0.3]], [0.08, 0.02, 0.05])
    out = render(states, [True, True, False], intrinsics, extrinsics)
    ids = np.asarray(instance_map(out))[0]
    (u_far, v_far), (u_near, v_near) = conventions.project(np.stack([far, near]), intrinsics[0], extrinsics[0])[0]
    assert ids[int(v_near), int(u_near)] == 2                       # both hit: the nearer (slot 1) wins
    assert ids[int(v_far) + 5, int(u_far)] == 1                     # only the far sphere there
    assert ids[2, 2] == 0                                           # background
    assert not np.any(ids == 3)                                     # padded slot never shows
    np.testing.assert_array_equal(ids == 2, np.asarray(out.objects[1, 0]) > 0.5)   # near disc never occluded


def test_render_vmaps_over_sample_sets():
    intrinsics, extrinsics = cameras(2)
    rng = np.random.default_rng(0)
    centres = TARGET + rng.normal(scale=0.03, size=(3, 2, 3))
    sets = jax.vmap(lambda c: sphere_states(c, jnp.array([0.03, 0.04])))(jnp.asarray(centres))
    masks = jnp.array([[True, True], [True, False], [False, True]])
    batched = jax.jit(jax.vmap(lambda s, m: render_masks(sphere_ray, s, m, intrinsics, extrinsics, HEIGHT, WIDTH, 2)))
    out = batched(sets, masks)
    assert out.foreground.shape == (3, 2, HEIGHT // 2, WIDTH // 2)
    for b in range(3):
        single = render(jax.tree.map(lambda x: x[b], sets), masks[b], intrinsics, extrinsics, stride=2)
        np.testing.assert_allclose(out.foreground[b], single.foreground, atol=1e-5)
