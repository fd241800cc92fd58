"""The low-level stage's configs (a body's controller, its curriculum, a group of bodies) and
their validators (paper section `lowlevelpretrain`)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal, get_args

from envs.config import BODIES, ConfigError, EnvConfig, _increasing, _nonneg, _one_of, _positive_ints, env_config, validate_env
from remap_jax.config.parallel import ParallelConfig, validate_parallel, validate_sac_split
from remap_jax.config.sac import SACConfig, validate_sac

LowReward = Literal["squared", "absolute", "relative"]  # LowLevelConfig.reward
XObservation = Literal["absolute", "hidden_on_velocity", "relative"]  # LowLevelConfig.x_observation
LOW_REWARDS: tuple[str, ...] = get_args(LowReward)
X_OBSERVATIONS: tuple[str, ...] = get_args(XObservation)


@dataclass(frozen=True)
class CurriculumConfig:
    """Low-level curriculum as pure functions of the epoch (SPEC section 4)."""

    horizons: tuple[int, ...] = (1000,)
    horizon_epochs: tuple[int, ...] = ()  # epoch at which horizons[i+1] starts
    vel_half_until: int = 200  # E_vel
    switches: tuple[int, ...] = (0, 2, 3, 6)  # C(e) command switches per rollout
    switch_epochs: tuple[int, ...] = (100, 200, 300)
    wide_reset_from: int = -1  # E_rand, -1: never
    wide_reset_x: float = 1.0  # p_rand: root x shifted by U(-x, x) at episode start
    wide_reset_v: float = 0.5  # and its x velocity by U(-v, v)
    perf_switch_prob: float = 0.2
    perf_switch_threshold: float = 0.1


# the authors' near-target tiers (LowLevelConfig.goal_near_bonus / velocity_near_bonus), the
# `fast` preset's (docs/choices.md, "Reward default")
AUTHORS_GOAL_NEAR_BONUS = ((1.0, 0.5), (0.4, 0.7))
AUTHORS_VELOCITY_NEAR_BONUS = ((0.4, 0.35), (0.22, 0.45))


@dataclass(frozen=True)
class LowLevelConfig:
    """Low-level SMAI controller for one body (paper section `lowlevelpretrain`)."""

    env: EnvConfig = field(default_factory=lambda: env_config("halfcheetah"))
    epochs: int = 300
    rollouts_per_epoch: int = 20  # an epoch = this many finished episodes over all envs
    # paper eq. `low_level_reward`: -(Phi_u(s) - m)^2 - action_cost |a|^2; "absolute" uses
    # -|Phi_u(s) - m|; "relative" (the authors' code) -|Phi_u(s) - m| / span, where span is |m|
    # on velocity channels and, on goal channels, the distance |m - x| from where the body was
    # when the command was given, each at least `relative_floor`: about -1 a step at a
    # command's start whatever its size.  Bodies that can fall add `healthy_bonus` per step
    # alive in every form (docs/choices.md, "Reward default")
    reward: LowReward = "squared"
    relative_floor: float = 0.5  # the least span of the "relative" reward (m or m/s)
    action_cost: float = 0.05
    healthy_bonus: float = 10.0  # per step alive, bodies that can fall only (docs/choices.md, "Reward default")
    # near-target bonuses, as in the authors' present Hopper and Walker2d rewards: tiers of
    # (radius, bonus), each paying its bonus on a step ending within its radius of the command
    # (|Phi_u(s) - m| < radius: m on goal channels, m/s on velocity channels), added to any
    # tracking form; the authors' tiers: AUTHORS_GOAL_NEAR_BONUS and AUTHORS_VELOCITY_NEAR_BONUS.
    # () pays none
    goal_near_bonus: tuple[tuple[float, float], ...] = ()
    velocity_near_bonus: tuple[tuple[float, float], ...] = ()
    # progress toward the goal on goal channels: `goal_progress` x the body's speed toward m
    # ((|x - m| - |x' - m|) / dt over the step, m/s), clipped to +-`goal_progress_cap` m/s;
    # 0 pays none (docs/choices.md, "Reward default")
    goal_progress: float = 0.0
    goal_progress_cap: float = 1.0
    # first episode of each training env cut at a random length in [1, H]: episodes then end
    # spread over time rather than in waves of num_envs, so the epoch advances smoothly
    stagger_starts: bool = False
    # what the controller sees of the root's x position (low_level.controller_obs): "absolute" as
    # the body reports it; "hidden_on_velocity" 0 on velocity channels; "relative" 0 on velocity
    # channels and x - m on goal channels (docs/choices.md, "What the controller sees of x")
    x_observation: XObservation = "absolute"
    chunk_steps: int = 100  # vectorized env steps per jitted chunk (one log line, checkpoint unit)
    checkpoint_every: int = 10  # chunks
    # env-step budget (prefill included; 0: none): training ends at ``epochs`` or here, whichever
    # comes first (:func:`remap_jax.low_level.training_done`), e.g. the paper's per-body env steps
    max_env_steps: int = 0
    sac: SACConfig = field(default_factory=lambda: SACConfig(hidden=(300, 300, 300, 300)))
    # data shards (remap_jax.parallel) of the SAC program; the curriculum's epoch counts the
    # episodes of every shard
    parallel: ParallelConfig = field(default_factory=ParallelConfig)
    curriculum: CurriculumConfig = field(default_factory=CurriculumConfig)


@dataclass(frozen=True)
class LowLevelGroupConfig:
    """Several bodies' controllers trained side by side in one jitted program
    (:mod:`remap_jax.low_level_group`): each body keeps its own env, reward and curriculum; the
    SAC settings and the chunking must be the same for all, since their updates are one vmap.
    ``seeds`` independent learners per body (different initial parameters and env draws) train
    in the same program: the group's members are bodies x seeds."""

    bodies: tuple[LowLevelConfig, ...] = ()
    seeds: int = 1


