"""Offscreen RGB, depth and instance-mask rendering of a compiled scene (EGL / OSMesa on a CPU)."""
from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from defcorn_env.conventions import extrinsics_from_mujoco, intrinsics_from_fovy


@dataclass(frozen=True)
class RenderedViews:
    """What the cameras saw. ``depth`` and ``masks`` are None unless asked for."""

    rgb: np.ndarray  # (V, H, W, 3) uint8
    intrinsics: np.ndarray  # (V, 4) float32
    extrinsics: np.ndarray  # (V, 4, 4) float32, camera-to-world, OpenCV axes
    depth: np.ndarray | None = None  # (V, H, W) float32, metres along the optical axis
    masks: np.ndarray | None = None  # (V, H, W) int32, 0 background, k = object k


class _BorrowedContextRenderer(mujoco.Renderer):
    """A ``mujoco.Renderer`` that draws in a GL context it is lent (and does not free). Same drawing and
    read-back code as ``mujoco.Renderer``; its __init__ minus the GLContext (mujoco 3.x-4.x attributes)."""

    def __init__(self, model: mujoco.MjModel, height: int, width: int, gl_context) -> None:
        self._gl_context, self._mjr_context = None, None
        self._width, self._height, self._model = width, height, model
        self._scene = mujoco.MjvScene(model=model, maxgeom=model.ngeom + 100)  # Renderer's 10,000: +5 ms
        self._scene_option = mujoco.MjvOption()
        self._rect = mujoco.MjrRect(0, 0, width, height)
        gl_context.make_current()
        self._gl_context = gl_context
        self._mjr_context = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150.value)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN.value, self._mjr_context)
        self._mjr_context.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR
        self._depth_rendering = self._segmentation_rendering = False

    def close(self) -> None:
        if self._mjr_context is not None:
            self._gl_context.make_current()
            self._mjr_context.free()
        self._mjr_context = self._gl_context = None


class SceneRenderer:
    """Renders named cameras of ``model``; ``geom_instance`` (ngeom,) maps geom ids to instance ids.

    Shadows and reflections are off by default: they are most of the CPU render cost and the
    estimator does not need them (specular highlights still tell shiny from matte).
    ``gl_context``: draw in this (borrowed, not freed) GL context instead of creating one; a process
    rendering many scenes keeps one context and pays only for the MjrContext of each model.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        height: int,
        width: int,
        geom_instance: np.ndarray | None = None,
        shadows: bool = False,
        reflections: bool = False,
        gl_context: "mujoco.GLContext | None" = None,
    ):
        if height > model.vis.global_.offheight or width > model.vis.global_.offwidth:
            raise ValueError(
                f"{height}x{width} exceeds the model's offscreen buffer "
                f"{model.vis.global_.offheight}x{model.vis.global_.offwidth}"
            )
        self.model = model
        self.height, self.width = height, width
        try:
            self._renderer = (mujoco.Renderer(model, height, width) if gl_context is None
                              else _BorrowedContextRenderer(model, height, width, gl_context))
        except mujoco.FatalError as err:
            raise RuntimeError(
                "MuJoCo found no OpenGL context. Offscreen rendering needs MUJOCO_GL=egl (or osmesa) "
                "in the environment before mujoco is first imported: export MUJOCO_GL=egl, or import "
                "defcorn_env before mujoco / mink."
            ) from err
        self._flags = {mujoco.mjtRndFlag.mjRND_SHADOW: shadows, mujoco.mjtRndFlag.mjRND_REFLECTION: reflections}
        self._geom_instance = (
            np.zeros(model.ngeom, np.int32) if geom_instance is None else np.asarray(geom_instance, np.int32)
        )

    def camera_parameters(self, data: mujoco.MjData, cameras: list[str]) -> tuple[np.ndarray, np.ndarray]:
        """Intrinsics (V, 4) and camera-to-world extrinsics (V, 4, 4) at the current ``data``."""
        ids = [self.model.camera(name).id for name in cameras]
        intrinsics = np.stack([intrinsics_from_fovy(self.model.cam_fovy[i], self.height, self.width) for i in ids])
        extrinsics = np.stack([extrinsics_from_mujoco(data.cam_xpos[i], data.cam_xmat[i]) for i in ids])
        return intrinsics.astype(np.float32), extrinsics.astype(np.float32)

    def _render_all(self, data: mujoco.MjData, cameras: list[str]) -> np.ndarray:
        frames = []
        for name in cameras:
            self._renderer.update_scene(data, camera=name)
            for flag, value in self._flags.items():
                self._renderer.scene.flags[flag] = value
            frames.append(self._renderer.render().copy())
        return np.stack(frames)

    def render(
        self, data: mujoco.MjData, cameras: list[str], depth: bool = False, masks: bool = False
    ) -> RenderedViews:
        """Render every camera in ``cameras`` (names) at the current ``data``."""
        rgb = self._render_all(data, cameras)
        depth_maps = instance_masks = None
        if depth:
            self._renderer.enable_depth_rendering()
            depth_maps = self._render_all(data, cameras).astype(np.float32)
            self._renderer.disable_depth_rendering()
        if masks:
            self._renderer.enable_segmentation_rendering()
            seg = self._render_all(data, cameras)
            self._renderer.disable_segmentation_rendering()
            ids, types = seg[..., 0], seg[..., 1]
            is_geom = (types == int(mujoco.mjtObj.mjOBJ_GEOM)) & (ids >= 0)  # an int: comparing with the enum is 3000x slower
            instance_masks = np.where(is_geom, self._geom_instance[np.clip(ids, 0, None)], 0).astype(np.int32)
        intrinsics, extrinsics = self.camera_parameters(data, cameras)
        return RenderedViews(rgb, intrinsics, extrinsics, depth_maps, instance_masks)

    def close(self) -> None:
        self._renderer.close()
