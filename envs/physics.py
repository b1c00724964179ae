"""The physics backends behind the Fetch env API: MJX's JAX implementation (``mjx``), MJX's MuJoCo
Warp implementation (``warp``, NVIDIA Warp kernels called from the same jitted program) and C
MuJoCo (``mujoco``, a host callback).

All implement the six operations of :class:`Physics`, so obs, reward, goal sampling and reset
logic live once in :mod:`envs.base`:

* ``reset(object_xy)`` — gymnasium's ``_reset_sim``: ``mj_resetData``, the env-setup snapshot's
  time/qpos/qvel, the object's xy, a forward pass;
* ``step(physics, action)`` — ``_set_action`` + ``n_substeps`` ``mj_step`` + ``_step_callback``;
* ``snapshot(physics)`` / ``restore(snapshot)`` — a compact, storable fork point and the physics
  (and sensors) continuing from it (the verifier's forks);
* ``to_mjdata(physics)`` / ``from_mjdata(data)`` — the crossing to and from a C ``MjData``
  (rendering, gymnasium parity);
* ``reset``, ``step`` and ``restore`` return ``(physics, Sensors)``, where :class:`Sensors` are the raw quantities gymnasium's
  ``generate_mujoco_observations`` reads, taken from the data in the same (sometimes stale) state
  gymnasium reads them in: after ``mj_step`` the kinematics are those computed at the start of the
  last substep, and only the block-gripper callback refreshes them with a forward pass.

Why a host backend beside the device ones: on a 2-core CPU MJX costs ~12-20 ms per ``mj_step`` (the
step is ~1,170 fused ops, overhead-bound), C MuJoCo ~18 us. MJX is for the GPU, C MuJoCo for CPU
work and for parity against gymnasium: run on the ``original`` model it reproduces gymnasium's
trajectories to the bit, because its physics state crosses into JAX as the raw bits of the float64
``mjSTATE_INTEGRATION`` vector (a uint32 array), never rounded to float32. Its host callbacks split
the batch over a persistent pool of native threads (``EnvConfig.threads``), one MjData per chunk;
MuJoCo releases the GIL inside ``mj_step``, so a batch steps on every core, with results independent
of the split.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import importlib.util
import os
import queue
from collections.abc import Callable, Iterator
from typing import Any, Protocol

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

from envs.model import ModelIndex, Snapshot
from envs.tasks import ACTION_POS_SCALE, TaskSpec

# MJX's Warp FFI graph capture modes (warp's JaxCallableGraphMode, lower-cased).
WARP_GRAPH_MODES: tuple[str, ...] = ("none", "jax", "warp", "warp_staged", "warp_staged_ex")

# The fixed end-effector orientation gymnasium adds to the gripper quaternion every step.
_ROT_CTRL = (1.0, 0.0, 1.0, 0.0)


@struct.dataclass
class Sensors:
    """What gymnasium's Fetch reads off MjData to build an observation (world frame, unscaled)."""

    grip_pos: jax.Array  # [3] site robot0:grip xpos
    grip_velp: jax.Array  # [3] jacp(grip) @ qvel
    object_pos: jax.Array  # [3] site object0 xpos (zeros for Reach)
    object_xmat: jax.Array  # [3, 3] site object0 xmat (identity for Reach)
    object_velp: jax.Array  # [3] jacp(object0) @ qvel
    object_velr: jax.Array  # [3] jacr(object0) @ qvel
    finger_qpos: jax.Array  # [2] the last two robot joints' qpos (r, l fingers)
    finger_qvel: jax.Array  # [2]


