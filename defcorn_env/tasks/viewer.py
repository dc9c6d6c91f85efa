"""``render`` / ``close`` shared by the tasks: an overview camera on the built scene, and renderer clean-up."""
from __future__ import annotations

import mujoco


class SceneViewerMixin:
    """For gymnasium envs holding ``scene``, ``data``, ``render_mode``, ``_built`` (the compiled scene) and the
    renderers ``_renderer`` (observations) and ``_viewer_renderer`` (``render``); put it before ``gym.Env``."""

    viewer_elevation: float = -30.0  # degrees, of the 240x320 overview camera

    def render(self):
        if self.render_mode != "rgb_array" or self._built is None:
            return None
        if self._viewer_renderer is None:
            self._viewer_renderer = mujoco.Renderer(self._built.model, 240, 320)
        cam = mujoco.MjvCamera()
        cam.lookat[:] = self.scene.workspace_center
        cam.distance, cam.azimuth, cam.elevation = 1.9, 200.0, self.viewer_elevation
        self._viewer_renderer.update_scene(self.data, camera=cam)
        return self._viewer_renderer.render().copy()

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        if self._viewer_renderer is not None:
            self._viewer_renderer.close()
            self._viewer_renderer = None
