"""Batched sum/min tree on device: pure JAX, jit- and vmap-able, no host loops.

Layout: one ``nodes`` array of shape ``[2P, C]`` for ``P = pow2_at_least(num_leaves)``. Node 1 is
the root, node ``k`` has children ``2k`` and ``2k + 1``, leaf ``i`` lives at node ``P + i``. Node 0
is unused by the tree and serves as a scratch row: masked-out writes go there, so they need no
branches and can never reach a real node (its "parent" is itself).

Each of the C channels is either a ``sum`` channel (an internal node holds the sum of its
children: sampling mass) or a ``min`` channel (the minimum over stored leaves of its subtree: the
importance-weight normaliser). Min channels hold ``+inf`` for empty leaves, so the root of a min
channel is the smallest value that is actually stored. Several channels share one tree because
they are always written at the same leaves: one gather/scatter per level serves all of them.

Why writes recompute instead of adding deltas: after writing leaves, every ancestor is recomputed
from its two children, level by level. Each internal node is therefore always *exactly* the
float32 combination of its children, so no rounding error accumulates over millions of updates
(delta propagation, as in most sum-tree PERs, drifts), duplicated ancestors in one batch all write
the same value, and ``consistency_error`` is exactly zero for any sequence of writes.

Why the root row is kept twice (``roots``) and the descent returns leaf rows: in a training step
the tree is read (sampling, IS weights) and then written in place (new priorities). If a read
that XLA fuses into a later consumer touches ``nodes`` directly, XLA can no longer do the write
in place and copies the whole tree first, 16-32 MB per step at 1e6 leaves (measured 3.6 ms vs
0.2 ms per sample+update on CPU). So every value a step needs comes from ``roots`` or out of the
descent, never from a second gather on ``nodes``.
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
from flax import struct

SUM = "sum"
MIN = "min"
CHANNEL_OPS = (SUM, MIN)


def pow2_at_least(n: int) -> int:
    """Smallest power of two >= n (>= 1)."""
    if n < 1:
        raise ValueError(f"a tree needs at least one leaf, got {n}")
    return 1 << (n - 1).bit_length()


@struct.dataclass
class SumTree:
    """Leaves at ``nodes[P:P + num_leaves]``; leaves in ``[num_leaves, P)`` are padding, always empty."""

    nodes: jax.Array  # [2P, C] float32
    roots: jax.Array  # [C] float32, a copy of nodes[1] (why: see ``root``)
    num_leaves: int = struct.field(pytree_node=False)
    ops: tuple[str, ...] = struct.field(pytree_node=False)

    @property
    def padded(self) -> int:
        """P: leaf count rounded up to a power of two (static, so it is right under vmap too)."""
        return pow2_at_least(self.num_leaves)

    @property
    def depth(self) -> int:
        """Levels between a leaf and the root (log2 P)."""
        return self.padded.bit_length() - 1

    @property
    def num_channels(self) -> int:
        return len(self.ops)


def _is_min(tree: SumTree) -> jax.Array:
    return jnp.array([op == MIN for op in tree.ops])


def _empty_row(tree: SumTree) -> jax.Array:
    """What an empty leaf (or subtree) holds per channel: 0 for sums, +inf for mins."""
    return jnp.where(_is_min(tree), jnp.inf, 0.0).astype(jnp.float32)


def _combine(tree: SumTree, left: jax.Array, right: jax.Array) -> jax.Array:
    return jnp.where(_is_min(tree), jnp.minimum(left, right), left + right)


def init(num_leaves: int, ops: tuple[str, ...] = (SUM,)) -> SumTree:
    """An empty tree of ``num_leaves`` leaves with one channel per entry of ``ops``."""
    if not ops or any(op not in CHANNEL_OPS for op in ops):
        raise ValueError(f"channel ops must be a non-empty tuple of {CHANNEL_OPS}, got {ops!r}")
    empty = jnp.zeros((0, len(ops)), jnp.float32)
    tree = SumTree(nodes=empty, roots=empty, num_leaves=num_leaves, ops=tuple(ops))
    return tree.replace(nodes=jnp.tile(_empty_row(tree), (2 * tree.padded, 1)), roots=_empty_row(tree))


UNROLL_LEVELS: bool | None = None
"""Process-wide default of the ``unroll`` argument (None: decide per backend; benchmarks set it)."""


def levels_unrolled(unroll: bool | None) -> bool:
    """Whether to unroll the log2(P) level loop. ``None``: ``UNROLL_LEVELS``, and if that is None
    too, only off the CPU. Unrolled, a GPU runs the levels back to back with no loop-condition
    round trips (H100, 1e6 leaves: PER sample+update 106 us unrolled vs 374 us rolled); rolled,
    XLA:CPU compiles the tree ops about 8x faster (seconds per function) at the same speed."""
    if unroll is None:
        unroll = UNROLL_LEVELS
    return jax.default_backend() != "cpu" if unroll is None else unroll


def _levels(body, carry, depth: int, unroll: bool | None):
    """``body`` once per tree level, leaves to root or root to leaves."""
    return jax.lax.fori_loop(0, depth, body, carry, unroll=max(depth, 1) if levels_unrolled(unroll) else 1)


def set_leaves(
    tree: SumTree,
    leaf: jax.Array,
    values: jax.Array,
    valid: jax.Array | None = None,
    unroll: bool | None = None,
) -> SumTree:
    """Write ``values [B, C]`` at leaves ``leaf [B]`` and recompute their ancestors. O(B log P).

    Rows with ``valid`` False (or a leaf outside ``[0, num_leaves)``) change nothing. Duplicate
    leaves in one batch resolve deterministically to the per-channel maximum of their rows (a
    scatter-``set`` would let the backend pick one arbitrarily). A value <= 0 in a min channel
    means "empty" and is stored as +inf.
    """
    b = leaf.shape[0]
    chex.assert_shape(values, (b, tree.num_channels))
    if b == 0:
        return tree
    leaf = leaf.astype(jnp.int32)
    ok = (leaf >= 0) & (leaf < tree.num_leaves)
    if valid is not None:
        chex.assert_shape(valid, (b,))
        ok = ok & valid.astype(bool)
    node = jnp.where(ok, tree.padded + leaf, 0)
    # Clear every written leaf to -inf first (all duplicates write the same value), then take the
    # max over the rows: the result does not depend on scatter order. Only then do empty values
    # become +inf in min channels, so a 0 row among duplicates loses there as in the sum channels.
    nodes = tree.nodes.at[node].set(-jnp.inf).at[node].max(values.astype(jnp.float32))
    written = nodes[node]
    nodes = nodes.at[node].set(jnp.where(_is_min(tree) & (written <= 0), jnp.inf, written))

    def level(_, carry):
        nodes, node, _ = carry
        node = node // 2
        children = nodes.reshape(-1, 2, tree.num_channels)[node]  # rows 2k and 2k+1 in one gather
        parents = _combine(tree, children[:, 0], children[:, 1])
        return nodes.at[node].set(parents), node, parents

    nodes, _, top = _levels(level, (nodes, node, values.astype(jnp.float32)), tree.depth, unroll)
    # After the last level every valid row's node is the root, so its parent row is the new root
    # row: taken from the loop, not read back from ``nodes`` (see ``root`` for why that matters).
    first = jnp.argmax(ok)
    roots = jnp.where(ok[first], top[first], tree.roots)
    if tree.depth == 0:  # the single leaf is the root
        roots = nodes[1]
    # Masked rows used node 0 as scratch; reset it so equal trees compare equal.
    return tree.replace(nodes=nodes.at[0].set(_empty_row(tree)), roots=roots)


def get_leaves(tree: SumTree, leaf: jax.Array) -> jax.Array:
    """Stored rows ``[B, C]`` of leaves ``leaf [B]`` (min channels: +inf where empty)."""
    return tree.nodes[tree.padded + leaf.astype(jnp.int32)]


def all_leaves(tree: SumTree) -> jax.Array:
    """All ``[num_leaves, C]`` leaf rows (for diagnostics, tests and O(N) reference checks)."""
    return tree.nodes[tree.padded : tree.padded + tree.num_leaves]


def root(tree: SumTree, channel: int) -> jax.Array:
    """Root of a channel: the total mass (sum channel) or the smallest stored value (min channel).

    Read from ``tree.roots``, a copy kept outside ``nodes``: XLA fuses a slice of ``nodes`` into
    its consumers, and when such a consumer feeds the next in-place write of ``nodes`` (IS weights
    -> loss -> |TD| -> priorities) the write can no longer be done in place, so XLA copies the
    whole tree, 16-32 MB per step at 1e6 leaves (30x the sampler's own cost on CPU).
    """
    return tree.roots[channel]


def find_rows(
    tree: SumTree, u: jax.Array, channel: int | jax.Array, unroll: bool | None = None
) -> tuple[jax.Array, jax.Array]:
    """Leaves whose prefix-sum interval of ``channel`` contains ``u [B]``, and their rows ``[B, C]``:
    one batched descent.

    ``channel`` may be a per-row ``[B]`` array (the mixture sampler descends two channels in one
    pass). Every level is one gather and a ``jnp.where`` over the whole batch, no control flow. The
    descent never enters a zero-mass child: if the chosen side is empty (which can only happen
    through rounding when ``u`` is at an interval edge, or ``u >= total``) it takes the sibling. So
    whenever the root mass is > 0 the returned leaf has mass > 0, which also means it is a stored,
    non-padding leaf. With an empty channel the result is meaningless (callers gate on it).

    The rows come out of the descent because a second gather from ``tree.nodes`` depending on
    its result makes XLA copy the whole tree before the step's in-place write (module docstring).
    """
    chex.assert_rank(u, 1)
    channel = jnp.broadcast_to(jnp.asarray(channel, jnp.int32), u.shape)
    pairs = tree.nodes.reshape(-1, 2, tree.num_channels)  # pairs[k] = children of node k
    rows = jnp.arange(u.shape[0])

    def level(_, carry):
        node, u, _ = carry
        children = pairs[node]  # [B, 2, C]
        left_mass, right_mass = children[rows, 0, channel], children[rows, 1, channel]
        go_right = ((u >= left_mass) & (right_mass > 0)) | (left_mass <= 0)
        chosen = jnp.where(go_right[:, None], children[:, 1], children[:, 0])
        return 2 * node + go_right, jnp.where(go_right, u - left_mass, u), chosen

    start = (
        jnp.ones(u.shape, jnp.int32),
        u,
        jnp.broadcast_to(tree.roots, (u.shape[0], tree.num_channels)),
    )
    node, _, row = _levels(level, start, tree.depth, unroll)
    return node - tree.padded, row


def find(tree: SumTree, u: jax.Array, channel: int | jax.Array, unroll: bool | None = None) -> jax.Array:
    """The leaves of :func:`find_rows`."""
    return find_rows(tree, u, channel, unroll)[0]


def stratified_uniforms(rng: jax.Array, batch_size: int) -> jax.Array:
    """``[B]`` draws in [0, 1), one uniform in each of B equal segments (Schaul et al.'s strata)."""
    return (jnp.arange(batch_size, dtype=jnp.float32) + jax.random.uniform(rng, (batch_size,))) / batch_size


def scale_to_mass(fraction: jax.Array, total: jax.Array) -> jax.Array:
    """``fraction * total`` clamped below ``total`` so rounding can never land past the last leaf."""
    return jnp.minimum(fraction * total, jnp.nextafter(total, jnp.float32(0)))


def stratified_sample(
    tree: SumTree, rng: jax.Array, batch_size: int, channel: int, unroll: bool | None = None
) -> jax.Array:
    """``[B]`` leaves drawn with probability proportional to ``channel``, stratified."""
    total = root(tree, channel)
    return find(tree, scale_to_mass(stratified_uniforms(rng, batch_size), total), channel, unroll)


def rebuild(tree: SumTree) -> SumTree:
    """Recompute every internal node from the leaves. O(P); the batched writes never need it, it is
    the reference for ``consistency_error`` and a repair for a tree whose leaves were edited."""
    nodes = tree.nodes
    size = tree.padded
    while size > 1:
        children = nodes[size : 2 * size].reshape(size // 2, 2, tree.num_channels)
        nodes = nodes.at[size // 2 : size].set(_combine(tree, children[:, 0], children[:, 1]))
        size //= 2
    return tree.replace(nodes=nodes, roots=nodes[1])


def consistency_error(tree: SumTree) -> jax.Array:
    """Largest ``|stored - rebuilt|`` over internal nodes and ``roots`` (0 for a consistent tree;
    inf == inf)."""
    stored = jnp.concatenate([tree.nodes[1 : tree.padded], tree.roots[None]])
    rebuilt = rebuild(tree)
    rebuilt = jnp.concatenate([rebuilt.nodes[1 : tree.padded], rebuilt.roots[None]])
    diff = jnp.where(stored == rebuilt, 0.0, jnp.abs(stored - rebuilt))
    return jnp.max(jnp.nan_to_num(diff, nan=jnp.inf), initial=0.0)
