"""The main job's config (every stage on one preset) and its validator."""

from __future__ import annotations

from dataclasses import dataclass, field

from envs.config import BODIES, ConfigError, _one_of
from remap_jax.config.common import PRESETS
from remap_jax.config.deploy import DeployConfig, validate_deploy, validate_deployable_meta
from remap_jax.config.low_level import LowLevelConfig, validate_low_level
from remap_jax.config.meta import MetaConfig, validate_meta


@dataclass(frozen=True)
class PipelineConfig:
    """All stages; ``agents`` are the bodies the pipeline runs on.  ``low_level`` is the first
    agent's controller config; its ``sac``, ``parallel``, ``chunk_steps``, ``checkpoint_every``
    and ``max_env_steps`` (with their overrides, :data:`LOW_LEVEL_BROADCAST`) apply to every body
    (:func:`pipeline_low_level`).  ``low_level_group``: train the bodies' controllers side by
    side as one program (:mod:`remap_jax.low_level_group`) instead of one after another."""

    preset: str = "cpu"
    agents: tuple[str, ...] = BODIES
    meta: MetaConfig = field(default_factory=MetaConfig)
    low_level: LowLevelConfig = field(default_factory=LowLevelConfig)
    deploy: DeployConfig = field(default_factory=DeployConfig)
    low_level_group: bool = False
    # every body's env-step budget the paper's env steps for it (:func:`paper_budget`)
    paper_budgets: bool = False


def validate_pipeline(cfg: PipelineConfig) -> None:
    _one_of("preset", cfg.preset, PRESETS)
    if not cfg.agents:
        raise ConfigError("agents", cfg.agents, f"a non-empty subset of {BODIES}")
    for a in cfg.agents:
        _one_of("agents", a, BODIES)
    validate_meta(cfg.meta)
    validate_deployable_meta(cfg.meta)
    validate_low_level(cfg.low_level)
    validate_deploy(cfg.deploy)
    for name in ("low_level_group", "paper_budgets"):
        if not isinstance(getattr(cfg, name), bool):
            raise ConfigError(name, getattr(cfg, name), "true or false")
    if cfg.paper_budgets and cfg.low_level.max_env_steps:
        raise ConfigError(
            "low_level.max_env_steps", cfg.low_level.max_env_steps,
            "0 with paper_budgets (the paper's env steps set it; --low-level.max-env-steps 0 clears a preset's)",
        )  # fmt: skip
