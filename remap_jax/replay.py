"""A jittable ring-buffer replay memory over any transition pytree, on the device.

``init(example, capacity)`` allocates zeros shaped like one transition; ``add`` writes a batch
of transitions (leading axis) at the insert position, wrapping around; ``sample`` draws
uniformly from the filled part.  Everything is a pure function of a :class:`ReplayState`, so
the buffer lives inside ``lax.scan`` and ``vmap`` (one buffer per sweep member).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp


class ReplayState(NamedTuple):
    data: Any  # pytree, every leaf (capacity, ...)
    insert_pos: jax.Array  # int32, next row to write
    size: jax.Array  # int32, rows filled (<= capacity)


def init(example: Any, capacity: int) -> ReplayState:
    """An empty buffer for transitions shaped like ``example`` (one transition, no batch axis)."""
    if capacity <= 0:
        raise ValueError(f"replay capacity must be > 0, got {capacity}")
    data = jax.tree_util.tree_map(lambda x: jnp.zeros((capacity, *jnp.shape(x)), jnp.asarray(x).dtype), example)
    return ReplayState(data, jnp.int32(0), jnp.int32(0))


def capacity(state: ReplayState) -> int:
    return jax.tree_util.tree_leaves(state.data)[0].shape[0]


def add(state: ReplayState, batch: Any) -> ReplayState:
    """Write ``batch`` (every leaf with the same leading size B <= capacity), wrapping around."""
    cap = capacity(state)
    b = jax.tree_util.tree_leaves(batch)[0].shape[0]
    if b > cap:
        raise ValueError(f"a batch of {b} transitions does not fit a replay buffer of {cap}")
    idx = (state.insert_pos + jnp.arange(b)) % cap
    data = jax.tree_util.tree_map(lambda d, x: d.at[idx].set(x.astype(d.dtype)), state.data, batch)
    return ReplayState(data, (state.insert_pos + b) % cap, jnp.minimum(state.size + b, cap))


def sample(state: ReplayState, key: jax.Array, batch_size: int) -> Any:
    """``batch_size`` transitions drawn uniformly (with replacement) from the filled rows."""
    return gather(state, sample_index(state, key, batch_size))


def sample_index(state: ReplayState, key: jax.Array, batch_size: int) -> jax.Array:
    """The row indices :func:`sample` draws: uniform (with replacement) over the filled rows."""
    return jax.random.randint(key, (batch_size,), 0, jnp.maximum(state.size, 1))


def gather(state: ReplayState, idx: jax.Array) -> Any:
    """The rows at ``idx`` (any shape: the leaves get it as their leading axes)."""
    return jax.tree_util.tree_map(lambda d: d[idx], state.data)


def age(state: ReplayState, idx: jax.Array) -> jax.Array:
    """How many rows were written after row ``idx`` (0: the newest); a row whose age is at least
    ``size`` holds nothing yet."""
    return (state.insert_pos - 1 - idx) % capacity(state)


def add_masked(state: ReplayState, batch: Any, mask: jax.Array) -> ReplayState:
    """Write only the rows of ``batch`` where ``mask`` is true, packed in order at the insert
    position (rows left out are dropped, not written); jittable with a traced mask."""
    cap = capacity(state)
    mask = jnp.asarray(mask, bool)
    offset = jnp.cumsum(mask) - 1
    idx = jnp.where(mask, (state.insert_pos + offset) % cap, cap)  # index `cap` is out of bounds: dropped
    n = jnp.sum(mask).astype(jnp.int32)
    data = jax.tree_util.tree_map(lambda d, x: d.at[idx].set(x.astype(d.dtype), mode="drop"), state.data, batch)
    return ReplayState(data, (state.insert_pos + n) % cap, jnp.minimum(state.size + n, cap))
