"""Keyframes of a failed episode: which steps, how they are rendered, and their PNG bytes + hashes.

K = 5 evenly spaced frames by default (paper, Table 2). The frame index -> env step mapping
travels with every query and result (``Keyframes.steps``), so a localiser's "frame 2" is always
read back as the right timestep.

Rendering uses :class:`envs.render.Renderer` with three deliberate adjustments, all confined to
the renderer's private model copy (the env's model is never touched):

* **recolouring** (``KeyframeConfig.recolour``, default on): the paper's task sentences speak of a
  *red* cube/puck and a *green* target, but gymnasium's Fetch assets draw a dark-grey object and a
  red target sphere. Telling a VLM "push the red cube to the green target" over frames with a red
  target would invert the scene, so the object is painted red and the target green, as in the
  paper's Fig. 2. The mocap body's translucent 2 m crosshair lines (a debugging aid in the
  gymnasium XML) are hidden too.
* **per-task VLM cameras**: a higher three-quarter view per task in which the object, the gripper
  and the target are all visible at 224 px (Slide's long table needs a wider one).
* **target-marker reset**: ``Renderer.render`` computes the target's site offset from its own
  (already edited) ``site_pos``, so from the second frame on the marker drifts; resetting
  ``site_pos`` to the env model's before each frame keeps it on the goal. (Reported upstream.)

Renderers hold a GL context, which is bound to the thread that created it; one renderer per
(thread, task) is created lazily, so worker threads may render concurrently.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import threading
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from mjx_vcf.vlm.core.types import EpisodeRecord, canonical_task

MIN_SIZE = 224
"""Smallest keyframe edge accepted: below this VLM vision encoders lose the 5 cm detail."""

VLM_CAMERAS: dict[str, dict[str, Any]] = {
    "FetchPush": {"distance": 1.1, "azimuth": 135.0, "elevation": -45.0, "lookat": (1.3, 0.75, 0.42)},
    "FetchPickAndPlace": {"distance": 1.3, "azimuth": 135.0, "elevation": -35.0, "lookat": (1.3, 0.75, 0.55)},
    "FetchSlide": {"distance": 1.7, "azimuth": 155.0, "elevation": -45.0, "lookat": (1.55, 0.75, 0.42)},
    "FetchReach": {"distance": 1.2, "azimuth": 135.0, "elevation": -35.0, "lookat": (1.3, 0.75, 0.55)},
}
"""Default free cameras per task (MuJoCo ``MjvCamera`` distance/azimuth/elevation/lookat)."""

OBJECT_RGBA = (0.85, 0.08, 0.08, 1.0)
TARGET_RGBA = (0.05, 0.85, 0.05, 1.0)


@dataclasses.dataclass(frozen=True)
class KeyframeConfig:
    """How keyframes are chosen and drawn."""

    num_keyframes: int = 5
    """K, the number of frames sent per query (paper: 5)."""
    width: int = 224
    """Frame width in pixels (>= 224)."""
    height: int = 224
    """Frame height in pixels (>= 224)."""
    camera: str | Mapping[str, Any] | None = None
    """A ``envs.render`` camera name or free-camera dict; None picks :data:`VLM_CAMERAS` per task."""
    recolour: bool = True
    """Paint the object red and the target green so the paper's task sentences are true."""
    include_fork_frame: bool = True
    """For proposals from step t: make t a keyframe (replacing the nearest even one), so the
    model sees the state it is asked to continue from."""

    def __post_init__(self) -> None:
        if self.num_keyframes < 2:
            raise ValueError("num_keyframes must be >= 2")
        if min(self.width, self.height) < MIN_SIZE:
            raise ValueError(
                f"keyframes must be at least {MIN_SIZE}x{MIN_SIZE}; got {self.width}x{self.height}"
            )


def even_steps(T: int, K: int) -> tuple[int, ...]:
    """K evenly spaced env steps over 0..T, first and last included (T=50, K=5: 0, 12, 25, 38, 50)."""
    if K > T + 1:
        raise ValueError(f"cannot pick {K} distinct keyframes from {T + 1} steps")
    return tuple(int(s) for s in np.round(np.linspace(0, T, K)).astype(int))


def steps_including(steps: Sequence[int], t: int) -> tuple[int, ...]:
    """``steps`` with the one nearest to ``t`` replaced by ``t`` (unchanged if ``t`` is present)."""
    steps = list(steps)
    if t in steps:
        return tuple(steps)
    nearest = int(np.argmin([abs(s - t) for s in steps]))
    steps[nearest] = int(t)
    return tuple(sorted(steps))


def nearest_frame(steps: Sequence[int], t: int) -> int:
    """Index of the keyframe closest to env step ``t`` (ties: the earlier frame)."""
    return int(np.argmin([abs(s - t) for s in steps]))


def encode_png(frame: np.ndarray) -> bytes:
    """Deterministic PNG bytes of an RGB uint8 frame."""
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(frame, np.uint8), "RGB").save(buf, format="PNG", compress_level=6)
    return buf.getvalue()


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


