"""Offscreen depth and RGB images of a compiled scene, with one GL context per image size per process.

`mujoco.Renderer` opens a new GL context for every model, and with software GL (EGL or OSMesa on a CPU
machine) the first MuJoCo render context in a fresh GL context costs 50-150 ms: more than all the
renders of an episode together. Every reset compiles a new model (the cloth differs), so this module
keeps the GL contexts and makes only the model's render context (meshes, textures) per scene. The images
are those `mujoco.Renderer` gives, bit for bit (tests/test_camera.py).
"""
from __future__ import annotations

import functools

import numpy as np


@functools.lru_cache(maxsize=None)
def _gl_context(width: int, height: int):
    """The process's offscreen GL context for this image size (made on first use, kept until exit)."""
    from mujoco.rendering.classic.gl_context import GLContext
    return GLContext(width, height)


class Renderer:
    """Renders one model's scenes at one image size."""

    def __init__(self, model, width: int, height: int):
        import mujoco

        self._model = model
        self._context = _gl_context(width, height)
        self._context.make_current()
        # The smallest font: nothing is written on these images, and fonts are part of the context's cost.
        self._render_context = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_50.value)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN.value, self._render_context)
        self._render_context.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR
        # Room for every geom twice over (decorations included) instead of mujoco.Renderer's 10,000,
        # whose allocation alone took 15-30 ms per scene.
        self._scene = mujoco.MjvScene(model, maxgeom=2 * model.ngeom + 200)
        self._rect = mujoco.MjrRect(0, 0, width, height)
        self._shape = (height, width)

    def _draw(self, data, camera: str, option, flat_colours: bool) -> None:
        import mujoco

        camera_id = mujoco.mj_name2id(self._model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        if camera_id < 0:
            raise ValueError(f"the scene has no camera {camera!r}")
        view = mujoco.MjvCamera()
        view.type, view.fixedcamid = mujoco.mjtCamera.mjCAMERA_FIXED, camera_id
        mujoco.mjv_updateScene(self._model, data, option, None, view, mujoco.mjtCatBit.mjCAT_ALL, self._scene)
        # For depth the colours are never read: flat identifier colours skip lighting.
        self._scene.flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = flat_colours
        self._scene.flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = flat_colours
        self._context.make_current()
        mujoco.mjr_render(self._rect, self._scene, self._render_context)

    def depth(self, data, camera: str, option) -> np.ndarray:
        """(H, W) float32 distance along the optical axis, metres (a perspective camera)."""
        import mujoco

        self._draw(data, camera, option, flat_colours=True)
        buffer = np.empty(self._shape, dtype=np.float32)
        mujoco.mjr_readPixels(None, buffer, self._rect, self._render_context)
        # The depth buffer holds a value in [0, 1] per pixel, hyperbolic in distance between the clip planes
        # (znear, zfar: fractions of the model's extent); undo the projection in the buffer's precision.
        extent = self._model.stat.extent
        near, far = np.float32(self._model.vis.map.znear * extent), np.float32(self._model.vis.map.zfar * extent)
        scale = np.float32(-0.5) * (-(np.float32(2) * far * near) / (far - near))
        offset = np.float32(-0.5) * (-(far + near) / (far - near)) - np.float32(0.5)
        metres = scale / (buffer.astype(np.float64) + offset)
        return np.ascontiguousarray(np.flipud(metres.astype(np.float32)))   # OpenGL's first row is the image's last

    def rgb(self, data, camera: str, option) -> np.ndarray:
        """(H, W, 3) uint8."""
        import mujoco

        self._draw(data, camera, option, flat_colours=False)
        buffer = np.empty((*self._shape, 3), dtype=np.uint8)
        mujoco.mjr_readPixels(buffer, None, self._rect, self._render_context)
        return np.ascontiguousarray(np.flipud(buffer))

    def close(self) -> None:
        """Frees the model's render context; the GL context stays for the next scene."""
        if self._render_context is not None:
            self._context.make_current()
            self._render_context.free()
            self._render_context = None
