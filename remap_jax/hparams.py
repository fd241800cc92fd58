"""The sweepable hyperparameters: ``flax.struct.dataclass`` pytrees of JAX scalars, passed to a
jitted program as an argument, so a sweep over them is one ``jax.vmap``.  Their ranges are
:data:`remap_jax.config.HP_RANGES`; :mod:`remap_jax.config` hands these classes on by name
(loading this module, and JAX, only then)."""

from __future__ import annotations

from dataclasses import fields
from typing import NamedTuple

import jax.numpy as jnp
from flax import struct

from remap_jax.config import META_HP_NAMES, SAC_HP_NAMES


@struct.dataclass
class SACHParams:
    """Sweepable SAC hyperparameters (JAX scalars, vmappable)."""

    lr_actor: jnp.ndarray
    lr_critic: jnp.ndarray
    lr_alpha: jnp.ndarray
    gamma: jnp.ndarray
    tau: jnp.ndarray
    target_entropy_scale: jnp.ndarray  # target entropy = scale * (-action_dim)
    init_alpha: jnp.ndarray

    @classmethod
    def default(cls, **kw: float) -> SACHParams:
        vals = dict(lr_actor=3e-4, lr_critic=3e-4, lr_alpha=3e-4, gamma=0.99, tau=0.005, target_entropy_scale=1.0, init_alpha=1.0)
        vals.update(kw)
        return cls(**{k: jnp.asarray(v, jnp.float32) for k, v in vals.items()})


@struct.dataclass
class DPMMHParams:
    """Sweepable DPMM hyperparameters."""

    alpha: jnp.ndarray  # DP concentration

    @classmethod
    def default(cls, alpha: float = 5.0) -> DPMMHParams:
        return cls(alpha=jnp.asarray(alpha, jnp.float32))


@struct.dataclass
class MetaHParams:
    """Sweepable weights of the task-inference loss (paper eq. `rec_loss`)."""

    lr_vae: jnp.ndarray
    lambda_s: jnp.ndarray
    lambda_r: jnp.ndarray
    lambda_y: jnp.ndarray
    beta_kl: jnp.ndarray
    lambda_m: jnp.ndarray  # the target head's MSE (MetaConfig.target_head; no effect without it)

    @classmethod
    def default(cls, **kw: float) -> MetaHParams:
        # lambda_y 0.5, not the authors' 0.05: docs/choices.md (our state and reward terms are 10-100x smaller)
        vals = dict(lr_vae=3e-4, lambda_s=1 / 3, lambda_r=1 / 3, lambda_y=0.5, beta_kl=1e-3, lambda_m=1.0)
        vals.update(kw)
        return cls(**{k: jnp.asarray(v, jnp.float32) for k, v in vals.items()})


class MetaStageHParams(NamedTuple):
    """The meta stage's sweepable hyperparameters, all three (task inference, high-level SAC,
    DPMM): the ``hp`` of :func:`remap_jax.meta.make_meta`'s program, swept or not."""

    meta: MetaHParams
    sac: SACHParams
    dpmm: DPMMHParams

    @classmethod
    def default(cls) -> MetaStageHParams:
        return cls(MetaHParams.default(), SACHParams.default(), DPMMHParams.default())


@struct.dataclass
class PearlHParams:
    """Sweepable settings of PEARL's task inference (:mod:`remap_jax.baselines.pearl`)."""

    lr_encoder: jnp.ndarray
    kl_weight: jnp.ndarray  # the KL to N(0, I) beside the critic loss (PEARL's kl_lambda)

    @classmethod
    def default(cls, **kw: float) -> PearlHParams:
        vals = dict(lr_encoder=3e-4, kl_weight=0.1)  # PEARL's context_lr and kl_lambda
        vals.update(kw)
        return cls(**{k: jnp.asarray(v, jnp.float32) for k, v in vals.items()})


class PearlStageHParams(NamedTuple):
    """PEARL's sweepable hyperparameters: its task inference's and its SAC's."""

    pearl: PearlHParams
    sac: SACHParams

    @classmethod
    def default(cls) -> PearlStageHParams:
        return cls(PearlHParams.default(), SACHParams.default())


if tuple(f.name for f in fields(SACHParams)) != SAC_HP_NAMES:
    raise ImportError(f"config.SAC_HP_NAMES {SAC_HP_NAMES} differs from SACHParams' fields")
if (*(f.name for f in fields(MetaHParams)), "dpmm_alpha") != META_HP_NAMES:
    raise ImportError(f"config.META_HP_NAMES {META_HP_NAMES} differs from MetaHParams' fields and dpmm_alpha")
