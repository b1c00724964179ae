"""Gymnasium front door of our Fetch envs: a ``GoalEnv`` and a batched ``VectorEnv``.

``gymnasium.make("mjx_vcf/FetchPush-v4")`` returns :class:`FetchGymEnv`, a drop-in for
gymnasium-robotics' ``FetchPush-v4``: same Dict observation space (float64 Boxes over -inf..inf),
``Box(-1, 1, (4,), float32)`` actions, vectorised ``compute_reward(achieved_goal, desired_goal,
info)``, ``compute_terminated``/``compute_truncated`` (always False: the registered ``TimeLimit``
truncates at 50), ``info["is_success"]``, ``reset(seed=...)`` and ``render_mode="rgb_array"``;
so stable-baselines3's ``HerReplayBuffer`` works on it unchanged.

``gymnasium.make_vec("mjx_vcf/FetchPush-v4", num_envs=N)`` returns :class:`FetchVectorEnv`: all
``N`` envs advance in one jitted, vmapped call, with one host transfer per vector step, using
gymnasium 1.x's default ``AutoresetMode.NEXT_STEP``.

Dtypes: the env computes in float32 (JAX default); observations are cast on the host to
``obs_dtype`` (float64 by default, what gymnasium-robotics declares and what SB3 then stores).
The cast is exact, and ``compute_reward`` rounds its inputs back to float32 (again exact for our
observations) so relabelled rewards equal the rewards the env returned, bit for bit.

Seeding: ``reset(seed=s)`` starts exactly the episode ``FetchEnv.reset(jax.random.key(s))``
does, and later episodes follow ``FetchEnv.step_autoreset``'s key chain; sub-env ``i`` of a
vector env reset with ``seed=s`` replays the single env seeded ``s + i`` (``SyncVectorEnv``'s
convention).
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from typing import Any, ClassVar

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space
from gymnasium_robotics.core import GoalEnv

from envs.backends import BACKENDS
from envs.base import EnvConfig, FetchEnv, State, resolve_backend
from envs.render import Renderer, take

DEFAULT_SIZE = 480
"""Frame width/height, as gymnasium-robotics' ``BaseRobotEnv``."""

_METADATA: dict[str, Any] = {"render_modes": ["rgb_array"], "render_fps": 25}


def seed_keys(seeds: Sequence[int]) -> jax.Array:
    """PRNG keys for integer seeds: ``jax.random.key(s)`` for ``s < 2**32``, full 64-bit otherwise.

    ``jax.random.key`` silently drops a seed's high 32 bits without x64, so gymnasium seeds that
    differ only there (``np_random`` draws 64-bit ones) would collide; those fold the high word in.
    """
    s = np.asarray([int(x) % 2**64 for x in seeds], dtype=np.uint64)
    lo = (s & np.uint64(0xFFFFFFFF)).astype(np.uint32)
    hi = (s >> np.uint64(32)).astype(np.uint32)
    return _seed_keys(lo, hi)


@jax.jit
@jax.vmap
def _seed_keys(lo: jax.Array, hi: jax.Array) -> jax.Array:
    key = jax.random.key(lo)
    return jax.lax.cond(hi == 0, lambda: key, lambda: jax.random.fold_in(key, hi))


def reset_state(env: FetchEnv, rng: jax.Array, chain: jax.Array) -> State:
    """A fresh episode: from a seed's key (``chain`` False) or continuing a State's key chain.

    ``chain`` True splits ``rng`` the way ``FetchEnv.step_autoreset`` does, so episodes after the
    first follow the same keys whether they come from ``reset()`` or from an autoreset.
    """
    key, sub = jax.random.split(rng)
    state = env.reset(jnp.where(chain, sub, rng))
    return state.replace(rng=jnp.where(chain, key, state.rng))


def goal_observation_space(env: FetchEnv, dtype: Any = np.float64) -> spaces.Dict:
    """gymnasium-robotics' Fetch observation space (same keys, shapes, bounds), in ``dtype``."""

    def box(n: int) -> spaces.Box:
        return spaces.Box(-np.inf, np.inf, shape=(n,), dtype=dtype)

    return spaces.Dict(
        {
            "desired_goal": box(env.goal_size),
            "achieved_goal": box(env.goal_size),
            "observation": box(env.observation_size),
        }
    )


def action_space(env: FetchEnv) -> spaces.Box:
    return spaces.Box(-1.0, 1.0, shape=(env.action_size,), dtype=np.float32)