def fetch_control(xp: Any, action, gripper_xpos, gripper_xquat, actuator_qpos, block_gripper: bool):
    """gymnasium's ``_set_action`` + ``ctrl_set_action`` + ``mocap_set_action`` for one env.

    Written once over an array module (``numpy`` on the host, ``jax.numpy`` on device) so both
    backends apply literally the same arithmetic. ``action`` is already clipped to [-1, 1].
    ``actuator_qpos`` [nu] is the qpos of each actuator's joint (PickAndPlace's two finger
    position actuators, in actuator order; empty for the other tasks).
    Returns (mocap_pos [3], mocap_quat [4] (unnormalised, as gymnasium leaves it), ctrl [nu]).
    """
    pos_ctrl = action[:3] * xp.asarray(ACTION_POS_SCALE, dtype=action.dtype)
    nu = actuator_qpos.shape[0]
    gripper_ctrl = xp.stack([action[3]] * nu) if nu else xp.zeros((0,), action.dtype)
    if block_gripper:
        gripper_ctrl = xp.zeros_like(gripper_ctrl)
    mocap_pos = gripper_xpos + pos_ctrl
    mocap_quat = gripper_xquat + xp.asarray(_ROT_CTRL, dtype=gripper_xquat.dtype)
    ctrl = actuator_qpos + gripper_ctrl  # position actuators: target relative to current qpos
    return mocap_pos, mocap_quat, ctrl


class Physics(Protocol):
    """A physics backend; ``physics`` values are pytrees that jit/vmap/scan."""

    name: str

    def reset(self, object_xy: jax.Array) -> tuple[Any, Sensors]: ...

    def step(self, physics: Any, action: jax.Array) -> tuple[Any, Sensors]: ...

    def snapshot(self, physics: Any) -> Any: ...

    def restore(self, snapshot: Any) -> tuple[Any, Sensors]: ...

    def to_mjdata(self, physics: Any) -> mujoco.MjData: ...

    def from_mjdata(self, data: mujoco.MjData) -> Any: ...


def host_sensors(
    model: mujoco.MjModel, index: ModelIndex, has_object: bool, data: mujoco.MjData
) -> tuple[np.ndarray, ...]:
    """The :class:`Sensors` fields read off a C MjData, in float64, in field order."""
    jacp = np.zeros((3, model.nv))
    jacr = np.zeros((3, model.nv))
    mujoco.mj_jacSite(model, data, jacp, None, index.grip_site)
    grip_velp = jacp @ data.qvel
    if has_object:
        mujoco.mj_jacSite(model, data, jacp, jacr, index.object_site)
        obj = (
            data.site_xpos[index.object_site].copy(),
            data.site_xmat[index.object_site].reshape(3, 3).copy(),
            jacp @ data.qvel,
            jacr @ data.qvel,
        )
    else:
        obj = (np.zeros(3), np.eye(3), np.zeros(3), np.zeros(3))
    f, fd = list(index.finger_qpos_adr), list(index.finger_dof_adr)
    return (
        data.site_xpos[index.grip_site].copy(),
        grip_velp,
        *obj,
        data.qpos[f].copy(),
        data.qvel[fd].copy(),
    )


# --------------------------------------------------------------------------------------------
# MJX backend
# --------------------------------------------------------------------------------------------


