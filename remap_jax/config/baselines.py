"""The baselines' configs (:mod:`remap_jax.baselines`) and their validators."""

from __future__ import annotations

from dataclasses import dataclass, field

from envs.config import ConfigError, EnvConfig, env_config, validate_env
from remap_jax.config.deploy import DeployConfig
from remap_jax.config.sac import SACConfig, validate_sac


@dataclass(frozen=True)
class PearlConfig:
    """PEARL on one body (:mod:`remap_jax.baselines.pearl`): SAC over ``(s, z)`` with ``z`` from
    a permutation-invariant encoder of the episode's last ``context_len`` transitions."""

    env: EnvConfig = field(default_factory=lambda: env_config("halfcheetah"))
    sac: SACConfig = field(default_factory=lambda: SACConfig(hidden=(300, 300, 300)))  # PEARL's net_size 300
    latent_dim: int = 5  # PEARL's latent_size on its locomotion tasks
    context_len: int = 32  # transitions of the current episode the posterior is formed from
    encoder_hidden: tuple[int, ...] = (200, 200, 200)


def validate_pearl(cfg: PearlConfig, prefix: str = "pearl") -> None:
    validate_env(cfg.env, f"{prefix}.env")
    validate_sac(cfg.sac, f"{prefix}.sac")
    for name in ("latent_dim", "context_len"):
        if not isinstance(getattr(cfg, name), int) or getattr(cfg, name) <= 0:
            raise ConfigError(f"{prefix}.{name}", getattr(cfg, name), "an integer > 0")
    if not cfg.encoder_hidden or any(not isinstance(h, int) or h <= 0 for h in cfg.encoder_hidden):
        raise ConfigError(f"{prefix}.encoder_hidden", cfg.encoder_hidden, "one or more integers > 0")
    if cfg.sac.replay_size % cfg.sac.num_envs:
        # a row's context is read from the rows of its env before it, num_envs rows apart
        raise ConfigError(f"{prefix}.sac.replay_size", cfg.sac.replay_size, f"a multiple of sac.num_envs ({cfg.sac.num_envs})")


@dataclass(frozen=True)
class RL2Config:
    """RL2 on one body (:mod:`remap_jax.baselines.rl2`): recurrent PPO over trials of
    ``episodes_per_trial`` episodes of one task."""

    env: EnvConfig = field(default_factory=lambda: env_config("halfcheetah"))
    num_envs: int = 128
    episodes_per_trial: int = 2  # RL2's trials on its locomotion tasks
    hidden: int = 256  # the GRU's width
    head_hidden: tuple[int, ...] = (256,)
    rollout_len: int = 64  # env steps per env between updates
    epochs: int = 4  # PPO epochs per rollout
    minibatches: int = 4  # over the envs (each keeps its whole sequence)
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip: float = 0.2
    lr: float = 3e-4
    value_coef: float = 0.5
    entropy_coef: float = 0.0
    max_grad_norm: float = 0.5


def validate_rl2(cfg: RL2Config, prefix: str = "rl2") -> None:
    validate_env(cfg.env, f"{prefix}.env")
    for name in ("num_envs", "episodes_per_trial", "hidden", "rollout_len", "epochs", "minibatches"):
        if not isinstance(getattr(cfg, name), int) or getattr(cfg, name) <= 0:
            raise ConfigError(f"{prefix}.{name}", getattr(cfg, name), "an integer > 0")
    if cfg.num_envs % cfg.minibatches:
        raise ConfigError(f"{prefix}.minibatches", cfg.minibatches, f"a divisor of num_envs ({cfg.num_envs})")
    if not cfg.head_hidden or any(not isinstance(h, int) or h <= 0 for h in cfg.head_hidden):
        raise ConfigError(f"{prefix}.head_hidden", cfg.head_hidden, "one or more integers > 0")
    for name, low, high in (("gamma", 0.0, 1.0), ("gae_lambda", 0.0, 1.0), ("clip", 0.0, 1.0), ("lr", 0.0, 1.0)):
        v = getattr(cfg, name)
        if not (low < v <= high) or (name == "gamma" and v >= 1.0):
            raise ConfigError(f"{prefix}.{name}", v, f"a number in ({low:g}, {high:g}{')' if name == 'gamma' else ']'}")
    for name in ("value_coef", "entropy_coef", "max_grad_norm"):
        if not getattr(cfg, name) >= 0.0:
            raise ConfigError(f"{prefix}.{name}", getattr(cfg, name), "a number >= 0")


BASELINE_METHODS: tuple[str, ...] = ("pearl", "rl2")  # built so far; CEMRL and MELTS are to come (docs/choices.md, "Baselines")


@dataclass(frozen=True)
class BaselineRunConfig:
    """A baseline trained on one body (``baseline_train.py``): the methods' configs (``method``
    picks one; the other is not used), how long, and how it is scored: ``deploy``'s seeds,
    episodes per task and records (its high-level steps), a record every ``record_every`` env
    steps (the shared time axis: a ReMAP record is a stride of the deployment, about 8 env
    steps)."""

    pearl: PearlConfig
    rl2: RL2Config
    total_steps: int  # vectorized env steps (after PEARL's prefill; for RL2 chunk_steps is a multiple of rl2.rollout_len)
    chunk_steps: int
    deploy: DeployConfig = field(default_factory=DeployConfig)
    record_every: int = 8
    checkpoint_every: int = 10  # chunks
    method: str = "pearl"  # one of BASELINE_METHODS
