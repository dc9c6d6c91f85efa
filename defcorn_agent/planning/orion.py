"""DEF-oriON: the occupancy-only baseline checker (the paper's comparison, after Le et al. 2023).

Each object's and each link's surface is sampled once from f_occ (``occupancy_point_cloud``: a
grid classified by f_occ, near-surface cells, Newton projection onto the 0.5 level set); links'
clouds are sampled in their body frames and moved by forward kinematics. A link and an object
collide when a point of either cloud is inside the other by f_occ; a link and a static solid when a
point of the link's cloud lies inside the solid (its face planes, exactly). The same bounding-sphere
bounds as the latent checker decide far pairs, so the two differ only in how near pairs are tested.
Same interface as ``CollisionChecker``: ``checker(qs (Q, 7)) -> (Q,) bool``.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from defcorn_agent.oricorn.surface import occupancy_point_cloud
from defcorn_agent.oricorn.config import OricornConfig
from defcorn_agent.oricorn.model import occupancy
from defcorn_agent.oricorn.state import ObjectState
from defcorn_agent.planning.collision import (
    MOVING_LINKS, Obstacles, in_chunks, points_in_solids, segment_distance, sparse_pairs, validated_configurations,
)
from defcorn_agent.planning.errors import PlanningInputError
from defcorn_agent.planning.latent_robot import LatentRobot, link_poses


@functools.partial(jax.jit, static_argnames=("config", "num_points"))
def surface_clouds(params, config: OricornConfig, states: ObjectState, radius, key, num_points: int) -> jax.Array:
    """f_occ surface clouds (N, P, 3) of states with leading (N,), in cubes of half-size ``radius`` (N,)."""
    occ_fn = lambda s, q: occupancy(params, s, q, config)  # noqa: E731
    keys = jax.random.split(key, states.c.shape[0])
    cloud = lambda s, r, k: occupancy_point_cloud(occ_fn, s, k, num_points, half_extent=r)  # noqa: E731
    return jax.vmap(cloud)(states, radius, keys)


def _orion_logits(params, config, latent: LatentRobot, obstacles: Obstacles, link_clouds, object_clouds, qs, keep,
                  budget):
    """Largest inside-logit (Q,) of each configuration over the kept links, objects and solids."""
    q, h, k = qs.shape[0], *obstacles.object_mask.shape
    rots, poss = jax.vmap(lambda x: link_poses(latent, x))(qs)              # (Q, L, 3, 3), (Q, L, 3)
    rots, poss = rots[:, keep].reshape(-1, 3, 3), poss[:, keep].reshape(-1, 3)
    link_index = jnp.tile(jnp.asarray(keep), q)
    links = jax.tree.map(lambda x: x[link_index], latent.links).transform(rots, poss)   # (N,)
    clouds = jnp.einsum("nij,npj->npi", rots, link_clouds[link_index]) + poss[:, None]  # (N, P, 3)
    objects = jax.tree.map(lambda x: x.reshape((h * k,) + x.shape[2:]), obstacles.objects)
    segments = jnp.einsum("nij,nej->nei", rots, latent.segments[link_index]) + poss[:, None]
    gap = segment_distance(objects.c, segments)
    sphere = jnp.linalg.norm(links.c[:, None] - objects.c[None], axis=-1)
    object_radius = obstacles.object_radius.reshape(-1)[None]
    close = (gap <= latent.capsule_radius[link_index][:, None] + object_radius) \
        & (sphere <= latent.radius[link_index][:, None] + object_radius) & obstacles.object_mask.reshape(-1)
    take = lambda tree, i: jax.tree.map(lambda x: x[i], tree)  # noqa: E731
    occ = lambda s, x: jnp.max(occupancy(params, s, x, config))  # noqa: E731

    def pair(i, j):
        return jnp.maximum(jax.vmap(occ)(take(objects, j), clouds[i]), jax.vmap(occ)(take(links, i), object_clouds[j]))

    col = sparse_pairs(pair, close, budget)                                       # (N, HK)
    solid = jnp.where(points_in_solids(clouds, obstacles), jnp.inf, -jnp.inf)
    worst = jnp.maximum(jnp.max(col, axis=-1, initial=-jnp.inf), solid)
    return jnp.max(worst.reshape(q, len(keep)), axis=-1)


_jitted = jax.jit(_orion_logits, static_argnames=("config", "keep", "budget"))


class OrionChecker:
    """``checker(qs (Q, 7)) -> (Q,) bool`` by f_occ inside-tests of sampled surface points (DEF-oriON).

    The clouds (``num_points`` per object and link) are sampled at construction; ``setup_seconds``
    says how long that took.
    """

    def __init__(self, params, config: OricornConfig, latent: LatentRobot, obstacles: Obstacles, num_points: int = 256,
                 seed: int = 0, chunks: tuple[int, ...] = (16, 64), link_mask: tuple[bool, ...] = MOVING_LINKS,
                 pair_fraction: float = 0.0625):
        import time

        if len(link_mask) != len(latent.body):
            raise PlanningInputError(f"link_mask needs {len(latent.body)} entries (one per link), got {len(link_mask)}")
        start = time.perf_counter()
        key_links, key_objects = jax.random.split(jax.random.PRNGKey(seed))
        self.link_clouds = surface_clouds(params, config, latent.links, 1.1 * latent.radius, key_links, num_points)
        h, k = obstacles.object_mask.shape
        flat = jax.tree.map(lambda x: x.reshape((h * k,) + x.shape[2:]), obstacles.objects)
        self.object_clouds = jax.block_until_ready(surface_clouds(
            params, config, flat, jnp.maximum(obstacles.object_radius.reshape(-1), 0.05), key_objects, num_points))
        self.setup_seconds = time.perf_counter() - start
        self.params, self.config, self.latent, self.obstacles = params, config, latent, obstacles
        self.keep = tuple(int(i) for i in np.flatnonzero(link_mask))
        self.chunks, self.pair_fraction = tuple(sorted(int(c) for c in chunks)), float(pair_fraction)
        self.calls = self.configurations = 0

    def logits(self, qs) -> np.ndarray:
        """(Q,) largest f_occ inside-logit (or +-inf from the exact rules) of each configuration."""
        qs = validated_configurations(qs)
        self.calls += 1
        self.configurations += len(qs)
        pairs = len(self.keep) * self.obstacles.object_mask.size
        budget = lambda x: max(1, int(np.ceil(self.pair_fraction * len(x) * pairs)))  # noqa: E731
        fn = lambda x: _jitted(self.params, self.config, self.latent, self.obstacles, self.link_clouds,  # noqa: E731
                               self.object_clouds, x, self.keep, budget(x))
        return in_chunks(fn, qs, self.chunks)

    def __call__(self, qs) -> np.ndarray:
        return self.logits(qs) > 0
