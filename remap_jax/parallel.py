"""Data parallelism over a device mesh (``jax.sharding``), the same code on one device.

A program's state keeps its *global* layout whatever the number of shards: env batches and the
replay buffer's rows have their full leading size (shard ``i`` owns the ``i``-th contiguous
block), parameters and counters are single copies (a buffer's ``size`` / ``insert_pos`` count
the rows of each block, equal on every shard).
:func:`map_shards` runs a per-shard function over ``data_shards`` slices of the leading axis of
the arguments marked sharded (and whole copies of the others), as the stage's
:class:`~remap_jax.config.ParallelConfig` (its config's field ``parallel``) says:

* ``placement = "devices"``: ``jax.shard_map`` over a 1-D mesh of ``data_shards``
  devices with axis :data:`AXIS`; sharded leaves are split along it (``P("data")``), the others
  replicated (``P()``).
* ``placement = "vmap"``: the same shards as a ``jax.vmap`` with ``axis_name=AXIS`` on
  one device, so the collectives mean the same and the numbers agree with the devices run
  (up to float reduction order): this is what the CPU tests compare.

Inside, per-shard code reduces across shards with :func:`mean` / :func:`total` (``lax.pmean`` /
``psum`` over :data:`AXIS`, a no-op for an unsharded config) and draws per-shard randomness
with :func:`shard_key`.  Outputs marked replicated must be equal on every shard (parameters
updated from averaged gradients, averaged metrics); under ``vmap`` shard 0's copy is returned.

:func:`map_members` spreads the members of a sweep (a leading axis of every argument) over the
devices of a mesh axis ``"sweep"``, the members of one device vmapped.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import PartitionSpec as P

from remap_jax.config import ConfigError, ParallelConfig, SACConfig

AXIS = "data"
SWEEP_AXIS = "sweep"


def sharded(cfg: ParallelConfig) -> bool:
    """Whether ``cfg`` runs a stage's envs, replay and batches as data-parallel shards."""
    return cfg.data_shards > 1 or cfg.placement == "vmap"