class MjxPhysics:
    """MJX on device. ``physics`` is an ``mjx.Data``."""

    name = "mjx"

    def __init__(self, model: mujoco.MjModel, task: TaskSpec, index: ModelIndex, snapshot: Snapshot):
        from mujoco import mjx

        self._bind(model, task, index, snapshot)
        self.mx = mjx.put_model(model)
        # mj_resetData's defaults, built once on the host; reset() only overwrites a few fields.
        self._reset_template = mjx.make_data(self.mx)

    def _bind(self, model: mujoco.MjModel, task: TaskSpec, index: ModelIndex, snapshot: Snapshot) -> None:
        """What both MJX implementations keep of the model: it, the task, the ids and addresses."""
        from mujoco import mjx

        self._mjx = mjx
        self.model = model
        self.task = task
        self.index = index
        self.setup = snapshot
        self._fingers = np.asarray(index.finger_qpos_adr)
        self._finger_dofs = np.asarray(index.finger_dof_adr)
        self._actuator_qpos = np.asarray(index.actuator_qpos_adr, dtype=np.int32)

    def _sensors(self, d) -> Sensors:
        from mujoco.mjx._src import support

        idx = self.index
        grip_pos = d.site_xpos[idx.grip_site]
        jacp, _ = support.jac(self.mx, d, grip_pos, idx.grip_site_body)
        grip_velp = jacp.T @ d.qvel
        if self.task.has_object:
            obj_pos = d.site_xpos[idx.object_site]
            ojacp, ojacr = support.jac(self.mx, d, obj_pos, idx.object_site_body)
            obj_xmat = d.site_xmat[idx.object_site]
            obj_velp, obj_velr = ojacp.T @ d.qvel, ojacr.T @ d.qvel
        else:
            obj_pos = obj_velp = obj_velr = jnp.zeros(3, d.qpos.dtype)
            obj_xmat = jnp.eye(3, dtype=d.qpos.dtype)
        return Sensors(
            grip_pos=grip_pos,
            grip_velp=grip_velp,
            object_pos=obj_pos,
            object_xmat=obj_xmat,
            object_velp=obj_velp,
            object_velr=obj_velr,
            finger_qpos=d.qpos[self._fingers],
            finger_qvel=d.qvel[self._finger_dofs],
        )

    def _refresh_kinematics(self, d):
        # What the obs needs from mj_forward: positions, frames and cdof (for site Jacobians).
        # The next mjx.step recomputes everything else from qpos/qvel/warmstart, so a full forward
        # (collision + constraint solve) here would only cost time.
        mjx = self._mjx
        d = mjx.kinematics(self.mx, d)
        return mjx.com_pos(self.mx, d)

    def reset(self, object_xy: jax.Array) -> tuple[Any, Sensors]:
        snap, dtype = self.setup, self._reset_template.qpos.dtype
        qpos = jnp.asarray(snap.qpos, dtype)
        if self.task.has_object:
            a = self.index.object_qpos_adr
            qpos = qpos.at[a : a + 2].set(object_xy.astype(dtype))
        d = self._reset_template.replace(
            time=jnp.asarray(snap.time, dtype),
            qpos=qpos,
            qvel=jnp.asarray(snap.qvel, dtype),
        )
        d = self._refresh_kinematics(d)
        return d, self._sensors(d)

    def _control_and_substeps(self, d, action: jax.Array, grip_xpos: jax.Array, grip_xquat: jax.Array):
        """gymnasium's ``_set_action`` from the gripper pose the control reads, then the
        ``n_substeps`` ``mj_step``s (either MJX implementation)."""
        idx = self.index
        mocap_pos, mocap_quat, ctrl = fetch_control(
            jnp, action, grip_xpos, grip_xquat, d.qpos[self._actuator_qpos], self.task.block_gripper
        )
        d = d.replace(
            mocap_pos=d.mocap_pos.at[idx.mocap_id].set(mocap_pos),
            mocap_quat=d.mocap_quat.at[idx.mocap_id].set(mocap_quat),
            ctrl=ctrl.astype(d.ctrl.dtype),
        )
        return jax.lax.fori_loop(0, self.task.n_substeps, lambda _, x: self._mjx.step(self.mx, x), d)

    def _step_callback(self, d):
        """gymnasium's ``_step_callback``: a blocked gripper's fingers held closed, then a
        kinematics refresh for the observation."""
        if self.task.block_gripper:
            d = d.replace(qpos=d.qpos.at[self._fingers].set(0.0))
            d = self._refresh_kinematics(d)
        return d

    def step(self, physics: Any, action: jax.Array) -> tuple[Any, Sensors]:
        g = self.index.gripper_body
        d = self._control_and_substeps(physics, action, physics.xpos[g], physics.xquat[g])
        d = self._step_callback(d)
        return d, self._sensors(d)

    # Fields that determine the future of an MJX state: everything mj_step reads that is not
    # recomputed from qpos/qvel at its start.
    _SNAPSHOT_FIELDS = ("time", "qpos", "qvel", "act", "qacc_warmstart", "ctrl", "mocap_pos", "mocap_quat")

    def snapshot(self, physics: Any) -> dict[str, jax.Array]:
        """Compact fork point (~75 floats instead of the whole mjx.Data), for storing every step."""
        return {k: getattr(physics, k) for k in self._SNAPSHOT_FIELDS}

    def restore(self, snapshot: dict[str, jax.Array]) -> tuple[Any, Sensors]:
        """An mjx.Data continuing from ``snapshot``. The integration state is exact; positions and
        frames are recomputed from qpos (after a step without the block-gripper callback, the live
        data holds the kinematics of the last substep's start instead: PickAndPlace's first control
        after a restore therefore reads a gripper pose one 2 ms substep fresher)."""
        d = self._reset_template.replace(**snapshot)
        d = self._refresh_kinematics(d)
        return d, self._sensors(d)

    def to_mjdata(self, physics: Any) -> mujoco.MjData:
        data = mujoco.MjData(self.model)
        self._mjx.get_data_into(data, self.model, jax.device_get(physics))
        return data

    def from_mjdata(self, data: mujoco.MjData) -> Any:
        return self._mjx.put_data(self.model, data)


