"""Planning with oriCORN states only (no meshes), under H estimation hypotheses.

``latent_robot`` the Panda's links as latent objects moved by JAX forward kinematics;
``collision`` the jitted checker (f_col for objects, f_plane for boxes, free only if free in every
hypothesis); ``ik`` mink IK with typed failures; ``motion`` RRT-Connect + shortcutting with batched
edge checks; ``grasp`` antipodal grasps from f_occ contacts; ``place`` relation-satisfying placements;
``orion`` the DEF-oriON baseline checker; ``scene`` oracle states; ``evaluate`` the benchmarks.
"""
from defcorn_agent.planning.collision import CollisionChecker, Obstacles, make_obstacles
from defcorn_agent.planning.errors import (
    IKError, NoGraspError, NoPathError, NoPlacementError, PlanningError, PlanningInputError,
)
from defcorn_agent.planning.grasp import Grasp, GraspConfig, plan_grasp
from defcorn_agent.planning.ik import IKConfig, PandaIK, grasp_configurations, place_configurations
from defcorn_agent.planning.latent_robot import LatentRobot, build_latent_robot, link_states_batch
from defcorn_agent.planning.motion import MotionConfig, MotionPlan, plan_motion
from defcorn_agent.planning.orion import OrionChecker
from defcorn_agent.planning.place import PlaceConfig, PlacementCandidate, plan_placements

__all__ = [
    "CollisionChecker", "Grasp", "GraspConfig", "IKConfig", "IKError", "LatentRobot", "MotionConfig", "MotionPlan",
    "NoGraspError", "NoPathError", "NoPlacementError", "Obstacles", "OrionChecker", "PandaIK", "PlaceConfig",
    "PlacementCandidate", "PlanningError", "PlanningInputError", "build_latent_robot", "grasp_configurations",
    "link_states_batch", "make_obstacles", "place_configurations", "plan_grasp", "plan_motion", "plan_placements",
]
