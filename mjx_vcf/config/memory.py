"""How much memory a run needs, estimated from its config alone, and how much this process may use.

Why before anything is built: an impossible size (``--replay-capacity 2000000000``,
``sac.hidden=100000,100000``, 1,000 seeds, ``eval_episodes=1e9``) otherwise hangs in the allocator
under a memory limit or dies with an out-of-memory traceback after minutes of compiling. The
estimate counts only the arrays whose size the config fixes (float32 and int32 everywhere):

* the replay buffer of every seed: its episodes of ``T + 1`` observations and achieved goals, ``T``
  actions, the desired goal and per-episode bookkeeping; PER-style samplers add their priority
  trees (two float32 trees of twice the capacity each);
* the networks of every seed: actor and twin critic weights, the target critic, Adam's two moments
  of each, and one update batch's activations (forward and backward);
* the env batch: the widest vmapped env call (training ``num_envs``, evaluation ``eval_episodes``
  or the verifier's forks x candidates) of every seed, each env's trajectory for one episode plus
  :data:`ENV_STATE_BYTES` of simulator state.

It is a lower bound (XLA's temporaries and the simulator's own buffers come on top), so a run it
refuses cannot fit. JAX-free: the CLI refuses before importing JAX's allocator.
"""

from __future__ import annotations

import dataclasses
import itertools
import resource
from typing import Any

from envs.tasks import REGISTRY

F32 = 4
"""Bytes of every stored number (float32 / int32)."""
GOAL = 3
ACTION = 4
ENV_STATE_BYTES = 16 * 1024
"""Simulator state per env, a floor (a Fetch scene's MuJoCo Data is larger)."""
TREE_SAMPLERS = ("per", "semantic", "vlm-rb")
"""Samplers that keep sum/min priority trees over the transitions."""


@dataclasses.dataclass(frozen=True)
class MemoryEstimate:
    """Bytes a run needs at least, by part."""

    replay: int
    networks: int
    env_batch: int

    @property
    def total(self) -> int:
        return self.replay + self.networks + self.env_batch

    def describe(self) -> str:
        return (
            f"{format_bytes(self.total)} (replay {format_bytes(self.replay)}, networks "
            f"{format_bytes(self.networks)}, env batch {format_bytes(self.env_batch)})"
        )

    def __add__(self, other: MemoryEstimate) -> MemoryEstimate:
        return MemoryEstimate(
            self.replay + other.replay, self.networks + other.networks, self.env_batch + other.env_batch
        )


def format_bytes(n: float) -> str:
    """1536 -> '1.5 KiB'; exabytes and beyond stay in EiB."""
    for unit in ("B", "KiB", "MiB", "GiB", "TiB", "PiB"):
        if abs(n) < 1024:
            return f"{n:.1f} {unit}" if unit != "B" else f"{int(n)} B"
        n /= 1024
    return f"{n:.1f} EiB"


def _mlp_params(sizes: list[int]) -> int:
    """Weights and biases of dense layers ``sizes[0] -> sizes[1] -> ... -> sizes[-1]``."""
    return sum(a * b + b for a, b in itertools.pairwise(sizes))


def replay_bytes(config: Any, obs: int) -> int:
    """One seed's replay buffer (and priority trees, for tree samplers)."""
    horizon = config.horizon
    episodes = config.replay_capacity // horizon
    per_episode = (horizon + 1) * (obs + GOAL) + GOAL + horizon * ACTION + 4
    trees = 2 * 2 * config.replay_capacity if str(config.sampler.kind) in TREE_SAMPLERS else 0
    return F32 * (episodes * per_episode + trees)


def network_bytes(config: Any, obs: int) -> int:
    """One seed's networks with their optimizer state and one update's activations."""
    hidden = list(config.sac.hidden)
    actor = _mlp_params([obs + GOAL, *hidden, 2 * ACTION])
    critic = 2 * _mlp_params([obs + GOAL + ACTION, *hidden, 1])
    stored = 3 * actor + 4 * critic  # weights + Adam moments; the critic also has its target copy
    activations = 2 * 3 * config.sac.batch_size * sum(hidden)  # actor + twin critic, forward + backward
    return F32 * (stored + activations)


def env_batch_bytes(config: Any, obs: int) -> int:
    """One seed's widest vmapped env call, each env with one episode's trajectory."""
    widest = max(config.num_envs, config.eval_episodes, 2 * config.cf.forks_per_round * config.cf.candidates)
    trajectory = F32 * ((config.horizon + 1) * (obs + GOAL) + config.horizon * ACTION)
    return widest * (ENV_STATE_BYTES + trajectory)


def estimate(config: Any) -> MemoryEstimate:
    """What the run of ``config`` (a validated TrainConfig) needs at least, over all its seeds."""
    obs = REGISTRY[config.env].observation_size
    seeds = len(config.seeds)
    return MemoryEstimate(
        seeds * replay_bytes(config, obs),
        seeds * network_bytes(config, obs),
        seeds * env_batch_bytes(config, obs),
    )


def _read_int(path: str) -> int | None:
    try:
        with open(path) as f:
            text = f.read().strip()
    except OSError:
        return None
    return int(text) if text.isdigit() else None


def _meminfo(key: str) -> int | None:
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith(key + ":"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def _vm_size() -> int | None:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmSize:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def host_available() -> tuple[int | None, str]:
    """(bytes this process may still allocate, what bounds it): the least of the address-space
    limit (``ulimit -v``) left, the cgroup's memory limit left and the kernel's MemAvailable.
    (None, "") where none can be read (not Linux)."""
    bounds: list[tuple[int, str]] = []
    soft, _ = resource.getrlimit(resource.RLIMIT_AS)
    vm = _vm_size()
    if soft != resource.RLIM_INFINITY and vm is not None:
        bounds.append((max(0, soft - vm), f"address-space limit {format_bytes(soft)} (ulimit -v)"))
    limit = _read_int("/sys/fs/cgroup/memory.max")
    used = _read_int("/sys/fs/cgroup/memory.current")
    if limit is not None and used is not None:
        bounds.append((max(0, limit - used), f"cgroup memory limit {format_bytes(limit)}"))
    avail = _meminfo("MemAvailable")
    if avail is not None:
        bounds.append((avail, "available host memory"))
    if not bounds:
        return None, ""
    return min(bounds)


def memory_problem(estimate_: MemoryEstimate, available: int | None, where: str) -> str | None:
    """The one-line refusal when ``estimate_`` exceeds ``available`` bytes (None: it fits, or the
    free memory is unknown). ``where`` names the memory (e.g. 'free on cuda:0')."""
    if available is None or estimate_.total <= available:
        return None
    return (
        f"this run needs at least {estimate_.describe()}, but only {format_bytes(available)} is {where}; "
        "lower --replay-capacity, sac.hidden, --seeds, --num-envs or eval_episodes"
    )