# --------------------------------------------------------------------------------------------
# MuJoCo Warp backend (MJX's ``impl="warp"``)
# --------------------------------------------------------------------------------------------


def warp_available() -> bool:
    """Whether MJX can use its MuJoCo Warp implementation here (the ``warp-lang`` package)."""
    if importlib.util.find_spec("warp") is None:
        return False
    from mujoco.mjx import warp as mjx_warp

    return bool(mjx_warp.WARP_INSTALLED)


class WarpPhysics(MjxPhysics):
    """MJX's MuJoCo Warp implementation, stepped inside the jitted program like ``mjx``.

    ``physics`` is a compact dict (:data:`_SNAPSHOT_FIELDS`, the gripper pose the next control
    reads, and the Warp overflow bits), not an ``mjx.Data``: Warp's contact and constraint buffers
    are shared by every world of a vmapped batch (``naconmax`` contacts in all), so a per-env
    pytree that carried them would be broadcast to one buffer per env by ``vmap`` and rejected by
    the next step. Each env step therefore starts from a fresh data template holding only this
    state, which is also everything ``mj_step`` reads that it does not recompute.

    ``max_worlds`` sizes the shared contact buffer: MuJoCo Warp's per-world default for the model
    times the most worlds that will be stepped in one batch. A batch with more contacts than that
    sets a NARROWPHASE overflow bit in ``physics["overflow"]`` (and Warp drops contacts), which
    :meth:`overflowed` reads; the trainer's health check stops a run on it.
    """

    name = "warp"

    def __init__(
        self,
        model: mujoco.MjModel,
        task: TaskSpec,
        index: ModelIndex,
        snapshot: Snapshot,
        max_worlds: int = 1024,
        graph_mode: str = "warp",
    ):
        if not warp_available():
            raise ImportError(
                "the warp backend needs warp-lang 1.14.0 (MJX 3.11's Warp FFI): pip install 'mjx-vcf[warp]'"
            )
        if graph_mode not in WARP_GRAPH_MODES:
            raise ValueError(f"unknown warp graph mode {graph_mode!r}; valid: {', '.join(WARP_GRAPH_MODES)}")
        import warp
        from mujoco import mjx
        from mujoco.mjx.third_party.mujoco_warp._src import io as mjw_io
        from mujoco.mjx.warp import smooth as warp_smooth
        from mujoco.mjx.warp import types as mjxw_types

        # One line per loaded kernel module otherwise (warp 1.14 deprecates config.quiet for this).
        warp.config.log_level = warp.LOG_WARNING

        self._bind(model, task, index, snapshot)
        self._warp_smooth = warp_smooth
        self.max_worlds = int(max_worlds)
        self.nconmax_per_world = int(mjw_io._default_nconmax(model))
        # 2x MuJoCo Warp's guess: Fetch contact states reach ~72 rows (C MuJoCo 63) over its default 64.
        self.njmax_per_world = 2 * int(mjw_io._default_njmax(model))
        self.graph_mode = graph_mode
        self.mx = mjx.put_model(model, impl="warp", graph_mode=mjxw_types.GraphMode[graph_mode.upper()])
        self._reset_template = mjx.make_data(
            model,
            impl="warp",
            naconmax=self.nconmax_per_world * self.max_worlds,
            njmax=self.njmax_per_world,
        )

    def _refresh_kinematics(self, d):
        # mjx.com_pos is JAX-only; MJX's Warp module has its own (cdof, subtree_com for the Jacobians).
        d = self._mjx.kinematics(self.mx, d)
        return self._warp_smooth.com_pos(self.mx, d)

    def _compact(self, d, overflow: jax.Array) -> dict[str, jax.Array]:
        g = self.index.gripper_body
        out = {k: getattr(d, k) for k in self._SNAPSHOT_FIELDS}
        out["grip_xpos"] = d.xpos[g]
        out["grip_xquat"] = d.xquat[g]
        out["overflow"] = jnp.asarray(overflow, jnp.int32).reshape(())
        return out

    def _data(self, physics: dict[str, jax.Array]):
        return self._reset_template.replace(**{k: physics[k] for k in self._SNAPSHOT_FIELDS})

    @staticmethod
    def _overflow_bits(d) -> jax.Array:
        return jnp.asarray(d._impl.overflow, jnp.int32).reshape(-1)[0]

    def reset(self, object_xy: jax.Array) -> tuple[Any, Sensors]:
        d, sensors = super().reset(object_xy)
        return self._compact(d, 0), sensors

    def step(self, physics: Any, action: jax.Array) -> tuple[Any, Sensors]:
        d = self._control_and_substeps(
            self._data(physics), action, physics["grip_xpos"], physics["grip_xquat"]
        )
        overflow = physics["overflow"] | self._overflow_bits(d)
        d = self._step_callback(d)
        return self._compact(d, overflow), self._sensors(d)

    def snapshot(self, physics: Any) -> dict[str, jax.Array]:
        """The compact physics value is already the fork point."""
        return physics

    def restore(self, snapshot: dict[str, jax.Array]) -> tuple[Any, Sensors]:
        """Exact integration state, gripper pose as stored (so the next control reads what it
        would have read in the original episode); sensors from a kinematics pass."""
        d = self._refresh_kinematics(self._data(snapshot))
        return dict(snapshot), self._sensors(d)

    def overflowed(self, physics: Any) -> jax.Array:
        """True where a step since reset overflowed a Warp buffer (contacts dropped)."""
        return physics["overflow"] != 0

    def to_mjdata(self, physics: Any) -> mujoco.MjData:
        p = jax.device_get(physics)
        data = mujoco.MjData(self.model)
        for k in self._SNAPSHOT_FIELDS:
            value = np.asarray(p[k], dtype=np.float64)
            if k == "time":
                data.time = float(value)
            else:
                getattr(data, k)[:] = value.reshape(getattr(data, k).shape)
        mujoco.mj_forward(self.model, data)
        return data

    def from_mjdata(self, data: mujoco.MjData) -> Any:
        f32 = jnp.float32
        out = {k: jnp.asarray(getattr(data, k), f32) for k in self._SNAPSHOT_FIELDS}
        g = self.index.gripper_body
        out["grip_xpos"] = jnp.asarray(data.xpos[g], f32)
        out["grip_xquat"] = jnp.asarray(data.xquat[g], f32)
        out["overflow"] = jnp.int32(0)
        return out


