"""Render a policy episode to a GIF (Pillow) or MP4 (imageio + ffmpeg, if installed)."""

from __future__ import annotations

import importlib.util
import os
from typing import Any

import jax
import mujoco
import numpy as np

from envs.render import CAMERAS, Renderer, take
from mjx_vcf.learner import sac

VIDEO_FORMATS = (".gif", ".mp4")


def video_problem(path: str) -> str | None:
    """Why ``path`` cannot be written by :func:`save_video` (checked before any rendering), or None."""
    ext = os.path.splitext(path)[1].lower()
    if ext not in VIDEO_FORMATS:
        return f"unsupported video format {ext or '(none)'!r} for {path!r}: use .gif or .mp4"
    if ext == ".mp4" and importlib.util.find_spec("imageio") is None:
        return "MP4 output needs imageio and imageio-ffmpeg; use a .gif path instead"
    return None


def camera_names(env: Any) -> list[str]:
    """Cameras :class:`envs.render.Renderer` accepts for ``env``: the named views and the model's own."""
    model = env.model
    own = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(model.ncam)]
    return [*CAMERAS, *(n for n in own if n)]


def save_video(frames: list[np.ndarray], path: str, fps: int = 25) -> str:
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    if path.lower().endswith(".gif"):
        from PIL import Image

        images = [Image.fromarray(f) for f in frames]
        images[0].save(path, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)
        return path
    if path.lower().endswith(".mp4"):
        try:
            import imageio.v2 as imageio
        except ImportError as e:
            raise RuntimeError("MP4 output needs imageio and imageio-ffmpeg; use a .gif path instead") from e
        imageio.mimsave(path, frames, fps=fps)
        return path
    raise ValueError(f"unsupported video format for {path!r}: use .gif or .mp4")


def render_policy_episode(
    group: Any,
    states: Any,
    seed_index: int,
    path: str,
    episode_seed: int = 0,
    camera: str = "table",
    size: int = 320,
) -> dict[str, Any]:
    """Roll the deterministic policy of one seed for one episode and write every frame (``group``:
    the run's :class:`~mjx_vcf.program.group.Group`, ``states`` its seed-stacked states)."""
    env = group.env
    seed_state = take(states, seed_index)
    step = jax.jit(env.step)

    @jax.jit
    def act(s, obs):
        x = group.inputs(s, obs["observation"], obs["desired_goal"])
        return sac.policy_action(group.nets, s.sac.actor_params, x, None)

    state = jax.jit(env.reset)(jax.random.PRNGKey(episode_seed))
    renderer = Renderer(env, size, size)
    frames = [renderer.render(state, camera)]
    total_reward = 0.0
    for _ in range(env.max_episode_steps):
        state = step(state, act(seed_state, state.obs))
        total_reward += float(state.reward)
        frames.append(renderer.render(state, camera))
    renderer.close()
    save_video(frames, path)
    return {
        "video": path,
        "frames": len(frames),
        "success": bool(float(state.info["is_success"]) > 0.5),
        "return": total_reward,
        "final_distance": float(
            np.linalg.norm(np.asarray(state.obs["achieved_goal"] - state.obs["desired_goal"]))
        ),
    }
