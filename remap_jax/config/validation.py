"""``validate(cfg)``: any config of this package checked before anything compiles; a bad value is
a :class:`ConfigError` naming the field, the value and what is allowed."""

from __future__ import annotations

from dataclasses import fields, is_dataclass
from typing import Any

from envs.config import ConfigError, EnvConfig, TaskConfig, validate_env, validate_tasks
from remap_jax.config.baselines import (
    BaselineRunConfig,
    LatentConfig,
    PearlConfig,
    RL2Config,
    validate_baseline_run,
    validate_latent,
    validate_pearl,
    validate_rl2,
)
from remap_jax.config.deploy import DeployConfig, validate_deploy
from remap_jax.config.low_level import (
    CurriculumConfig,
    LowLevelConfig,
    LowLevelGroupConfig,
    validate_curriculum,
    validate_low_level,
    validate_low_level_group,
)
from remap_jax.config.meta import DPMMConfig, MetaConfig, validate_dpmm, validate_meta
from remap_jax.config.parallel import ParallelConfig, validate_parallel, validate_sac_split
from remap_jax.config.pipeline import PipelineConfig, validate_pipeline
from remap_jax.config.sac import SACConfig, validate_sac

_VALIDATORS = {
    TaskConfig: validate_tasks,
    EnvConfig: validate_env,
    SACConfig: validate_sac,
    ParallelConfig: validate_parallel,
    DPMMConfig: validate_dpmm,
    MetaConfig: validate_meta,
    CurriculumConfig: validate_curriculum,
    LowLevelConfig: validate_low_level,
    LowLevelGroupConfig: validate_low_level_group,
    DeployConfig: validate_deploy,
    PipelineConfig: validate_pipeline,
    PearlConfig: validate_pearl,
    RL2Config: validate_rl2,
    LatentConfig: validate_latent,
    BaselineRunConfig: validate_baseline_run,
}


def validate(cfg: Any) -> Any:
    """Validate any config of this package; returns it unchanged so calls can be chained."""
    fn = _VALIDATORS.get(type(cfg))
    if fn is not None:
        fn(cfg)
    elif is_dataclass(cfg) and not isinstance(cfg, type):
        # a program's own run config: validate the configs of this package it holds, and its
        # SAC config against the data shards it runs in
        for f in fields(cfg):
            value = getattr(cfg, f.name)
            if type(value) in _VALIDATORS:
                _VALIDATORS[type(value)](value, f.name)
            elif isinstance(value, int) and not isinstance(value, bool) and value <= 0:
                raise ConfigError(f.name, value, "an integer > 0")
        sac, par = getattr(cfg, "sac", None), getattr(cfg, "parallel", None)
        if isinstance(sac, SACConfig) and isinstance(par, ParallelConfig):
            validate_sac_split(sac, par)
    else:
        raise TypeError(f"no validator for {type(cfg).__name__}")
    return cfg