# --------------------------------------------------------------------------------------------
# C MuJoCo backend (host callback)
# --------------------------------------------------------------------------------------------

_STATE_SPEC = mujoco.mjtState.mjSTATE_INTEGRATION


def _state_to_bits(state: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(state, dtype=np.float64).view(np.uint32)


def _bits_to_state(bits: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(bits, dtype=np.uint32).view(np.float64)


def available_cores() -> int:
    """The CPU cores this process may run on (its affinity mask, which containers and ``taskset``
    narrow; ``os.cpu_count()`` would count the host's)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # no affinity API (macOS)
        return os.cpu_count() or 1


def resolve_threads(threads: int | None) -> int:
    """``EnvConfig.threads`` as a worker count: None means every core this process may use."""
    if threads is None:
        return available_cores()
    if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
        raise ValueError(f"threads must be None or an integer >= 1, got {threads!r}")
    return threads


class MujocoPhysics:
    """C MuJoCo through ``jax.pure_callback``, the batch split over a pool of native threads.

    ``physics`` is uint32[2 * (state_size + 7)]: the bits of the float64 ``mjSTATE_INTEGRATION``
    vector followed by the gripper body's xpos and xquat as the data held them when the step ended
    (the next ``mocap_set_action`` reads those, and after ``mj_step`` without a callback forward
    they are the kinematics of the last substep's start, which the state vector cannot recreate).
    Nothing is rounded between steps.

    ``threads``: workers a batch is split over (None: every core this process may use). MuJoCo
    releases the GIL inside ``mj_step`` / ``mj_forward``, so contiguous chunks of the batch, each
    on its own MjData, step in parallel. Every env writes its results at its own index and envs
    never interact, so the output is bit-for-bit the same for any thread count."""

    name = "mujoco"

    min_chunk = 8
    """Fewest envs per worker: a smaller batch uses fewer workers (batch 1 runs inline). Handing a
    chunk to a helper (submit, wake-up, result) costs ~25 us plus GIL hand-offs on a shared core;
    against 8 env steps (~0.5 ms each on the trimmed model) that stays within a few percent."""

    _SENSOR_SHAPES: tuple[tuple[int, ...], ...] = ((3,), (3,), (3,), (3, 3), (3,), (3,), (2,), (2,))
    """Per-env shapes of the :class:`Sensors` fields, in field order."""

    def __init__(
        self,
        model: mujoco.MjModel,
        task: TaskSpec,
        index: ModelIndex,
        snapshot: Snapshot,
        threads: int | None = None,
    ):
        self.model = model
        self.task = task
        self.index = index
        self.setup = snapshot
        self.state_size = int(mujoco.mj_stateSize(model, _STATE_SPEC))
        self.physics_size = self.state_size + 7
        self.threads = resolve_threads(threads)
        # A pool rather than threading.local: XLA runs callbacks on its own (non-Python) threads,
        # which get a fresh Python thread state per call, and freeing an MjData held in that
        # state's thread-locals at PyGILState_Release segfaulted. Each chunk of a batch takes one
        # MjData from here, so the pool grows to the most chunks ever in flight at once.
        self._pool: queue.SimpleQueue[mujoco.MjData] = queue.SimpleQueue()
        # The calling (XLA) thread runs one chunk itself, so threads - 1 helpers. The executor
        # starts its threads on first use and keeps them, so a step pays no thread start-up.
        self._executor = (
            concurrent.futures.ThreadPoolExecutor(self.threads - 1, thread_name_prefix="mujoco-physics")
            if self.threads > 1
            else None
        )

    # ---- host side ------------------------------------------------------------------------
    @contextlib.contextmanager
    def _data(self) -> Iterator[mujoco.MjData]:
        try:
            data = self._pool.get_nowait()
        except queue.Empty:
            data = mujoco.MjData(self.model)
        try:
            yield data
        finally:
            self._pool.put(data)

    def chunks(self, n: int) -> list[tuple[int, int]]:
        """The contiguous ``[lo, hi)`` index ranges a batch of ``n`` envs is split into: as many
        as there are threads, but none smaller than :attr:`min_chunk` envs (one range at least)."""
        k = max(1, min(self.threads, n // self.min_chunk))
        return [(i * n // k, (i + 1) * n // k) for i in range(k)]

    def _run_chunked(self, n: int, per_env: Callable[[mujoco.MjData, int], None]) -> None:
        """Call ``per_env(data, b)`` for every ``b < n``: one chunk of :meth:`chunks` per worker,
        each with its own MjData, the first chunk on the calling thread. ``per_env`` must write its
        results only at index ``b`` of preallocated outputs, which makes the outcome independent
        of how the batch was split."""

        def run(lo: int, hi: int) -> None:
            with self._data() as data:
                for b in range(lo, hi):
                    per_env(data, b)

        (lo, hi), *rest = self.chunks(n)
        if not rest or self._executor is None:
            run(0, n)
            return
        futures = [self._executor.submit(run, a, z) for a, z in rest]
        try:
            run(lo, hi)
        finally:
            # Never return (or raise) while a helper may still be writing into the outputs.
            concurrent.futures.wait(futures)
        for f in futures:
            f.result()  # re-raise a helper's exception

    def _host_sensors(self, data: mujoco.MjData) -> tuple[np.ndarray, ...]:
        return host_sensors(self.model, self.index, self.task.has_object, data)

    def _new_sensors(self, n: int) -> list[np.ndarray]:
        return [np.empty((n, *s), np.float32) for s in self._SENSOR_SHAPES]

    def _write_sensors(self, data: mujoco.MjData, out: list[np.ndarray], b: int) -> None:
        for arr, value in zip(out, self._host_sensors(data), strict=True):
            arr[b] = value  # float64 -> float32, rounded as astype rounds

    def _host_reset(self, object_xy: np.ndarray):
        xy = np.asarray(object_xy).reshape(-1, 2)
        n = xy.shape[0]
        m, snap = self.model, self.setup
        out_state = np.empty((n, self.physics_size))
        out_sensors = self._new_sensors(n)

        def reset_one(data: mujoco.MjData, b: int) -> None:
            mujoco.mj_resetData(m, data)
            data.time = snap.time
            data.qpos[:] = snap.qpos
            data.qvel[:] = snap.qvel
            if self.task.has_object:
                a = self.index.object_qpos_adr
                data.qpos[a : a + 2] = xy[b].astype(np.float64)
            mujoco.mj_forward(m, data)
            self._save(data, out_state[b])
            self._write_sensors(data, out_sensors, b)

        self._run_chunked(n, reset_one)
        return self._pack(np.shape(object_xy)[:-1], out_state, out_sensors)

    def _save(self, data: mujoco.MjData, out: np.ndarray) -> None:
        mujoco.mj_getState(self.model, data, out[: self.state_size], _STATE_SPEC)
        g = self.index.gripper_body
        out[self.state_size : self.state_size + 3] = data.xpos[g]
        out[self.state_size + 3 :] = data.xquat[g]

    def _host_step(self, bits: np.ndarray, action: np.ndarray):
        lead = np.shape(action)[:-1]
        states = _bits_to_state(np.asarray(bits).reshape(-1, 2 * self.physics_size))
        actions = np.asarray(action, dtype=np.float32).reshape(-1, 4)
        n = states.shape[0]
        m, idx, ns = self.model, self.index, self.state_size
        f = list(idx.finger_qpos_adr)
        act_qpos = list(idx.actuator_qpos_adr)
        out_state = np.empty_like(states)
        out_sensors = self._new_sensors(n)

        def step_one(data: mujoco.MjData, b: int) -> None:
            mujoco.mj_setState(m, data, states[b, :ns], _STATE_SPEC)
            mocap_pos, mocap_quat, ctrl = fetch_control(
                np,
                actions[b],
                states[b, ns : ns + 3],
                states[b, ns + 3 :],
                data.qpos[act_qpos].copy(),
                self.task.block_gripper,
            )
            if m.nu:
                data.ctrl[:] = ctrl
            data.mocap_pos[idx.mocap_id] = mocap_pos
            data.mocap_quat[idx.mocap_id] = mocap_quat
            mujoco.mj_step(m, data, nstep=self.task.n_substeps)
            if self.task.block_gripper:
                data.qpos[f] = 0.0
                mujoco.mj_forward(m, data)
            self._save(data, out_state[b])
            self._write_sensors(data, out_sensors, b)

        self._run_chunked(n, step_one)
        return self._pack(lead, out_state, out_sensors)

    def _host_sensors_of(self, bits: np.ndarray):
        lead = np.shape(bits)[:-1]
        states = _bits_to_state(np.asarray(bits).reshape(-1, 2 * self.physics_size))
        n = states.shape[0]
        out_sensors = self._new_sensors(n)

        def sensors_one(data: mujoco.MjData, b: int) -> None:
            mujoco.mj_setState(self.model, data, states[b, : self.state_size], _STATE_SPEC)
            mujoco.mj_forward(self.model, data)
            self._write_sensors(data, out_sensors, b)

        self._run_chunked(n, sensors_one)
        return tuple(s.reshape(*lead, *s.shape[1:]) for s in out_sensors)

    def _pack(self, lead: tuple[int, ...], states: np.ndarray, sensors: list[np.ndarray]):
        bits = _state_to_bits(states).reshape(*lead, 2 * self.physics_size)
        return (bits, *[s.reshape(*lead, *s.shape[1:]) for s in sensors])

    def _result_shapes(self, lead: tuple[int, ...]):
        return (
            jax.ShapeDtypeStruct((*lead, 2 * self.physics_size), jnp.uint32),
            *[jax.ShapeDtypeStruct((*lead, *s), jnp.float32) for s in self._SENSOR_SHAPES],
        )

    # ---- jax side ---------------------------------------------------------------------------
    def _unpack(self, out) -> tuple[jax.Array, Sensors]:
        bits, *s = out
        return bits, Sensors(*s)

    def reset(self, object_xy: jax.Array) -> tuple[Any, Sensors]:
        out = jax.pure_callback(
            self._host_reset,
            self._result_shapes(object_xy.shape[:-1]),
            object_xy,
            vmap_method="expand_dims",
        )
        return self._unpack(out)

    def step(self, physics: Any, action: jax.Array) -> tuple[Any, Sensors]:
        lead = action.shape[:-1]
        out = jax.pure_callback(
            self._host_step,
            self._result_shapes(lead),
            physics,
            action,
            vmap_method="broadcast_all",
        )
        return self._unpack(out)

    def snapshot(self, physics: Any) -> jax.Array:
        """The physics bits are already a compact, exact fork point."""
        return physics

    def restore(self, snapshot: jax.Array) -> tuple[Any, Sensors]:
        """Exact: the bits carry the full integration state and the gripper pose the next control
        reads; sensors come from a forward pass on the host."""
        out = jax.pure_callback(
            self._host_sensors_of,
            self._result_shapes(snapshot.shape[:-1])[1:],
            snapshot,
            vmap_method="expand_dims",
        )
        return snapshot, Sensors(*out)

    def to_mjdata(self, physics: Any) -> mujoco.MjData:
        """A fresh MjData holding this state, with a forward pass (for rendering / inspection)."""
        data = mujoco.MjData(self.model)
        state = _bits_to_state(np.asarray(physics))
        mujoco.mj_setState(self.model, data, state[: self.state_size], _STATE_SPEC)
        mujoco.mj_forward(self.model, data)
        return data

    def from_mjdata(self, data: mujoco.MjData) -> Any:
        """The physics value of an MjData as it stands (its xpos/xquat taken as they are)."""
        out = np.empty(self.physics_size)
        self._save(data, out)
        return jnp.asarray(_state_to_bits(out))
