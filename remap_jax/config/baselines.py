"""The baselines' configs (:mod:`remap_jax.baselines`) and their validators."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from envs.config import TASK_NAMES, ConfigError, EnvConfig, _one_of, _positive_ints, env_config, validate_env
from remap_jax.config.deploy import DeployConfig, validate_deploy
from remap_jax.config.meta import DPMMConfig, validate_dpmm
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


@dataclass(frozen=True)
class LatentConfig:
    """CEMRL or MELTS on one body (:mod:`remap_jax.baselines.latent`): the meta stage's task
    inference (a GRU encoder over the episode's last ``context_len`` entries ``(x, v, r, x', v')``
    of the body's abstract state, a decoder, the prior ``dpmm``) trained on the body, SAC over
    ``(s, z)``; the prior refitted every ``refit_every`` env steps on the posterior samples of
    ``latent_buffer_size`` replay contexts.  The sizes are the meta stage's (its ``MetaConfig``)."""

    env: EnvConfig = field(default_factory=lambda: env_config("halfcheetah"))
    sac: SACConfig = field(default_factory=SACConfig)
    context_len: int = 48
    latent_dim: int = 4
    gru_hidden: int = 25
    decoder_hidden: int = 35
    latent_buffer_size: int = 4096
    refit_every: int = 100  # vectorized env steps between refits of the prior
    dpmm: DPMMConfig = field(default_factory=DPMMConfig)


def cemrl_config(env: EnvConfig, **kw) -> LatentConfig:
    """CEMRL (Bing et al. 2022): a Gaussian mixture of a fixed number of components, one per
    task of the suite (the setting the paper credits it with: "when the predefined number of
    mixture components matches the underlying task structure")."""
    dpmm = kw.pop("dpmm", DPMMConfig())
    return LatentConfig(
        env, dpmm=dataclasses.replace(dpmm, prior="gmm", gmm_k=len(TASK_NAMES), k_max=max(dpmm.k_max, len(TASK_NAMES))), **kw
    )


def melts_config(env: EnvConfig, **kw) -> LatentConfig:
    """MELTS: the Dirichlet-process mixture with birth and merge moves, ReMAP's prior."""
    dpmm = kw.pop("dpmm", DPMMConfig())
    return LatentConfig(env, dpmm=dataclasses.replace(dpmm, prior="dpmm"), **kw)


def validate_latent(cfg: LatentConfig, prefix: str = "latent") -> None:
    validate_env(cfg.env, f"{prefix}.env")
    validate_sac(cfg.sac, f"{prefix}.sac")
    _positive_ints(prefix, cfg, ("context_len", "latent_dim", "gru_hidden", "decoder_hidden", "latent_buffer_size", "refit_every"))
    validate_dpmm(cfg.dpmm, f"{prefix}.dpmm")
    if cfg.latent_buffer_size % cfg.dpmm.num_batches:
        raise ConfigError(
            f"{prefix}.latent_buffer_size", cfg.latent_buffer_size, f"a multiple of {prefix}.dpmm.num_batches={cfg.dpmm.num_batches}"
        )
    if cfg.sac.replay_size % cfg.sac.num_envs:
        # a row's context is read from the rows of its env before it, num_envs rows apart
        raise ConfigError(f"{prefix}.sac.replay_size", cfg.sac.replay_size, f"a multiple of sac.num_envs ({cfg.sac.num_envs})")


BASELINE_METHODS: tuple[str, ...] = ("pearl", "rl2", "cemrl", "melts")


@dataclass(frozen=True)
class BaselineRunConfig:
    """A baseline trained on one body (``baseline_train.py``): the methods' configs (``method``
    picks one; the others are not used), how long, and how it is scored: ``deploy``'s seeds,
    episodes per task and records (its high-level steps), a record every ``record_every`` env
    steps (the shared time axis: a ReMAP record is a stride of the deployment, about 8 env
    steps); ``seeds`` training seeds run as one vmapped program (a body's MJX step is
    latency-bound on a GPU: 4096 envs of HalfCheetah step in 1.13x the time of 1024 on an H100,
    ``docs/benchmarks.md``)."""

    pearl: PearlConfig
    rl2: RL2Config
    total_steps: int  # vectorized env steps (after PEARL's prefill; for RL2 chunk_steps is a multiple of rl2.rollout_len)
    chunk_steps: int
    deploy: DeployConfig = field(default_factory=DeployConfig)
    record_every: int = 8
    checkpoint_every: int = 10  # chunks
    seeds: int = 1  # training seeds (--seed, --seed + 1, ...) as one vmapped program
    eval_every: int = 1  # chunks: the context methods' deterministic evaluation after every eval_every-th chunk and the last
    method: str = "pearl"  # one of BASELINE_METHODS
    cemrl: LatentConfig = field(default_factory=lambda: cemrl_config(env_config("halfcheetah")))
    melts: LatentConfig = field(default_factory=lambda: melts_config(env_config("halfcheetah")))


LATENT_METHODS: tuple[str, ...] = ("cemrl", "melts")  # the BaselineRunConfig fields of LatentConfig


def validate_baseline_run(cfg: BaselineRunConfig, prefix: str = "") -> None:
    """Every method's config, the scoring's, the run's counts; whole chunks in the run, and a
    chunk of the method's own units: whole PPO rollouts (RL2), whole refit periods of the prior
    (CEMRL, MELTS)."""
    p = f"{prefix}." if prefix else ""
    _one_of(f"{p}method", cfg.method, BASELINE_METHODS)
    validate_pearl(cfg.pearl, f"{p}pearl")
    validate_rl2(cfg.rl2, f"{p}rl2")
    for name in LATENT_METHODS:
        validate_latent(getattr(cfg, name), f"{p}{name}")
    validate_deploy(cfg.deploy, f"{p}deploy")
    _positive_ints(prefix or "run", cfg, ("total_steps", "chunk_steps", "record_every", "checkpoint_every", "eval_every", "seeds"))
    if cfg.total_steps % cfg.chunk_steps:
        raise ConfigError(f"{p}total_steps", cfg.total_steps, f"a multiple of {p}chunk_steps={cfg.chunk_steps}")
    if cfg.method == "rl2" and cfg.chunk_steps % cfg.rl2.rollout_len:
        raise ConfigError(
            f"{p}chunk_steps", cfg.chunk_steps, f"a multiple of {p}rl2.rollout_len={cfg.rl2.rollout_len} (whole PPO rollouts)"
        )
    if cfg.method in LATENT_METHODS and cfg.chunk_steps % getattr(cfg, cfg.method).refit_every:
        raise ConfigError(
            f"{p}chunk_steps", cfg.chunk_steps, f"a multiple of {p}{cfg.method}.refit_every={getattr(cfg, cfg.method).refit_every}"
        )