@functools.cache
def shared_fetch(config: EnvConfig) -> FetchEnv:
    """One FetchEnv per config, shared by every gym env built with it.

    A FetchEnv is stateless (pure functions over State), so sharing is safe, and it spares each
    sub-env of a ``SyncVectorEnv`` or SB3 ``DummyVecEnv`` the model build and, below, the XLA
    compiles.
    """
    return FetchEnv(config)


@functools.cache
def _compiled_reward(config: EnvConfig) -> Callable[[jax.Array, jax.Array], jax.Array]:
    """Jitted ``compute_reward``: compiles once per input shape (HER uses a fixed batch size)."""
    return jax.jit(shared_fetch(config).compute_reward)


@functools.cache
def _compiled_single_env(config: EnvConfig) -> tuple[Callable[..., Any], Callable[..., Any]]:
    """Jitted (reset, step) of one unbatched env, compiled once per config."""
    fetch = shared_fetch(config)

    def reset(rng: jax.Array, chain: jax.Array) -> tuple[State, dict[str, jax.Array]]:
        state = reset_state(fetch, rng, chain)
        return state, state.obs

    def step(state: State, action: jax.Array) -> tuple[State, tuple[Any, ...]]:
        state = fetch.step(state, action)
        return state, (state.obs, state.reward, state.info["is_success"])

    return jax.jit(reset), jax.jit(step)


