"""The SAC learner's config (the high-level policy, each body's controller, SAC alone) and its
validator."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, get_args

from envs.config import ConfigError, _nonneg, _one_of, _positive_ints

# the choices of the string fields: each once, as the field's type and as the tuple that
# validation, the CLIs and the networks check against
PrefillPolicy = Literal["uniform", "initial"]  # SACConfig.prefill_policy
StdHead = Literal["tanh_log_std", "softplus"]  # SACConfig.std_head (sac.networks.Actor)
ComputeDtype = Literal["float32", "bfloat16"]  # SACConfig.compute_dtype (sac.networks.MLP)
PREFILL_POLICIES: tuple[str, ...] = get_args(PrefillPolicy)
STD_HEADS: tuple[str, ...] = get_args(StdHead)
COMPUTE_DTYPES: tuple[str, ...] = get_args(ComputeDtype)


@dataclass(frozen=True)
class SACConfig:
    """Static part of SAC (shapes and loop sizes); how a stage shards it is the stage's
    :class:`~remap_jax.config.parallel.ParallelConfig`."""

    hidden: tuple[int, ...] = (256, 256)
    num_envs: int = 16
    batch_size: int = 256
    replay_size: int = 100_000
    prefill_steps: int = 1_000  # env steps per env before learning starts
    # the prefill's actions: "uniform" on [-1, 1], or "initial", the untrained policy's samples (brax's SAC)
    prefill_policy: PrefillPolicy = "uniform"
    grad_updates_per_step: int = 1
    normalize_observations: bool = False
    # > 0: the normalised observations clipped to +-obs_clip (as SB3's VecNormalize, 10 there);
    # 0: not clipped (brax's SAC).  A dimension constant so far (a command channel no episode
    # has used yet) has a std of 1e-6, so its first nonzero value comes out about 1e6
    obs_clip: float = 0.0
    update_unroll: int = 1  # lax.scan unroll of the grad_updates_per_step loop (speed only)
    flat_optimizer: bool = False  # Adam over raveled parameters (optax.flatten; speed only, other opt-state layout)
    stacked_critics: bool = False  # the twin critics as one vmapped ensemble (batched matmuls; speed only, other parameter layout)
    # the actor's std from its raw output (sac.networks.Actor): "tanh_log_std" or brax's "softplus"
    std_head: StdHead = "tanh_log_std"
    # --- the recipe options of massively parallel training (FastTD3 / FastSAC; docs/choices.md)
    critic_hidden: tuple[int, ...] | None = None  # the critics' widths (None: `hidden`, the actor's)
    critic_layer_norm: bool = False  # LayerNorm before each hidden ReLU of the critics
    # > 0: distributional (C51) critics, a categorical distribution over `num_atoms` returns
    # evenly spaced on [v_min, v_max] (sac.losses.categorical_critic_loss); 0: scalar Q
    num_atoms: int = 0
    v_min: float = -100.0
    v_max: float = 100.0
    # the actor and the temperature step on every policy_delay-th update only (TD3's delay),
    # the critics on every one; grad_updates_per_step must be a multiple of it
    policy_delay: int = 1
    weight_decay: float = 0.0  # > 0: AdamW's decoupled weight decay for the actor and critics
    fixed_alpha: bool = False  # the temperature stays at SACHParams.init_alpha (the authors': 0.2)
    compute_dtype: ComputeDtype = "float32"  # the networks' matmuls (parameters stay float32)


def validate_sac(cfg: SACConfig, prefix: str = "sac") -> None:
    _positive_ints(prefix, cfg, ("num_envs", "batch_size", "replay_size", "grad_updates_per_step", "update_unroll"))
    _nonneg(f"{prefix}.prefill_steps", cfg.prefill_steps)
    if not cfg.hidden or any(h <= 0 for h in cfg.hidden):
        raise ConfigError(f"{prefix}.hidden", cfg.hidden, "a non-empty tuple of positive widths")
    _one_of(f"{prefix}.prefill_policy", cfg.prefill_policy, PREFILL_POLICIES)
    _one_of(f"{prefix}.std_head", cfg.std_head, STD_HEADS)
    _one_of(f"{prefix}.compute_dtype", cfg.compute_dtype, COMPUTE_DTYPES)
    if cfg.critic_hidden is not None and (not cfg.critic_hidden or any(not isinstance(h, int) or h <= 0 for h in cfg.critic_hidden)):
        raise ConfigError(f"{prefix}.critic_hidden", cfg.critic_hidden, "None (the actor's widths) or a non-empty tuple of positive widths")
    if not isinstance(cfg.num_atoms, int) or cfg.num_atoms < 0 or cfg.num_atoms == 1:
        raise ConfigError(f"{prefix}.num_atoms", cfg.num_atoms, "0 (a scalar critic) or an integer >= 2 (C51 atoms)")
    if cfg.num_atoms and not (math.isfinite(cfg.v_min) and math.isfinite(cfg.v_max) and cfg.v_min < cfg.v_max):
        raise ConfigError(f"{prefix}.v_min/v_max", (cfg.v_min, cfg.v_max), "finite returns with v_min < v_max")
    if not isinstance(cfg.policy_delay, int) or cfg.policy_delay < 1 or cfg.grad_updates_per_step % cfg.policy_delay:
        raise ConfigError(
            f"{prefix}.policy_delay",
            cfg.policy_delay,
            f"an integer >= 1 dividing {prefix}.grad_updates_per_step={cfg.grad_updates_per_step}",
        )
    _nonneg(f"{prefix}.weight_decay", cfg.weight_decay)
    _nonneg(f"{prefix}.obs_clip", cfg.obs_clip)
    if cfg.replay_size < cfg.batch_size:
        raise ConfigError(f"{prefix}.replay_size", cfg.replay_size, f">= {prefix}.batch_size={cfg.batch_size}")
    if cfg.replay_size % cfg.num_envs:
        raise ConfigError(f"{prefix}.replay_size", cfg.replay_size, f"a multiple of {prefix}.num_envs={cfg.num_envs}")
