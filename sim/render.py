"""Offscreen MuJoCo rendering: an MjModel and a qpos in, RGB images out.

Used by the sim camera service (services/camera) and by anything else that wants pictures of a world, e.g.
evaluation videos. EGL is the default backend because it works headless without extra packages; OSMesa
works too (MUJOCO_GL=osmesa, needs libosmesa6). Shadows and multisampling are switched off on the model
before the renderer is created: on a CPU renderer they multiply a frame's cost many times over, which a
100 Hz camera cannot afford.

A Renderer owns a GL context, so it must be created and used from one thread.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402  (MUJOCO_GL must be set before the import)
import numpy as np  # noqa: E402


def _ensure_headless_gl() -> None:
    """Use EGL even if mujoco was imported (by other code) before MUJOCO_GL was set.

    mujoco picks its GL backend when first imported; code that imports sim.world before this module would
    otherwise get GLFW, which needs an X display. The Renderer looks the context class up when it is created,
    so swapping it here is enough. An explicit MUJOCO_GL other than egl is respected."""
    if os.environ.get("MUJOCO_GL", "").lower() != "egl":
        return
    from mujoco.rendering.classic import gl_context

    current = getattr(gl_context, "GLContext", None)
    if current is not None and "egl" in getattr(current, "__module__", ""):
        return
    from mujoco.egl import GLContext

    gl_context.GLContext = GLContext


_ensure_headless_gl()


def camera_names(model: mujoco.MjModel) -> list[str]:
    """Names of the cameras defined in the model, in id order."""
    return [
        mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_CAMERA, i) or f"camera{i}" for i in range(model.ncam)
    ]


def make_fast(model: mujoco.MjModel, width: int, height: int, *, exact: bool = True) -> None:
    """Turn off shadows and MSAA and size the offscreen buffer to exactly width x height (exact=False: at
    least that, keeping a larger one the model asks for).

    Why exact: on a software rasterizer a frame costs with the whole buffer, not only the viewport drawn and
    read; at the evaluation's 128x224 a buffer of that size makes an image about a quarter cheaper than the
    model's 640x360, with the same pixels (`biact bench render`). Each renderer's GL context reads the size
    once, when it is made, so renderers of other sizes on the same model keep theirs. This edits visual
    settings only, never physics, so the model stays identical for simulation purposes."""
    model.vis.quality.shadowsize = 0
    model.vis.quality.offsamples = 0
    gl = model.vis.global_
    gl.offwidth = int(width) if exact else max(int(gl.offwidth), int(width))
    gl.offheight = int(height) if exact else max(int(gl.offheight), int(height))


class SceneRenderer:
    """Renders named cameras of one model from qpos vectors.

    Only kinematics are recomputed per frame (mj_kinematics + mj_camlight), not contacts or dynamics: a
    picture needs body and camera poses, nothing else, and this keeps the render path cheap.
    """

    def __init__(self, model: mujoco.MjModel, width: int = 640, height: int = 360, *,
                 exact_buffer: bool = True) -> None:
        """exact_buffer=False keeps an offscreen buffer larger than the image (make_fast; for comparison)."""
        make_fast(model, width, height, exact=exact_buffer)
        self.model = model
        self.width, self.height = int(width), int(height)
        self.data = mujoco.MjData(model)
        self._renderer = mujoco.Renderer(model, height=self.height, width=self.width)
        self._ids = {name: i for i, name in enumerate(camera_names(model))}

    @property
    def cameras(self) -> list[str]:
        return list(self._ids)

    def set_state(self, qpos: np.ndarray) -> None:
        """Pose the world. qpos must have the model's nq entries."""
        qpos = np.asarray(qpos, dtype=np.float64)
        if qpos.shape != (self.model.nq,):
            raise ValueError(f"qpos has shape {qpos.shape}, the model needs ({self.model.nq},)")
        self.data.qpos[:] = qpos
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_camlight(self.model, self.data)

    def render(self, camera: str | int, out: np.ndarray | None = None) -> np.ndarray:
        """RGB uint8 [H, W, 3] of one camera for the pose set last. `camera` is a name or -1 (free camera)."""
        cam_id = camera if isinstance(camera, int) else self._ids.get(camera)
        if cam_id is None:
            raise KeyError(f"camera '{camera}' is not in the model (it has {sorted(self._ids)})")
        self._renderer.update_scene(self.data, camera=cam_id)
        return self._renderer.render(out=out)

    def close(self) -> None:
        self._renderer.close()

    def __enter__(self) -> SceneRenderer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
