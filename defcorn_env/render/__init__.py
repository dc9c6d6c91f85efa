"""Cameras and offscreen rendering."""
from defcorn_env.render.cameras import MAX_VIEWS, MIN_VIEWS, CameraBounds, CameraSpec, sample_cameras
from defcorn_env.render.renderer import RenderedViews, SceneRenderer

__all__ = ["CameraBounds", "CameraSpec", "MAX_VIEWS", "MIN_VIEWS", "RenderedViews", "SceneRenderer", "sample_cameras"]