@dataclasses.dataclass(frozen=True, eq=False)
class Keyframes:
    """The frames of one query, in order, with their env steps and content hashes."""

    steps: tuple[int, ...]
    """Env step of frame i."""
    pngs: tuple[bytes, ...]
    """PNG bytes of frame i."""
    hashes: tuple[str, ...]
    """sha256 of each PNG (cache and cassette keys)."""
    width: int
    height: int

    @classmethod
    def from_frames(cls, steps: Sequence[int], frames: Sequence[np.ndarray]) -> Keyframes:
        pngs = tuple(encode_png(f) for f in frames)
        h, w = np.asarray(frames[0]).shape[:2]
        return cls(tuple(int(s) for s in steps), pngs, tuple(sha256_bytes(p) for p in pngs), int(w), int(h))

    def save(self, directory: str | Path, prefix: str) -> list[Path]:
        """Write ``<prefix>_k<i>_t<step>.png`` files (what the probe keeps of every query)."""
        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        paths = []
        for i, (s, png) in enumerate(zip(self.steps, self.pngs, strict=True)):
            p = d / f"{prefix}_k{i}_t{s:02d}.png"
            p.write_bytes(png)
            paths.append(p)
        return paths


class MissingFrameError(LookupError):
    """A keyframe step has neither a pre-rendered frame nor a state to render."""


def _default_env(task: str) -> Any:
    import envs

    return envs.make(task, backend="mujoco")


class KeyframeRenderer:
    """Turns an :class:`EpisodeRecord` into :class:`Keyframes` (pre-rendered frames or states).

    ``env_for`` maps a task name to the env whose ``State`` pytrees the records carry (their
    physics layout is backend-specific); by default a C-MuJoCo env is built per task, which fits
    records from the mujoco backend. Pass the trainer's env for MJX states.
    """

    def __init__(
        self,
        config: KeyframeConfig = KeyframeConfig(),
        env_for: Mapping[str, Any] | Callable[[str], Any] | None = None,
    ):
        self.config = config
        self._env_for = env_for
        self._envs: dict[str, Any] = {}
        self._env_lock = threading.Lock()
        self._local = threading.local()

    def env(self, task: str) -> Any:
        task = canonical_task(task)
        with self._env_lock:
            if task not in self._envs:
                src = self._env_for
                if src is None:
                    self._envs[task] = _default_env(task)
                elif isinstance(src, Mapping):
                    if task not in src:
                        raise MissingFrameError(f"no env given for task {task}")
                    self._envs[task] = src[task]
                else:
                    self._envs[task] = src(task)
            return self._envs[task]

    def _renderer(self, task: str) -> Any:
        cache: dict[str, Any] = self._local.__dict__.setdefault("renderers", {})
        if task not in cache:
            from envs.render import Renderer

            r = Renderer(self.env(task), self.config.width, self.config.height)
            if self.config.recolour:
                _recolour(r.model)
            cache[task] = r
        return cache[task]

    def render_state(self, task: str, state: Any) -> np.ndarray:
        task = canonical_task(task)
        r = self._renderer(task)
        r.model.site_pos[:] = self.env(task).model.site_pos  # see module docstring: marker drift
        camera = self.config.camera if self.config.camera is not None else VLM_CAMERAS[task]
        return r.render(state, camera=camera)

    def frame(self, record: EpisodeRecord, step: int) -> np.ndarray:
        if record.frames is not None and step in record.frames:
            f = np.asarray(record.frames[step])
            if f.dtype != np.uint8 or f.ndim != 3 or f.shape[2] != 3 or min(f.shape[:2]) < MIN_SIZE:
                raise ValueError(
                    f"frame for step {step} must be RGB uint8 >= {MIN_SIZE}px; got {f.shape} {f.dtype}"
                )
            return f
        if record.states is not None and step in record.states:
            return self.render_state(record.task, record.states[step])
        raise MissingFrameError(f"episode {record.episode_id}: no frame or state for keyframe step {step}")

    def steps_for(self, record: EpisodeRecord, fork_step: int | None = None) -> tuple[int, ...]:
        steps = even_steps(record.T, self.config.num_keyframes)
        if fork_step is not None and self.config.include_fork_frame:
            steps = steps_including(steps, int(np.clip(fork_step, 0, record.T)))
        return steps

    def keyframes(self, record: EpisodeRecord, steps: Sequence[int]) -> Keyframes:
        return Keyframes.from_frames(steps, [self.frame(record, s) for s in steps])

    def close(self) -> None:
        """Release the calling thread's GL contexts."""
        for r in self._local.__dict__.pop("renderers", {}).values():
            r.close()


def _recolour(model: Any) -> None:
    """Red object, green target, hidden mocap crosshair, on a renderer's private model copy."""
    import mujoco

    mocap = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "robot0:mocap")
    if mocap >= 0:  # gymnasium's translucent 2 m green crosshair: not part of the scene
        model.geom_rgba[model.geom_bodyid == mocap, 3] = 0.0

    site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "target0")
    if site >= 0:
        model.site_rgba[site] = TARGET_RGBA
    body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "object0")
    if body >= 0:
        geoms = np.flatnonzero(model.geom_bodyid == body)
        model.geom_matid[geoms] = -1
        model.geom_rgba[geoms] = OBJECT_RGBA
        obj_site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "object0")
        if obj_site >= 0:
            model.site_rgba[obj_site] = OBJECT_RGBA
