"""Scale-out with JAX's own SPMD machinery: the seed axis of training and the fork axis of the verifier
sharded over a device mesh.

Why GSPMD (``jax.jit`` with ``NamedSharding`` in/out shardings) rather than ``shard_map``: every
per-seed array of the training program already has a leading seed axis processed by ``vmap``, so
annotating that axis ``P("seeds")`` is enough for XLA's partitioner to split the whole episode-round
scan across devices, and the program text stays the single-device one. The few places where seeds
meet (one shared key split into per-seed update keys, seed 0's key seeding the per-step update keys,
scalar warm-up / learning switches) are computed as on one device, so a sharded run reproduces the
single-device run's numbers exactly (see ``docs/distributed.md``).

Padding: when the seed count does not divide the device count (3 seeds on 2 or 4 devices) the seed
axis is padded with *dummy seeds* up to the next multiple. Dummies train like any seed (their work is
wasted, never counted in throughput) and are dropped from every output: metrics and evaluation results
inside the jitted functions, checkpoints on save. The per-update key split is laid out so that real
seeds draw the same keys with or without dummies (:meth:`SeedLayout.split`), which is what keeps
padded runs identical to unpadded ones.

Physics backends: with MJX everything is device code and partitions. The C-MuJoCo backend calls the
host through ``jax.pure_callback``; under GSPMD XLA runs such a callback once, on device 0, with the
whole (gathered) batch, so ``vmap_method`` sees the global batch exactly as on one device: results are
identical, but the host physics is not parallelised (it is serial C code either way). Use MJX to
scale; the mujoco backend under sharding exists so that the CPU tests can check the layout.

Several hosts: :func:`initialize` calls ``jax.distributed.initialize`` (behind environment variables
or explicit arguments) before anything touches a JAX backend; a mesh over ``jax.devices()`` then spans
every process, and all outputs the host reads are replicated so each process can read them.
"""

from __future__ import annotations

import dataclasses
import functools
import os
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from mjx_vcf.channels import verifier
from mjx_vcf.config.counterfactual import VerifierConfig
from mjx_vcf.errors import ConfigError

SEED_AXIS = "seeds"
"""Mesh axis name the training program's seed axis (and the verifier's fork axis) is split over."""

# Environment variables read by :func:`initialize` (one process per host, or per GPU).
ENV_COORDINATOR = "MJX_VCF_COORDINATOR"  # "host:port" of process 0
ENV_NUM_PROCESSES = "MJX_VCF_NUM_PROCESSES"
ENV_PROCESS_ID = "MJX_VCF_PROCESS_ID"
ENV_DISTRIBUTED = "MJX_VCF_DISTRIBUTED"  # "1": initialize with JAX's cluster auto-detection (SLURM, MPI)


# ------------------------------------------------------------------------------------------------
# Processes and meshes
# ------------------------------------------------------------------------------------------------


def initialize(
    coordinator: str | None = None,
    num_processes: int | None = None,
    process_id: int | None = None,
) -> bool:
    """Join a multi-process JAX job when asked to; returns whether it did.

    Arguments win over the ``MJX_VCF_*`` environment variables; with neither (and
    ``MJX_VCF_DISTRIBUTED`` unset) this is a no-op, so single-host runs never pay for it.
    ``MJX_VCF_DISTRIBUTED=1`` alone lets JAX detect the cluster (SLURM, Open MPI, ...). Must run
    before any JAX computation (JAX's own rule); :class:`mjx_vcf.host.trainer.Trainer` calls it first thing.
    Idempotent: a second call in an initialised process does nothing.
    """
    coordinator = coordinator or os.environ.get(ENV_COORDINATOR)
    if num_processes is None and os.environ.get(ENV_NUM_PROCESSES):
        num_processes = int(os.environ[ENV_NUM_PROCESSES])
    if process_id is None and os.environ.get(ENV_PROCESS_ID):
        process_id = int(os.environ[ENV_PROCESS_ID])
    auto = os.environ.get(ENV_DISTRIBUTED, "").lower() in ("1", "true", "yes", "auto")
    if coordinator is None and not auto:
        return False
    if jax.distributed.is_initialized():
        return True
    jax.distributed.initialize(
        coordinator_address=coordinator, num_processes=num_processes, process_id=process_id
    )
    return True


def make_mesh(devices: int | Sequence[jax.Device] | None) -> Mesh | None:
    """A 1-D mesh (axis ``"seeds"``) over ``devices``: None -> no mesh (plain single-device jit, the
    default); 0 -> every device of every process; N -> the first N of ``jax.devices()``; or an explicit
    device list."""
    if devices is None:
        return None
    if isinstance(devices, int):
        available = jax.devices()
        if devices < 0 or devices > len(available):
            raise ConfigError(
                f"devices={devices} but {len(available)} {jax.default_backend()} device(s) are visible "
                "(0 means all of them)"
            )
        chosen: Sequence[jax.Device] = available if devices == 0 else available[:devices]
    else:
        chosen = list(devices)
        if not chosen:
            raise ValueError("an explicit device list must not be empty")
    if jax.process_count() > 1 and {d.process_index for d in chosen} != set(range(jax.process_count())):
        raise ValueError("on several processes the mesh must include devices of every process (devices=0)")
    return Mesh(np.asarray(chosen), (SEED_AXIS,))


