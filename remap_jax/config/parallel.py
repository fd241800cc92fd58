"""The data-parallel config that every stage which shards reads (:mod:`remap_jax.parallel`) and
its validators: the config alone, and the sizes a stage splits over its shards."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Literal, get_args

from envs.config import ConfigError, _one_of, _positive_ints
from remap_jax.config.sac import SACConfig

Placement = Literal["devices", "vmap"]  # ParallelConfig.placement
PLACEMENTS: tuple[str, ...] = get_args(Placement)


@dataclass(frozen=True)
class ParallelConfig:
    """How a stage runs data-parallel: one per stage config (its field ``parallel``), read by
    every program of the stage (its SAC, the meta stage's VAE and DPMM, the curriculum's episode
    counts)."""

    # data parallelism (remap_jax.parallel): envs, replay and each batch split `data_shards`
    # ways along the mesh axis "data", parameters replicated, gradients averaged across shards;
    # "devices" puts one shard per device, "vmap" runs the shards vmapped on one device (the
    # same numbers, for tests and for checking a multi-device config on one device)
    data_shards: int = 1
    placement: Placement = "devices"


# no shards, one device: the default of the programs' argument ``parallel`` (make_agent, make_train)
UNSHARDED = ParallelConfig()


def validate_parallel(cfg: ParallelConfig, prefix: str = "parallel") -> None:
    """``data_shards`` an integer > 0 (an int32), ``placement`` one of :data:`PLACEMENTS`."""
    _positive_ints(prefix, cfg, ("data_shards",))
    _one_of(f"{prefix}.placement", cfg.placement, PLACEMENTS)


def validate_split(cfg: ParallelConfig, sizes: Mapping[str, int], prefix: str = "") -> None:
    """Each of ``sizes`` (``{field path: value}`` in the config at ``prefix`` that holds ``cfg``
    as its ``parallel``; ``""``: the top level) a multiple of ``cfg.data_shards``, so that every
    shard takes an equal share (``cfg`` already passed :func:`validate_parallel`)."""
    at = f"{prefix}." if prefix else ""
    for name, value in sizes.items():
        if value % cfg.data_shards:
            raise ConfigError(f"{at}{name}", value, f"a multiple of {at}parallel.data_shards={cfg.data_shards}")


def validate_sac_split(sac: SACConfig, cfg: ParallelConfig, prefix: str = "") -> None:
    """The envs and the batch of ``sac`` (the ``sac`` beside ``parallel`` in the config at
    ``prefix``) split evenly into ``cfg``'s shards (:func:`validate_split`)."""
    validate_split(cfg, {"sac.num_envs": sac.num_envs, "sac.batch_size": sac.batch_size}, prefix)
