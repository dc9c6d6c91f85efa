"""Procedural object library (bowl, bottle, cup, can, mug, camera) and user meshes.

``build_object(spec)`` realises an ``ObjectSpec`` as an ``ObjectAsset``: watertight mesh,
coacd convex parts (cached on disk), volumetric centroid, representative points and a surface
sampler. Train and test shapes have disjoint parameters (see ``shapes``).
"""
from .appearance import COLOURS, MATERIALS, material_params, object_rgba
from .asset import NUM_REP_POINTS, ObjectAsset, build_object, representative_points, sample_object_spec
from .decompose import COACD_PARAMS, SHIPPED_CACHE_DIR, DecompositionFallbackWarning, convex_parts, mesh_key
from .folder import LoadedMeshes, MeshFileReport, load_mesh_folder
from .repair import mesh_defects, repair_mesh
from .shapes import SIZE_RANGES, TEST_BANDS, canonical_mesh, library_shape_ids, shape_params
from .spec import CATEGORIES, SPLITS, SYMMETRIC_CATEGORIES, USER_CATEGORY, ObjectSpec, check_scale
from .usermesh import load_user_mesh, read_user_mesh

__all__ = [
    "CATEGORIES", "COACD_PARAMS", "COLOURS", "MATERIALS", "NUM_REP_POINTS", "SHIPPED_CACHE_DIR", "SYMMETRIC_CATEGORIES",
    "SIZE_RANGES", "SPLITS", "TEST_BANDS", "USER_CATEGORY", "DecompositionFallbackWarning", "LoadedMeshes",
    "MeshFileReport", "ObjectAsset", "ObjectSpec", "build_object", "canonical_mesh", "check_scale", "convex_parts",
    "library_shape_ids", "load_mesh_folder", "load_user_mesh", "material_params", "mesh_defects", "mesh_key",
    "object_rgba", "read_user_mesh", "repair_mesh", "representative_points", "sample_object_spec", "shape_params",
]