def per_shard(sac: SACConfig, cfg: ParallelConfig) -> SACConfig:
    """The SAC config one of ``cfg``'s shards runs: ``num_envs``, ``batch_size`` and
    ``replay_size`` of ``sac`` divided."""
    d = cfg.data_shards
    return dataclasses.replace(sac, num_envs=sac.num_envs // d, batch_size=sac.batch_size // d, replay_size=sac.replay_size // d)


def check_devices(cfg: Any, prefix: str = "") -> None:
    """Every :class:`ParallelConfig` inside ``cfg`` (a config dataclass, nested, or a tuple of
    them) that puts its shards on devices asks for no more than jax sees: the check that depends
    on the machine, run by the command lines before a run directory is made."""
    if isinstance(cfg, ParallelConfig):
        if cfg.placement == "devices" and cfg.data_shards > 1:
            mesh(cfg.data_shards, field=f"{prefix}data_shards")
    elif isinstance(cfg, (tuple, list)):
        for i, c in enumerate(cfg):
            check_devices(c, f"{prefix}{i}.")
    elif dataclasses.is_dataclass(cfg) and not isinstance(cfg, type):
        for f in dataclasses.fields(cfg):
            check_devices(getattr(cfg, f.name), f"{prefix}{f.name}.")


def mesh(n: int, axis: str = AXIS, field: str = "parallel.data_shards") -> jax.sharding.Mesh:
    """A 1-D mesh of the first ``n`` devices, or a clear error when there are fewer."""
    devices = jax.devices()
    if len(devices) < n:
        raise ConfigError(field, n, f"at most the {len(devices)} {devices[0].platform} device(s) jax sees (or placement='vmap')")
    # an Auto axis (not make_mesh's default Explicit): jit moves inputs onto the mesh as needed,
    # e.g. a state restored from a checkpoint onto one device
    return jax.sharding.Mesh(np.array(devices[:n]), (axis,))


def mean(x: Any, cfg: ParallelConfig) -> Any:
    """Mean over shards (``lax.pmean``) of every leaf; identity when unsharded."""
    return jax.lax.pmean(x, AXIS) if sharded(cfg) else x


def total(x: Any, cfg: ParallelConfig) -> Any:
    """Sum over shards (``lax.psum``) of every leaf; identity when unsharded."""
    return jax.lax.psum(x, AXIS) if sharded(cfg) else x


def shard_key(key: jax.Array, cfg: ParallelConfig) -> jax.Array:
    """A key of this shard's own (``key`` folded with the shard index); ``key`` when unsharded."""
    return jax.random.fold_in(key, jax.lax.axis_index(AXIS)) if sharded(cfg) else key


def map_shards(fn: Callable, cfg: ParallelConfig, in_sharded: Sequence[Any], out_sharded: Any) -> Callable:
    """``fn`` (per-shard, written with :func:`mean` / :func:`total`) over ``cfg.data_shards``
    shards.  ``in_sharded`` / ``out_sharded`` are pytree prefixes of the arguments / output with
    ``True`` where the leaves are split along their leading axis and ``False`` where they are
    whole copies.  Unsharded configs get ``fn`` itself."""
    if not sharded(cfg):
        return fn
    d = cfg.data_shards
    if cfg.placement == "devices":

        def spec(flags):
            return jax.tree_util.tree_map(lambda f: P(AXIS) if f else P(), flags)

        # check_vma=False: no collective is inserted for us (gradients of replicated parameters
        # stay per shard until `mean`), exactly as under vmap below
        specs = tuple(spec(f) for f in in_sharded)
        return jax.shard_map(fn, mesh=mesh(d), in_specs=specs, out_specs=spec(out_sharded), check_vma=False)

    def split(flags, tree):
        return _by_prefix(flags, tree, lambda x: x.reshape(d, x.shape[0] // d, *x.shape[1:]), lambda x: x)

    def join(flags, tree):
        return _by_prefix(flags, tree, lambda x: x.reshape(d * x.shape[1], *x.shape[2:]), lambda x: x[0])

    def mapped(*args):
        args = tuple(split(f, a) for f, a in zip(in_sharded, args, strict=True))
        axes = tuple(jax.tree_util.tree_map(lambda f: 0 if f else None, f) for f in in_sharded)
        return join(out_sharded, jax.vmap(fn, in_axes=axes, axis_name=AXIS, axis_size=d)(*args))

    return mapped


def map_members(fn: Callable, n_members: int, n_devices: int) -> Callable:
    """``jax.vmap(fn)`` over a leading member axis of every argument and output, the members
    spread over ``n_devices`` devices (``n_members`` must be a multiple; pad the grid)."""
    if n_members % n_devices:
        raise ConfigError("sweep.devices", n_devices, f"a divisor of the number of members ({n_members})")
    vf = jax.vmap(fn)
    if n_devices == 1:
        return vf
    # members never communicate; check_vma=False spares the programs' scans a varying-type annotation
    m = mesh(n_devices, SWEEP_AXIS, "sweep.devices")
    return jax.shard_map(vf, mesh=m, in_specs=P(SWEEP_AXIS), out_specs=P(SWEEP_AXIS), check_vma=False)


def _by_prefix(flags: Any, tree: Any, if_true: Callable, if_false: Callable) -> Any:
    """Apply ``if_true`` / ``if_false`` to the leaves of ``tree`` under each flag of the prefix ``flags``."""
    return jax.tree_util.tree_map(lambda f, sub: jax.tree_util.tree_map(if_true if f else if_false, sub), flags, tree)


def pad_members(tree: Any, n: int) -> Any:
    """Repeat the last member so the leading axis reaches ``n`` (results of the copies are dropped)."""
    return jax.tree_util.tree_map(lambda x: jnp.concatenate([x, jnp.repeat(x[-1:], n - x.shape[0], axis=0)]) if n > x.shape[0] else x, tree)


def finite_members(tree: Any, n: int) -> np.ndarray:
    """``(n,)`` bool: the members (leading axis of every leaf) whose floating leaves of ``tree``
    are all finite.  A non-finite loss spoils a member's parameters for good, so their state
    judges the whole run; one definition of a diverged sweep member."""
    leaves = [x for x in jax.tree_util.tree_leaves(tree) if jnp.issubdtype(x.dtype, jnp.floating)]
    return np.logical_and.reduce([np.isfinite(np.asarray(x)).reshape(n, -1).all(1) for x in leaves])