class _FetchGymBase:
    """What the single and the vector env share: construction, goal functions, obs, frames.

    The goal functions accept batches (any leading axes), as HER relabelling calls them.
    """

    metadata: ClassVar[dict[str, Any]]
    fetch: FetchEnv

    def _setup(
        self,
        task: str,
        render_mode: str | None,
        width: int,
        height: int,
        camera: str | dict[str, Any],
        obs_dtype: Any,
        backend: str,
        collision: str,
        config: dict[str, Any],
    ) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode={render_mode!r}; valid: None, {self.metadata['render_modes']}")
        self.config = EnvConfig(task=task, backend=backend, collision=collision, **config)
        self.fetch = shared_fetch(self.config)
        self.render_mode = render_mode
        self.width, self.height, self.camera = width, height, camera
        self._obs_dtype = np.dtype(obs_dtype)
        self._reward_fn = _compiled_reward(self.config)
        self._state: State | None = None
        self._renderer: Renderer | None = None

    def compute_reward(self, achieved_goal: Any, desired_goal: Any, info: Any = None) -> np.ndarray:
        """Sparse reward -(d > threshold) as float32, in the env's own float32 arithmetic.

        ``info`` is unused (the reward depends on the goals only), as in gymnasium-robotics.
        Unbatched inputs give a float32 scalar, batched ones a float32 array of the leading shape.
        """
        ag = np.asarray(achieved_goal, dtype=np.float32)
        dg = np.asarray(desired_goal, dtype=np.float32)
        reward = np.asarray(self._reward_fn(ag, dg))
        return reward[()] if reward.ndim == 0 else reward

    def compute_terminated(self, achieved_goal: Any, desired_goal: Any, info: Any = None) -> Any:
        """Never: Fetch tasks are continuing tasks (False, or an all-False array for batches)."""
        return _all_false(achieved_goal)

    def compute_truncated(self, achieved_goal: Any, desired_goal: Any, info: Any = None) -> Any:
        """Never from the goals: the time limit truncates (TimeLimit, or the vector env's counter)."""
        return _all_false(achieved_goal)

    @property
    def state(self) -> State | None:
        """The current JAX State (batched for the vector env), for the functional API.

        The vector env donates its State's buffers to the next step: a State read here is
        invalid after the next ``step()``; copy it (``jax.device_get``) to keep it.
        """
        return self._state

    def _require_state(self, what: str) -> State:
        if self._state is None:
            raise gymnasium.error.ResetNeeded(f"Call reset() before {what}().")
        return self._state

    def _host_obs(self, obs: dict[str, Any]) -> dict[str, np.ndarray]:
        # Fresh arrays every call: callers (and gymnasium's checker) may keep or mutate them.
        return {k: np.array(v, dtype=self._obs_dtype) for k, v in obs.items()}

    def _frames(self, states: list[State]) -> list[np.ndarray] | None:
        if self.render_mode is None:
            gymnasium.logger.warn("render() called without a render_mode; pass render_mode='rgb_array'.")
            return None
        if self._renderer is None:
            self._renderer = Renderer(self.fetch, self.width, self.height)
        return [self._renderer.render(s, self.camera) for s in states]

    def _close_renderer(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


def _all_false(achieved_goal: Any) -> Any:
    lead = np.shape(achieved_goal)[:-1]
    return False if lead == () else np.zeros(lead, dtype=bool)


class FetchGymEnv(_FetchGymBase, GoalEnv):
    """One Fetch env behind gymnasium-robotics' ``Fetch*-v4`` interface.

    Each ``step`` is one jitted call (physics, observation, reward, success) and one device-to-host
    copy of the outputs; the State stays a JAX value between calls. The default ``backend`` is the
    C-MuJoCo one: one env per Python call gains nothing from an accelerator, and on
    ``collision="original"`` it reproduces gymnasium's trajectories to the bit.

    Args:
        task: ``"FetchReach"``, ``"FetchPush"``, ``"FetchPickAndPlace"`` or ``"FetchSlide"``.
        render_mode: None or ``"rgb_array"`` (headless ``mujoco.Renderer``; no ``"human"``).
        width, height: frame size (gymnasium-robotics' default 480).
        camera: a :data:`envs.render.CAMERAS` name (``"default"`` is gymnasium's view), a camera
            dict or a model camera name.
        obs_dtype: dtype of the observation arrays and space (float64 like gymnasium-robotics).
        backend, collision, **config: the rest of :class:`envs.base.EnvConfig`.
    """

    metadata: ClassVar[dict[str, Any]] = _METADATA

    def __init__(
        self,
        task: str = "FetchPush",
        *,
        render_mode: str | None = None,
        width: int = DEFAULT_SIZE,
        height: int = DEFAULT_SIZE,
        camera: str | dict[str, Any] = "default",
        obs_dtype: Any = np.float64,
        backend: str = "mujoco",
        collision: str = "trimmed",
        **config: Any,
    ):
        self._setup(task, render_mode, width, height, camera, obs_dtype, backend, collision, config)
        self.observation_space = goal_observation_space(self.fetch, obs_dtype)
        self.action_space = action_space(self.fetch)
        self._reset_fn, self._step_fn = _compiled_single_env(self.config)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Start an episode; ``info`` is empty, as gymnasium-robotics' reset info is."""
        super().reset(seed=seed)
        if seed is not None:
            rng, chain = seed_keys([seed])[0], False
        elif self._state is None:
            rng, chain = seed_keys([int(self.np_random.integers(2**63))])[0], False
        else:
            rng, chain = self._state.rng, True
        self._state, obs = self._reset_fn(rng, jnp.bool_(chain))
        return self._host_obs(obs), {}

    def step(self, action: Any) -> tuple[dict[str, np.ndarray], np.float32, bool, bool, dict[str, Any]]:
        """One env step: reward and ``is_success`` as np.float32, never terminated nor truncated."""
        state = self._require_state("step")
        action = np.asarray(action, dtype=np.float32)
        if action.shape != self.action_space.shape:
            raise ValueError("Action dimension mismatch")
        self._state, outputs = self._step_fn(state, action)
        obs, reward, success = jax.device_get(outputs)
        return self._host_obs(obs), np.float32(reward), False, False, {"is_success": np.float32(success)}

    def render(self) -> np.ndarray | None:
        """RGB uint8 [height, width, 3] of the current state (None without a render mode)."""
        frames = self._frames([self._require_state("render")])
        return None if frames is None else frames[0]

    def close(self) -> None:
        self._close_renderer()


class FetchVectorEnv(_FetchGymBase, VectorEnv):
    """``num_envs`` Fetch envs stepped together by one jitted, vmapped function.

    Autoreset is gymnasium's default ``NEXT_STEP``: the step that returns ``truncated=True``
    carries the episode's true last observation; the next ``step`` resets that sub-env (ignoring
    its action) and returns the reset observation with reward 0, ``terminated=truncated=False``
    and ``info["_is_success"]`` False, exactly as ``SyncVectorEnv`` over gymnasium's env does. The
    reset runs inside the same jitted call (under ``lax.cond``, so steps where no episode ended do
    not pay for it), so each vector step is one dispatch and one host transfer whatever ``N`` is.

    Episodes are truncated after ``max_episode_steps`` (50, passed by ``make_vec`` from the
    registration), never terminated. Rewards come back float64 and flags bool, as
    ``SyncVectorEnv`` batches them. The default ``backend="auto"`` picks as :data:`envs.backends.AUTO`
    says (warp or MJX on a GPU, C MuJoCo on a CPU); the other arguments are :class:`FetchGymEnv`'s.
    """

    metadata: ClassVar[dict[str, Any]] = {**_METADATA, "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(
        self,
        num_envs: int,
        task: str = "FetchPush",
        *,
        max_episode_steps: int | None = None,
        render_mode: str | None = None,
        width: int = DEFAULT_SIZE,
        height: int = DEFAULT_SIZE,
        camera: str | dict[str, Any] = "default",
        obs_dtype: Any = np.float64,
        backend: str = "auto",
        collision: str = "trimmed",
        **config: Any,
    ):
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        if BACKENDS[resolve_backend(backend)].batch_buffers:  # a shared contact buffer holds the batch
            config.setdefault("max_worlds", num_envs)
        self._setup(task, render_mode, width, height, camera, obs_dtype, backend, collision, config)
        self.num_envs = num_envs
        self.max_episode_steps = int(max_episode_steps or self.fetch.max_episode_steps)
        self.single_observation_space = goal_observation_space(self.fetch, obs_dtype)
        self.single_action_space = action_space(self.fetch)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self._reset_fn = jax.jit(self._reset_impl)
        # The old State is never read again once stepped: let XLA reuse its buffers.
        self._step_fn = jax.jit(self._step_impl, donate_argnums=0)

    def _reset_impl(self, rngs: jax.Array, chain: jax.Array) -> tuple[State, dict[str, jax.Array]]:
        state = jax.vmap(lambda r, c: reset_state(self.fetch, r, c))(rngs, chain)
        return state, state.obs

    def _step_impl(self, state: State, actions: jax.Array) -> tuple[State, tuple[Any, ...]]:
        autoreset = state.done  # set by the previous step: NEXT_STEP resets those now
        stepped = jax.vmap(self.fetch.step)(state, actions)
        truncated = stepped.step_count >= self.max_episode_steps
        stepped = stepped.replace(done=truncated, truncated=truncated)

        def with_resets(st: State) -> State:
            fresh = jax.vmap(lambda r: reset_state(self.fetch, r, jnp.bool_(True)))(state.rng)
            select = jax.vmap(lambda m, f, s: jax.tree.map(lambda a, b: jnp.where(m, a, b), f, s))
            return select(autoreset, fresh, st)

        nxt = jax.lax.cond(jnp.any(autoreset), with_resets, lambda st: st, stepped)
        stepped_ok = ~autoreset
        reward = jnp.where(stepped_ok, nxt.reward, 0.0)
        success = jnp.where(stepped_ok, nxt.info["is_success"], 0.0)
        return nxt, (nxt.obs, reward, nxt.truncated, success, stepped_ok)

    def reset(
        self, *, seed: int | Sequence[int | None] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Reset every sub-env; ``seed`` is None, an int (sub-env ``i`` gets ``seed + i``) or a list.

        Unseeded sub-envs continue their own key chain (a random seed on the very first reset).
        ``options`` is accepted and ignored (NEXT_STEP mode has no partial resets).
        """
        super().reset(seed=seed if isinstance(seed, int) else None)
        if seed is None:
            seeds: list[int | None] = [None] * self.num_envs
        elif isinstance(seed, int):
            seeds = [seed + i for i in range(self.num_envs)]
        else:
            seeds = list(seed)
            if len(seeds) != self.num_envs:
                raise ValueError(f"{len(seeds)} seeds given for num_envs={self.num_envs}")
        chain = np.array([s is None and self._state is not None for s in seeds])
        rngs = seed_keys([s if s is not None else int(self.np_random.integers(2**63)) for s in seeds])
        if self._state is not None and chain.any():
            rngs = jnp.where(chain, self._state.rng, rngs)
        self._state, obs = self._reset_fn(rngs, jnp.asarray(chain))
        return self._host_obs(obs), {}

    def step(
        self, actions: Any
    ) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        state = self._require_state("step")
        actions = np.asarray(actions, dtype=np.float32)
        if actions.shape != self.action_space.shape:
            raise ValueError(f"actions of shape {actions.shape}; expected {self.action_space.shape}")
        self._state, outputs = self._step_fn(state, actions)
        obs, reward, truncated, success, stepped = jax.device_get(outputs)
        # As SyncVectorEnv batches infos: a key only when some sub-env reported it this step.
        info = {"is_success": np.array(success, np.float32), "_is_success": np.array(stepped, bool)}
        if not stepped.any():
            info = {}
        terminated = np.zeros(self.num_envs, dtype=bool)
        return self._host_obs(obs), np.array(reward, np.float64), terminated, np.array(truncated), info

    def render(self) -> tuple[np.ndarray, ...] | None:
        """One RGB frame per sub-env (as ``SyncVectorEnv.render``); None without a render mode."""
        state = jax.device_get(self._require_state("render"))
        frames = self._frames([take(state, i) for i in range(self.num_envs)])
        return None if frames is None else tuple(frames)

    def close_extras(self, **kwargs: Any) -> None:
        self._close_renderer()
