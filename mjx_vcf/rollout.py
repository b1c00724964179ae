"""Render a policy episode to a GIF (Pillow) or MP4 (imageio + ffmpeg, if installed)."""

from __future__ import annotations

import os
from typing import Any

import jax
import numpy as np

from envs.render import Renderer, take
from mjx_vcf import sac


def save_video(frames: list[np.ndarray], path: str, fps: int = 25) -> str:
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    if path.endswith(".gif"):
        from PIL import Image

        images = [Image.fromarray(f) for f in frames]
        images[0].save(path, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)
        return path
    if path.endswith(".mp4"):
        try:
            import imageio.v2 as imageio
        except ImportError as e:
            raise RuntimeError("MP4 output needs imageio and imageio-ffmpeg; use a .gif path instead") from e
        imageio.mimsave(path, frames, fps=fps)
        return path
    raise ValueError(f"unsupported video format for {path!r}: use .gif or .mp4")


def render_policy_episode(
    program: Any,
    states: Any,
    seed_index: int,
    path: str,
    episode_seed: int = 0,
    camera: str = "table",
    size: int = 320,
) -> dict[str, Any]:
    """Roll the deterministic policy of one seed for one episode and write every frame."""
    env = program.env
    seed_state = take(states, seed_index)
    step = jax.jit(env.step)

    @jax.jit
    def act(s, obs):
        x = program._inputs(s, obs["observation"], obs["desired_goal"])
        return sac.policy_action(program.nets, s.sac.actor_params, x, None)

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
