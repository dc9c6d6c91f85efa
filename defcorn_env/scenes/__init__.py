"""Scene specs, procedural layouts, settling and compilation to MuJoCo."""
from defcorn_env.scenes.builder import SceneModel, build_scene
from defcorn_env.scenes.sampler import MAX_OBJECTS, sample_scene
from defcorn_env.scenes.settle import SettleReport, settle
from defcorn_env.scenes.spec import SCENE_KINDS, BoxSpec, PlacedObject, SceneSpec, SupportSurface

__all__ = [
    "BoxSpec", "MAX_OBJECTS", "PlacedObject", "SCENE_KINDS", "SceneModel", "SceneSpec", "SettleReport",
    "SupportSurface", "build_scene", "sample_scene", "settle",
]