def validate_curriculum(cfg: CurriculumConfig, prefix: str = "curriculum") -> None:
    if not cfg.horizons or any((not isinstance(h, int)) or h <= 0 for h in cfg.horizons):
        raise ConfigError(f"{prefix}.horizons", cfg.horizons, "a non-empty tuple of integers > 0")
    _increasing(f"{prefix}.horizons", cfg.horizons)
    if len(cfg.horizon_epochs) != len(cfg.horizons) - 1:
        raise ConfigError(
            f"{prefix}.horizon_epochs", cfg.horizon_epochs, f"{len(cfg.horizons) - 1} epochs (one per horizon after the first)"
        )
    _increasing(f"{prefix}.horizon_epochs", cfg.horizon_epochs)
    if len(cfg.switch_epochs) != len(cfg.switches) - 1:
        raise ConfigError(
            f"{prefix}.switch_epochs", cfg.switch_epochs, f"{len(cfg.switches) - 1} epochs (one per switch count after the first)"
        )
    _increasing(f"{prefix}.switch_epochs", cfg.switch_epochs)
    if any(c < 0 or c >= min(cfg.horizons) for c in cfg.switches):
        raise ConfigError(f"{prefix}.switches", cfg.switches, f"counts in [0, {min(cfg.horizons)}) (fewer switches than steps)")
    if not 0.0 <= cfg.perf_switch_prob <= 1.0:
        raise ConfigError(f"{prefix}.perf_switch_prob", cfg.perf_switch_prob, "a probability in [0, 1]")
    _nonneg(f"{prefix}.perf_switch_threshold", cfg.perf_switch_threshold)
    _nonneg(f"{prefix}.wide_reset_x", cfg.wide_reset_x)
    _nonneg(f"{prefix}.wide_reset_v", cfg.wide_reset_v)


