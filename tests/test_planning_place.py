"""Placements: candidates where each relation wants them, rigid hand poses, and (trained weights) true outcomes."""
import defcorn_env  # noqa: F401  (first: selects the offscreen GL backend)

import gymnasium as gym
import jax
import numpy as np
import pytest

from defcorn_agent.oricorn.config import small_config
from defcorn_agent.oricorn.model import init_params
from defcorn_agent.oricorn.weights import load_weights
from defcorn_agent.planning.collision import make_obstacles
from defcorn_agent.planning.errors import NoPlacementError, PlanningInputError
from defcorn_agent.planning.place import (
    PlaceConfig, PlacementCandidate, axis_extents, plan_placements, sample_candidates,
)
from defcorn_agent.planning.scene import oracle_states, true_objects
from defcorn_env.tasks.commands import RELATIONS
from defcorn_env.tasks.predicates import Placement, relation_holds

FORWARD = np.array([1.0, 0.0])


def _box(centre, half, bottom):
    centre = np.asarray(centre, float)
    lo = np.array([centre[0] - half[0], centre[1] - half[1], bottom])
    hi = np.array([centre[0] + half[0], centre[1] + half[1], bottom + 2 * half[2]])
    return Placement(lo, hi, np.array([centre[0], centre[1], bottom + half[2]]), "bowl")


@pytest.mark.parametrize("relation", RELATIONS)
def test_candidates_satisfy_the_relation_on_exact_extents(relation):
    goal = _box([0.5, 0.0], [0.08, 0.08, 0.04], 0.7)                        # a bowl-sized goal on a table at 0.7
    held_ext = np.array([[0.03, 0.03, 0.03, 0.03, 0.05, 0.05], [0.04, 0.02, 0.03, 0.03, 0.05, 0.05]])
    k, centroids, ext = sample_candidates(relation, held_ext, goal, 0.7, FORWARD, PlaceConfig(num_candidates=64),
                                          np.random.default_rng(0))
    assert centroids.shape == (64, 3) and np.array_equal(ext, held_ext[k])
    boxes = [Placement(c - e[[1, 3, 5]], c + e[[0, 2, 4]], c, "can") for c, e in zip(centroids, ext)]
    assert np.mean([relation_holds(relation, b, goal, FORWARD) for b in boxes]) >= 0.9
    if relation not in ("inside", "up"):
        assert np.allclose([b.bottom for b in boxes], 0.7 + PlaceConfig.drop)


def test_hand_follows_the_object_rigidly():
    motion = np.eye(4)
    motion[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]
    motion[:3, 3] = [0.1, 0.2, 0.0]
    hand = np.eye(4)
    hand[:3, 3] = [0.5, 0.0, 0.9]
    point_in_hand = np.array([0.0, 0.0, 0.1, 1.0])            # a point of the held object, in the hand frame
    moved_hand = PlacementCandidate(motion, 0.0).hand_pose(hand)
    np.testing.assert_allclose(moved_hand @ point_in_hand, motion @ (hand @ point_in_hand))


def test_bad_inputs():
    config = small_config()
    params = init_params(jax.random.PRNGKey(0), config)
    states = jax.tree.map(lambda x: x[:1], oracle_states(params, config, true_objects(
        [{"category": "can", "shape_id": 0, "split": "train", "scale": 1.0, "colour": "red", "material": "matte"}],
        np.array([[0.5, 0, 0.7, 1, 0, 0, 0]]))))
    obstacles = make_obstacles(states, [0.1])
    with pytest.raises(PlanningInputError, match="relation"):
        plan_placements(params, config, states, 0.1, states, 0.1, "beside", 0.7, obstacles)
    with pytest.raises(PlanningInputError, match="hypothesis"):
        plan_placements(params, config, jax.tree.map(lambda x: x[0], states), 0.1, states, 0.1, "left", 0.7, obstacles)


