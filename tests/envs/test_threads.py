"""The mujoco backend's thread pool: any thread count gives the same bits as the serial loop.

Batches here are tiny (8 envs), so each test lowers ``MujocoPhysics.min_chunk`` to 1: otherwise a
batch this small would run on one thread whatever ``threads`` says, and nothing would be tested.
"""

from __future__ import annotations

import itertools

import jax
import numpy as np
import pytest

from envs.physics import MujocoPhysics, available_cores

BATCH = 8
STEPS = 10
THREADS = (1, 2, 4)


@pytest.fixture
def split_small_batches(monkeypatch):
    """Let every env of a batch be its own chunk, so batch 8 really is split over the threads."""
    monkeypatch.setattr(MujocoPhysics, "min_chunk", 1)


def _trajectory(env, steps: int = STEPS) -> list[dict[str, np.ndarray]]:
    """Host copies of physics bits, sensors and obs after reset and after each random-action step."""
    keys = jax.random.split(jax.random.key(11), BATCH)
    actions = jax.random.uniform(jax.random.key(12), (steps, BATCH, 4), minval=-1.0, maxval=1.0)
    step = jax.jit(jax.vmap(env.step))
    state = jax.jit(jax.vmap(env.reset))(keys)
    out = []
    for t in range(steps + 1):
        if t:
            state = step(state, actions[t - 1])
        flat = {"physics": state.physics, "reward": state.reward}
        flat.update({f"sensors.{k}": v for k, v in vars(state.sensors).items()})
        flat.update({f"obs.{k}": v for k, v in state.obs.items()})
        out.append({k: np.asarray(v) for k, v in flat.items()})
    return out


def _assert_identical(a: list[dict[str, np.ndarray]], b: list[dict[str, np.ndarray]], label: str) -> None:
    assert len(a) == len(b)
    for t, (x, y) in enumerate(zip(a, b, strict=True)):
        assert x.keys() == y.keys()
        for k in x:
            assert x[k].dtype == y[k].dtype, (label, t, k)
            # Bitwise: compare the raw bytes, so even a NaN payload or -0.0 would count.
            assert x[k].tobytes() == y[k].tobytes(), f"{label}: {k} differs at step {t}"


@pytest.mark.parametrize(
    ("task", "collision"),
    [("FetchPush", "trimmed"), ("FetchPickAndPlace", "trimmed"), ("FetchPush", "original")],
)
def test_step_is_bit_exact_across_thread_counts(make_env, split_small_batches, task, collision):
    """reset + 10 vmapped random-action steps at batch 8: physics bits, sensors, obs and reward
    are identical for threads 1, 2 and 4 (PickAndPlace also drives its finger actuators)."""
    runs = {}
    for n in THREADS:
        env = make_env(task, backend="mujoco", collision=collision, threads=n)
        assert env.physics.threads == n
        assert len(env.physics.chunks(BATCH)) == n  # the batch really is split n ways
        runs[n] = _trajectory(env)
    # The actions moved something, so equality is not that of a frozen scene.
    assert not np.array_equal(runs[1][0]["physics"], runs[1][-1]["physics"])
    for n in THREADS[1:]:
        _assert_identical(runs[1], runs[n], f"{task}/{collision} threads 1 vs {n}")


def test_restore_sensors_are_bit_exact_across_thread_counts(make_env, split_small_batches):
    """The restore (sensors-of-a-snapshot) callback splits its batch too; its sensors do not
    depend on the split either."""
    snapshots = None
    sensors = {}
    for n in THREADS:
        env = make_env("FetchPickAndPlace", backend="mujoco", threads=n)
        if snapshots is None:  # mid-episode states, shared by every thread count
            keys = jax.random.split(jax.random.key(5), BATCH)
            actions = jax.random.uniform(jax.random.key(6), (BATCH, 4), minval=-1.0, maxval=1.0)
            state = jax.jit(jax.vmap(env.reset))(keys)
            for _ in range(3):
                state = jax.jit(jax.vmap(env.step))(state, actions)
            snapshots = jax.vmap(env.snapshot)(state)
        physics, s = jax.jit(jax.vmap(env.physics.restore))(snapshots)
        np.testing.assert_array_equal(np.asarray(physics), np.asarray(snapshots))
        sensors[n] = {k: np.asarray(v) for k, v in vars(s).items()}
    for n in THREADS[1:]:
        for k, v in sensors[1].items():
            assert v.tobytes() == sensors[n][k].tobytes(), f"restore {k}: threads 1 vs {n}"


def test_chunking_keeps_small_batches_on_few_threads(make_env):
    physics = make_env("FetchReach", backend="mujoco", threads=4).physics
    assert physics.min_chunk == 8
    assert physics.chunks(1) == [(0, 1)]  # batch 1 runs inline
    assert physics.chunks(15) == [(0, 15)]
    assert physics.chunks(16) == [(0, 8), (8, 16)]
    assert physics.chunks(1000) == [(0, 250), (250, 500), (500, 750), (750, 1000)]
    spans = physics.chunks(37 * 8 + 5)  # uneven: contiguous, covering, none below min_chunk
    assert spans[0][0] == 0 and spans[-1][1] == 37 * 8 + 5
    assert all(a[1] == b[0] for a, b in itertools.pairwise(spans))
    assert min(hi - lo for lo, hi in spans) >= 8


def test_thread_count_config():
    import envs
    from mjx_vcf.config.train import ConfigError, TrainConfig

    assert envs.make("FetchReach", backend="mujoco").physics.threads == available_cores()
    assert envs.make("FetchReach", backend="mujoco", threads=1).physics._executor is None
    with pytest.raises(ValueError, match="threads must be"):
        envs.make("FetchReach", backend="mujoco", threads=0)
    with pytest.raises(ConfigError, match="threads must be"):
        TrainConfig(threads=0).validate()
    TrainConfig(threads=3).validate()


def test_thread_count_is_not_part_of_a_cells_identity():
    """A grid cell trained with one thread count is the same cell with another (or with a
    config.json written before the field existed)."""
    from mjx_vcf.config.train import TrainConfig
    from mjx_vcf.experiments.grid.layout import config_hash

    base = TrainConfig().to_dict()
    old = {k: v for k, v in base.items() if k != "threads"}
    assert config_hash(TrainConfig(threads=1).to_dict()) == config_hash(base) == config_hash(old)
    assert config_hash(TrainConfig(num_envs=3).to_dict()) != config_hash(base)
