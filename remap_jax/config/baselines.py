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


BASELINE_METHODS: tuple[str, ...] = ("pearl",)  # built so far; RL2, CEMRL and MELTS are to come (docs/choices.md, "Baselines")


@dataclass(frozen=True)
class BaselineRunConfig:
    """A baseline trained on one body (``baseline_train.py``): the method's config, how long, and
    how it is scored: ``deploy``'s seeds, episodes per task and records (its high-level steps),
    a record every ``record_every`` env steps (the shared time axis: a ReMAP record is a stride
    of the deployment, about 8 env steps)."""

    pearl: PearlConfig
    total_steps: int  # vectorized env steps after the prefill
    chunk_steps: int
    deploy: DeployConfig = field(default_factory=DeployConfig)
    record_every: int = 8
    checkpoint_every: int = 10  # chunks
    method: str = "pearl"  # one of BASELINE_METHODS