def test_placements_hold_on_the_true_geometry():
    params, config, _ = load_weights()
    env = gym.make("defcorn/PickPlace-v0", num_views=2, height=32, width=32, scene_kind="table",
                   num_objects=3).unwrapped
    outcomes, extent_errors = [], []
    for relation in RELATIONS:
        for seed in range(6):
            try:
                obs, info = env.reset(seed=seed, options={"template": f"place_{relation}"})
            except Exception:
                continue
            objects = true_objects(info["object_specs"], info["object_poses"])
            states = oracle_states(params, config, objects)
            t, g = env.command.target_index, env.command.goal_index
            pick = lambda i: jax.tree.map(lambda x: x[i], states)  # noqa: E731
            ext = np.asarray(axis_extents(params, config, pick(slice(g, g + 1)), float(objects.radius[g]), 48))[0]
            lo, hi = objects.meshes[g].bounds - objects.centroids[g]
            extent_errors.append(np.abs(ext - np.stack([hi, -lo], 1).ravel()).max())
            others = [i for i in range(len(objects.radius)) if i != t]
            boxes = env.scene.boxes
            obstacles = make_obstacles(pick(np.array(others)), objects.radius[others],
                                       box_centers=[b.pos for b in boxes], box_halves=[b.half for b in boxes])
            try:
                best = plan_placements(params, config, pick(slice(t, t + 1)), float(objects.radius[t]),
                                       pick(slice(g, g + 1)), float(objects.radius[g]), relation,
                                       env.scene.surfaces[0].height, obstacles)[0]
            except NoPlacementError:
                outcomes.append(False)
                break
            mesh = objects.meshes[t].copy()
            mesh.apply_transform(best.motion)
            c = best.motion[:3, :3] @ objects.centroids[t] + best.motion[:3, 3]
            goal = Placement(*objects.meshes[g].bounds, objects.centroids[g], "goal")
            outcomes.append(relation_holds(relation, Placement(*mesh.bounds, c, "target"), goal, FORWARD))
            break
    env.close()
    print(f"placements satisfying the relation on the true meshes: {np.mean(outcomes):.2f} of {len(outcomes)}; "
          f"goal extent error max {np.max(extent_errors) * 1000:.1f} mm")
    assert np.mean(outcomes) >= 0.6


def test_lateral_candidates_cover_the_predicates_cone():
    """Candidates must reach strays and gaps an object right beside the goal leaves free (seed 13 of the
    pickplace eval: a camera directly behind the goal can blocked every candidate within 0.3 x along)."""
    goal = _box([0.5, 0.0], [0.03, 0.03, 0.06], 0.7)
    held_ext = np.full((1, 6), 0.03)
    _, centroids, _ = sample_candidates("behind", held_ext, goal, 0.7, FORWARD, PlaceConfig(), np.random.default_rng(0))
    along, perp = centroids[:, 0] - 0.5, np.abs(centroids[:, 1])
    assert (perp > 0.6 * along).mean() > 0.1 and (along - 0.06 > 0.09).mean() > 0.1


def test_inside_candidates_fit_the_opening_above_the_floor():
    from defcorn_agent.planning.place import fits_opening
    goal = _box([0.5, 0.0], [0.045, 0.045, 0.05], 0.7)
    held = lambda x, r: Placement(np.array([x - r, -r, 0.72]), np.array([x + r, r, 0.8]), np.array([x, 0, 0.76]), "can")  # noqa: E731
    assert fits_opening(held(0.5, 0.029), goal, 0.006) and not fits_opening(held(0.515, 0.029), goal, 0.006)
    assert not fits_opening(held(0.5, 0.042), goal, 0.006)
    _, centroids, ext = sample_candidates("inside", np.full((1, 6), 0.029), goal, 0.7, FORWARD, PlaceConfig(),
                                          np.random.default_rng(0))
    assert np.all(centroids[:, 2] - ext[:, 5] >= 0.7 + PlaceConfig.inside_floor - 1e-9)


def test_reach_order_tries_small_turns_first():
    from defcorn_agent.planning.place import reach_order, turn

    def cand(yaw, margin):
        m = np.eye(4)
        m[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
        return PlacementCandidate(m, margin)
    # best first by margin: the turned ones are safest, as in seeds 4 and 5 of the pickplace eval
    candidates = [cand(np.pi, 3.0), cand(np.pi, 2.9), cand(np.pi / 2, 2.8), cand(-np.pi / 2, 2.7), cand(0.0, 1.0),
                  cand(0.0, 0.9), cand(np.pi / 4, 0.5)]
    order = reach_order(candidates)
    assert sorted(id(c) for c in order) == sorted(id(c) for c in candidates)
    assert [round(np.degrees(turn(c))) for c in order[:3]] == [0, 0, 45]
    assert order[0].margin == 1.0 and abs(turn(order[-1])) == np.pi