def padded_size(n: int, mesh: Mesh | None) -> int:
    """``n`` rounded up to a multiple of the mesh size (``n`` itself without a mesh)."""
    d = 1 if mesh is None else mesh.size
    return -(-n // d) * d


def _shardings(mesh: Mesh, spec: Any) -> Any:
    """Map a pytree of spec names ("seeds" / "replicated") to NamedShardings on ``mesh``."""
    named = {"seeds": NamedSharding(mesh, P(SEED_AXIS)), "replicated": NamedSharding(mesh, P())}
    return jax.tree.map(lambda s: named[s], spec)


def sharded_jit(
    fn: Callable, mesh: Mesh | None, in_specs: Any, out_specs: Any, **jit_kwargs: Any
) -> Callable:
    """``jax.jit(fn, **jit_kwargs)``, with in/out shardings from spec names when ``mesh`` is given.

    ``in_specs`` has one entry per non-static positional argument and ``out_specs`` mirrors the output;
    each entry is a pytree prefix: a single name covers a whole argument (e.g. every leaf of a
    ``SeedState`` has the seed axis first). Without a mesh this is exactly ``jax.jit`` -- the
    single-device program is byte-for-byte the one compiled before sharding existed.
    """
    if mesh is None:
        return jax.jit(fn, **jit_kwargs)
    return jax.jit(
        fn, in_shardings=_shardings(mesh, in_specs), out_shardings=_shardings(mesh, out_specs), **jit_kwargs
    )


# ------------------------------------------------------------------------------------------------
# Training: the seed axis
# ------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class SeedLayout:
    """How a run's seeds lie on the leading axis of the training program's state.

    ``seeds`` are the run's (real) seeds, ``mesh`` the devices the axis is split over (None: one
    device, no padding). ``all_seeds`` are the real seeds followed by the dummy seeds that pad the
    axis to a multiple of the device count.
    """

    seeds: tuple[int, ...]
    mesh: Mesh | None = None

    @property
    def n_real(self) -> int:
        return len(self.seeds)

    @property
    def size(self) -> int:
        """Length of the program's seed axis (real + dummy seeds)."""
        return padded_size(self.n_real, self.mesh)

    @property
    def n_dummy(self) -> int:
        return self.size - self.n_real

    @property
    def n_devices(self) -> int:
        return 1 if self.mesh is None else self.mesh.size

    @property
    def all_seeds(self) -> tuple[int, ...]:
        """Real seeds, then dummies: fresh values above the largest real seed (they only seed their
        own, discarded, learners)."""
        top = max(self.seeds)
        return (*self.seeds, *(top + 1 + i for i in range(self.n_dummy)))

    def jit(self, fn: Callable, in_specs: Any, out_specs: Any, **jit_kwargs: Any) -> Callable:
        """:func:`sharded_jit` on this layout's mesh."""
        return sharded_jit(fn, self.mesh, in_specs, out_specs, **jit_kwargs)

    def split(self, key: jax.Array, n: int) -> jax.Array:
        """``[n, size, 2]`` per-seed keys from one shared key, padding-invariant for real seeds.

        The real seeds' block is ``split(key, n * n_real)`` laid out ``[n, n_real]`` -- the layout the
        single-device program has always used -- and dummies draw from a separate stream, so adding
        dummies never moves a real seed's keys.
        """
        keys = jax.random.split(key, n * self.n_real).reshape(n, self.n_real, -1)
        if not self.n_dummy:
            return keys
        dummy = jax.random.split(jax.random.fold_in(key, 1), n * self.n_dummy).reshape(n, self.n_dummy, -1)
        return jnp.concatenate([keys, dummy], axis=1)

    def real(self, tree: Any, axis: int = 0) -> Any:
        """``tree`` without the dummy seeds along ``axis`` (traceable; a no-op without dummies)."""
        if not self.n_dummy:
            return tree
        return jax.tree.map(lambda x: jax.lax.slice_in_dim(x, 0, self.n_real, axis=axis), tree)

    # -- checkpoints: stored without dummies, so they do not depend on the device count ------------
    def real_states(self, states: Any) -> Any:
        """States of the real seeds only, replicated (readable by every process) -- what checkpoints
        hold. Identity without dummies (the sharded arrays are saved as they are)."""
        if not self.n_dummy:
            return states
        return self._unpad_jit(states)

    def with_real_states(self, padded: Any, real: Any) -> Any:
        """``padded`` (fresh initial states, seed axis of ``size``) with its real rows replaced by
        ``real`` (e.g. restored from a checkpoint), sharded along the seed axis."""
        if not self.n_dummy:
            return real
        return self._pad_jit(padded, real)

    @functools.cached_property
    def _unpad_jit(self) -> Callable:
        return self.jit(self.real, ("seeds",), "replicated")

    @functools.cached_property
    def _pad_jit(self) -> Callable:
        def merge(padded: Any, real: Any) -> Any:
            return jax.tree.map(lambda p, r: jnp.concatenate([r, p[self.n_real :]], axis=0), padded, real)

        return self.jit(merge, ("seeds", "replicated"), "seeds", donate_argnums=(0,))


# ------------------------------------------------------------------------------------------------
# The verifier: the fork axis (E) or the candidate axis (E * P)
# ------------------------------------------------------------------------------------------------

SPLITS = ("forks", "candidates")


def _pad_rows(tree: Any, n: int) -> Any:
    """Append ``n`` copies of the last row along axis 0 (real physics, so padded rollouts stay finite)."""
    if not n:
        return tree
    return jax.tree.map(lambda x: jnp.concatenate([x, jnp.repeat(x[-1:], n, axis=0)], axis=0), tree)


def _verify_candidates(
    env: Any, forks: verifier.Forks, proposals: jax.Array, config: VerifierConfig, mesh: Mesh
) -> verifier.VerifyResult:
    """:func:`verifier.verify` with the E x P rollouts flattened to one axis and split over ``mesh``.

    For few forks with many candidates (E < devices). Same rollouts and the same summary
    (:func:`verifier._results`) as ``verify``; only the batching of the rollout differs.
    """
    e, p, h, _ = proposals.shape
    start = verifier.fork_states(env, forks)
    flat = NamedSharding(mesh, P(SEED_AXIS))
    starts = jax.lax.with_sharding_constraint(jax.tree.map(lambda x: jnp.repeat(x, p, axis=0), start), flat)
    seqs = jax.lax.with_sharding_constraint(proposals.reshape(e * p, h, -1), flat)

    def open_loop(obs, t, seq):
        return seq[t], seq

    _, actions, obs, ag, rewards, _ = jax.vmap(lambda s, q: verifier._rollout(env, s, open_loop, q, h))(
        starts, seqs
    )
    actions, obs, ag, rewards = (x.reshape(e, p, *x.shape[1:]) for x in (actions, obs, ag, rewards))
    return verifier._results(forks, start, actions, obs, ag, rewards, config)


class ShardedVerifier:
    """``verify(forks, proposals)`` split across a mesh; results equal :func:`verifier.verify`'s.

    ``split="forks"`` shards the E axis (pads E to a multiple of the device count with invalid
    copies of the last fork, which are never accepted and are dropped from the result);
    ``split="candidates"`` shards the flattened E x P rollouts (pads E until E x P divides). Results
    come back replicated, so any process can read them. One compiled program per input shape.

    Inside the training program the verifier needs none of this: the on-device counterfactual
    channel runs per seed, so it is sharded with the seed axis already.
    """

    def __init__(
        self,
        env: Any,
        mesh: Mesh,
        config: VerifierConfig = VerifierConfig(),
        split: str = "forks",
    ):
        if split not in SPLITS:
            raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
        self.env, self.mesh, self.config, self.split = env, mesh, config, split
        if split == "forks":
            shard_forks = NamedSharding(mesh, P(SEED_AXIS))

            def body(forks: verifier.Forks, proposals: jax.Array) -> verifier.VerifyResult:
                forks, proposals = jax.lax.with_sharding_constraint((forks, proposals), shard_forks)
                return verifier.verify(env, forks, proposals, config)

        else:
            body = functools.partial(_verify_candidates, env, config=config, mesh=mesh)
        # Inputs enter replicated (host arrays may only enter a multi-host program that way) and are
        # split inside; results leave replicated so that every process can read them.
        self._run = sharded_jit(
            lambda f, q, e: _first_forks(body(f, q), e),
            mesh,
            ("replicated", "replicated"),
            "replicated",
            static_argnums=(2,),
        )

    def _padding(self, e: int, p: int) -> int:
        d = self.mesh.size
        if self.split == "forks":
            return padded_size(e, self.mesh) - e
        return next(k for k in range(d) if ((e + k) * p) % d == 0)

    def __call__(self, forks: verifier.Forks, proposals: jax.Array) -> verifier.VerifyResult:
        e, p = proposals.shape[:2]
        pad = self._padding(e, p)
        if pad:
            forks = _pad_rows(forks, pad)
            forks = forks.replace(valid=forks.valid.at[e:].set(False))
            proposals = _pad_rows(proposals, pad)
        return self._run(forks, proposals, e)


def _first_forks(result: verifier.VerifyResult, e: int) -> verifier.VerifyResult:
    """The first ``e`` forks of a result (drops padding forks; every field has E first)."""
    return jax.tree.map(lambda x: x[:e], result)


__all__ = [
    "SEED_AXIS",
    "SPLITS",
    "Mesh",
    "SeedLayout",
    "ShardedVerifier",
    "initialize",
    "make_mesh",
    "padded_size",
    "sharded_jit",
]
