"""Headless RGB frames of Fetch states (for VLM keyframes, videos and figures).

Uses ``mujoco.Renderer`` on a host copy of the state; set ``MUJOCO_GL=egl`` (default here when
unset) or ``osmesa`` for headless machines. The goal marker is placed exactly as gymnasium's
``_render_callback`` does, and the default view is gymnasium's ``DEFAULT_CAMERA_CONFIG``.
"""

from __future__ import annotations

import copy
import os
from typing import Any

import jax
import mujoco
import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")

# gymnasium_robotics.envs.fetch.fetch_env.DEFAULT_CAMERA_CONFIG
DEFAULT_CAMERA = {"distance": 2.5, "azimuth": 132.0, "elevation": -14.0, "lookat": (1.3, 0.75, 0.55)}
# A closer view of the table, better for 224-px VLM keyframes than gymnasium's wide default.
TABLE_CAMERA = {"distance": 1.2, "azimuth": 150.0, "elevation": -30.0, "lookat": (1.3, 0.75, 0.45)}
CAMERAS: dict[str, dict[str, Any]] = {"default": DEFAULT_CAMERA, "table": TABLE_CAMERA}


def take(tree: Any, index: int | tuple[int, ...]) -> Any:
    """One element of a batched pytree (e.g. env ``i`` of a vmapped State)."""
    return jax.tree.map(lambda x: x[index], tree)


class Renderer:
    """Reusable renderer for one env (one GL context; reuse it across frames)."""

    def __init__(self, env, width: int = 224, height: int = 224):
        self.env = env
        # A private model copy: the goal marker is a model edit (site_pos), and the env's model
        # must stay untouched.
        self.model = copy.copy(env.model)
        self.model.vis.global_.offwidth = max(self.model.vis.global_.offwidth, width)
        self.model.vis.global_.offheight = max(self.model.vis.global_.offheight, height)
        self.width, self.height = width, height
        self._renderer = mujoco.Renderer(self.model, height, width)
        self._target_site = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_SITE, "target0")

    def _camera(self, camera: str | dict[str, Any]) -> mujoco.MjvCamera | str:
        if isinstance(camera, str) and camera not in CAMERAS:
            if mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, camera) < 0:
                raise ValueError(f"unknown camera {camera!r}; valid: {', '.join(CAMERAS)} or a model camera")
            return camera
        cfg = CAMERAS[camera] if isinstance(camera, str) else camera
        cam = mujoco.MjvCamera()
        cam.type = mujoco.mjtCamera.mjCAMERA_FREE
        cam.distance, cam.azimuth, cam.elevation = cfg["distance"], cfg["azimuth"], cfg["elevation"]
        cam.lookat[:] = cfg["lookat"]
        return cam

    def render(self, state: Any, camera: str | dict[str, Any] = "table") -> np.ndarray:
        """RGB uint8 [height, width, 3] of one (unbatched) env State."""
        physics, goal = jax.device_get((state.physics, state.obs["desired_goal"]))
        data = self.env.physics.to_mjdata(physics)
        # gymnasium's _render_callback: target0 follows the goal, offset by site 0's displacement.
        # The offset comes from the env's untouched model: this renderer's copy holds the
        # previous frame's target position.
        sites_offset = data.site_xpos - self.env.model.site_pos
        self.model.site_pos[self._target_site] = np.asarray(goal, np.float64) - sites_offset[0]
        mujoco.mj_forward(self.model, data)
        self._renderer.update_scene(data, camera=self._camera(camera))
        return self._renderer.render().copy()

    def close(self) -> None:
        self._renderer.close()


def render(
    env, state: Any, camera: str | dict[str, Any] = "table", width: int = 224, height: int = 224
) -> np.ndarray:
    """One-off convenience: RGB uint8 frame of one env State (builds a throwaway renderer)."""
    r = Renderer(env, width, height)
    try:
        return r.render(state, camera)
    finally:
        r.close()