def validate_low_level(cfg: LowLevelConfig, prefix: str = "low_level") -> None:
    validate_env(cfg.env, f"{prefix}.env")
    _one_of(f"{prefix}.env.name", cfg.env.name, BODIES)
    _positive_ints(prefix, cfg, ("epochs", "rollouts_per_epoch", "chunk_steps", "checkpoint_every"))
    _one_of(f"{prefix}.reward", cfg.reward, LOW_REWARDS)
    _one_of(f"{prefix}.x_observation", cfg.x_observation, X_OBSERVATIONS)
    if cfg.max_env_steps < 0 or cfg.max_env_steps >= 2**31:
        raise ConfigError(f"{prefix}.max_env_steps", cfg.max_env_steps, "0 (no budget) or a positive env-step count below 2**31")
    # the programs' prefill runs at least one step (remap_jax.sac.train), then one training step
    if 0 < cfg.max_env_steps < (least := cfg.sac.num_envs * (max(cfg.sac.prefill_steps, 1) + 1)):
        raise ConfigError(
            f"{prefix}.max_env_steps", cfg.max_env_steps, f">= {least}, the prefill and one training step of {cfg.sac.num_envs} envs"
        )
    for n in ("action_cost", "healthy_bonus", "goal_progress"):
        _nonneg(f"{prefix}.{n}", getattr(cfg, n))
    if not (math.isfinite(cfg.goal_progress_cap) and cfg.goal_progress_cap > 0):
        raise ConfigError(f"{prefix}.goal_progress_cap", cfg.goal_progress_cap, "a finite speed > 0 (m/s)")
    for n in ("goal_near_bonus", "velocity_near_bonus"):
        for radius, bonus in getattr(cfg, n):
            if not (math.isfinite(radius) and radius > 0 and math.isfinite(bonus) and bonus >= 0):
                raise ConfigError(f"{prefix}.{n}", getattr(cfg, n), "(radius, bonus) tiers with radius > 0 and bonus >= 0, both finite")
    if not (math.isfinite(cfg.relative_floor) and cfg.relative_floor > 0):
        raise ConfigError(f"{prefix}.relative_floor", cfg.relative_floor, "a finite number > 0 (the relative reward divides by it)")
    if cfg.env.horizon < max(cfg.curriculum.horizons):
        raise ConfigError(f"{prefix}.env.horizon", cfg.env.horizon, f">= the longest curriculum horizon {max(cfg.curriculum.horizons)}")
    validate_sac(cfg.sac, f"{prefix}.sac")
    validate_parallel(cfg.parallel, f"{prefix}.parallel")
    validate_sac_split(cfg.sac, cfg.parallel, prefix)
    validate_curriculum(cfg.curriculum, f"{prefix}.curriculum")


# the low-level fields every body of a group shares (their updates are one vmap), and that one
# pipeline command sets for every body
LOW_LEVEL_SHARED = ("sac", "parallel", "chunk_steps", "checkpoint_every")
# ... and those one command sets for every body although each body has its own (a budget, the
# reward's form and terms, the controller's view of x): every preset gives all bodies the same
# values of these (tests/test_low_level_group.py), so broadcasting the first body's loses nothing
LOW_LEVEL_BROADCAST = (*LOW_LEVEL_SHARED, "max_env_steps", "reward", "relative_floor", "action_cost", "healthy_bonus", "goal_near_bonus",
                       "velocity_near_bonus", "goal_progress", "goal_progress_cap", "x_observation", "stagger_starts")  # fmt: skip


def validate_low_level_group(cfg: LowLevelGroupConfig, prefix: str = "group") -> None:
    if not cfg.bodies:
        raise ConfigError(f"{prefix}.bodies", cfg.bodies, "at least one body")
    names = [b.env.name for b in cfg.bodies]
    if len(set(names)) != len(names):
        raise ConfigError(f"{prefix}.bodies", names, "each body once")
    if not isinstance(cfg.seeds, int) or isinstance(cfg.seeds, bool) or cfg.seeds < 1:
        raise ConfigError(f"{prefix}.seeds", cfg.seeds, "an integer >= 1")
    first = cfg.bodies[0]
    for i, b in enumerate(cfg.bodies):
        validate_low_level(b, f"{prefix}.bodies[{i}]")
        for name in LOW_LEVEL_SHARED:
            if getattr(b, name) != getattr(first, name):
                raise ConfigError(
                    f"{prefix}.bodies[{i}].{name}", getattr(b, name), f"the same as {names[0]}'s (the bodies share one update)"
                )
    if first.parallel.data_shards != 1:
        raise ConfigError(f"{prefix}.parallel.data_shards", first.parallel.data_shards, "1 (a group runs on one device)")
