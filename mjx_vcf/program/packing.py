"""Which runs may share one packed training program, and how their seed axes join and part.

A pack steps ONE env batch for several runs (e.g. the methods of a grid row), so the physics is
traced and compiled once; each run keeps its own learners, replay, sampler and channels. This
module holds the rules (:data:`PER_GROUP_FIELDS`, :func:`pack_key`, :func:`check_packable`), the
joint seed axis' concatenation and split, and the size of the largest env batch a program steps
(:func:`max_worlds`, which sizes the warp backend's shared buffers). It knows nothing of the
program itself, so the grid can plan packs without building one.
"""

from __future__ import annotations

import itertools
import json
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from mjx_vcf.config.fields import fields_with_role
from mjx_vcf.config.train import ConfigError, SACConfig, TrainConfig
from mjx_vcf.program import distributed

PER_GROUP_FIELDS = frozenset(fields_with_role(TrainConfig, "per_group"))
"""TrainConfig fields in which the runs of one packed Program may differ: their numbers are data
of the one vmapped learner (``mjx_vcf.program.group.MemberParams``) -- except the
:data:`SHAPE_FIELDS` inside them; every other field -- the env and its physics, the env count, UTD
and the schedule -- is shared, because the pack steps one env batch in lockstep."""

SHAPE_FIELDS = (
    *fields_with_role(TrainConfig, "learner_shape"),
    *(f"sac.{name}" for name in fields_with_role(SACConfig, "learner_shape")),
)
"""Fields (role ``learner_shape``) that set the learners' array shapes: the members of one vmapped
learner must agree on them, so they split packs like the shared fields."""


def _shared_fields(config: TrainConfig) -> dict[str, Any]:
    """The fields every run of a pack must agree on (all but :data:`PER_GROUP_FIELDS`, plus
    :data:`SHAPE_FIELDS`)."""
    d = config.to_dict()
    shared = {k: v for k, v in d.items() if k not in PER_GROUP_FIELDS}
    for name in SHAPE_FIELDS:
        head, _, rest = name.partition(".")
        shared[name] = d[head][rest] if rest else d[head]
    return shared


def pack_key(config: TrainConfig) -> str:
    """Runs with equal keys can share one packed Program (:data:`PER_GROUP_FIELDS` may differ)."""
    return json.dumps(_shared_fields(config), sort_keys=True)


def check_packable(configs: tuple[TrainConfig, ...]) -> None:
    """Raise ConfigError unless ``configs`` can run as one packed Program."""
    if not configs:
        raise ConfigError("a packed program needs at least one run")
    first = _shared_fields(configs[0])
    for c in configs[1:]:
        other = _shared_fields(c)
        differ = sorted(k for k in first if first[k] != other[k])
        if differ:
            raise ConfigError(
                f"runs {configs[0].method!r} and {c.method!r} cannot share a packed program: they differ in "
                f"{', '.join(differ)} (only {', '.join(sorted(PER_GROUP_FIELDS))} may differ, "
                f"and not {', '.join(SHAPE_FIELDS)})"
            )
    host = [c.method for c in configs if c.needs_vlm]
    if host and len(configs) > 1:
        raise ConfigError(f"host-VLM runs ({', '.join(host)}) cannot be packed; run them on their own")
    if len(configs) > 1 and configs[0].devices not in (None, 1):
        raise ConfigError("a packed program runs on one device; leave devices unset")


def max_worlds(configs: tuple[TrainConfig, ...], mesh=None) -> int:
    """The most envs any one vmapped env call of a program steps: training (every group's seeds x
    num_envs), evaluation (seeds x eval_episodes) or the verifier (seeds x forks x candidates, twice
    for a pack's mixed oracle/geometric rollout). Sizes the warp backend's shared contact buffer."""
    seeds = sum(distributed.padded_size(len(c.seeds), mesh) for c in configs)
    per_seed = max(
        max(c.num_envs, c.eval_episodes, 2 * c.cf.forks_per_round * c.cf.candidates) for c in configs
    )
    return seeds * per_seed


def concat_seeds(trees: Any) -> Any:
    """Trees of equal structure -> one, concatenated along the leading (seed) axis."""
    trees = list(trees)
    if len(trees) == 1:
        return trees[0]
    return jax.tree.map(lambda *xs: jnp.concatenate(xs, axis=0), *trees)


def split_seeds(tree: Any, sizes: list[int]) -> tuple:
    """Inverse of :func:`concat_seeds` for leading-axis ``sizes``."""
    if len(sizes) == 1:
        return (tree,)
    bounds = np.cumsum([0, *sizes]).tolist()
    return tuple(jax.tree.map(lambda x, a=a, b=b: x[a:b], tree) for a, b in itertools.pairwise(bounds))
