"""Configs, presets and validation (SPEC section 3).

Every config is a frozen dataclass of *static* values (shapes, batch sizes, horizons, network
widths) that ``make_*`` closes over; every value that a sweep may vary lives in an ``*HParams``
``flax.struct.dataclass`` of JAX scalars (:mod:`remap_jax.hparams`, read here too) that is
passed to the jitted program as an argument, so a sweep is a ``jax.vmap`` over it.  This package
imports no JAX: a command line's ``--help`` and its checks run before JAX loads.

One module per stage, each config beside its validator (:mod:`.sac`, :mod:`.meta`,
:mod:`.low_level`, :mod:`.deploy`, :mod:`.pipeline`, :mod:`.baselines`; :mod:`.runs` for SAC alone and the sweeps;
:mod:`.parallel` for the data-parallel config every stage that shards holds as ``parallel``),
the hyperparameters' ranges (:mod:`.ranges`), the shared names (:mod:`.common`), the presets
(:mod:`.presets`), JSON (:mod:`.serialize`) and :func:`validate` (:mod:`.validation`); every
public name is importable from ``remap_jax.config`` itself.

The environments' own configs (``EnvConfig``, ``TaskConfig``, ``SimplifiedConfig``, the task
names, the bodies) and :class:`ConfigError` live in :mod:`envs.config`, which imports nothing
from this package; they are imported here, so every config is at hand from one module.

``validate(cfg)`` runs before anything is compiled and raises :class:`ConfigError`, which names
the field, the value and what is allowed.  Presets: ``smoke`` (CPU, seconds, for CI), ``cpu``
(a real but small run on 2 CPU cores), ``paper`` (full scale, GPU) and ``fast`` (the low-level
controllers with a recipe for thousands of GPU envs, ``low_level_preset``; the other stages as
``paper``).
"""

from __future__ import annotations

from typing import Any

from envs.config import (  # noqa: F401  (the env configs' home is envs; the project's configs and CLIs read them from here too)
    ABSTRACT_STATES,
    ALL_ENVS,
    BODIES,
    DEFAULT_HORIZON,
    DYNAMICS,
    ENV_REWARDS,
    INT32_LIMIT,
    TASK_NAMES,
    AbstractState,
    ConfigError,
    Dynamics,
    EnvConfig,
    EnvReward,
    SimplifiedConfig,
    TaskConfig,
    env_config,
    validate_env,
    validate_tasks,
)
from remap_jax.config.baselines import (  # noqa: F401
    BASELINE_METHODS,
    LATENT_METHODS,
    BaselineRunConfig,
    LatentConfig,
    PearlConfig,
    RL2Config,
    cemrl_config,
    melts_config,
    validate_latent,
    validate_pearl,
    validate_rl2,
)
from remap_jax.config.common import (  # noqa: F401
    CONTINUE_MAY_DIFFER,
    PAPER_ENV_STEPS,
    PRESET_DOCS,
    PRESETS,
)
from remap_jax.config.deploy import (  # noqa: F401
    CHANNEL_SOURCES,
    CONTROLLER_XS,
    LEAKS,
    PROTOCOLS,
    TARGET_SOURCES,
    ChannelSource,
    ControllerX,
    DeployConfig,
    Leak,
    Protocol,
    TargetSource,
    validate_deploy,
    validate_deployable_meta,
)
from remap_jax.config.low_level import (  # noqa: F401
    AUTHORS_GOAL_NEAR_BONUS,
    AUTHORS_VELOCITY_NEAR_BONUS,
    LOW_LEVEL_BROADCAST,
    LOW_LEVEL_SHARED,
    LOW_REWARDS,
    X_OBSERVATIONS,
    CurriculumConfig,
    LowLevelConfig,
    LowLevelGroupConfig,
    LowReward,
    XObservation,
    validate_curriculum,
    validate_low_level,
    validate_low_level_group,
)
from remap_jax.config.meta import (  # noqa: F401
    POLICY_INPUTS,
    POLICY_ZS,
    PRIORS,
    DPMMConfig,
    MetaConfig,
    PolicyInput,
    PolicyZ,
    validate_dpmm,
    validate_meta,
)
from remap_jax.config.parallel import (  # noqa: F401
    PLACEMENTS,
    UNSHARDED,
    ParallelConfig,
    Placement,
    validate_parallel,
    validate_sac_split,
    validate_split,
)
from remap_jax.config.pipeline import (  # noqa: F401
    PipelineConfig,
    validate_pipeline,
)
from remap_jax.config.presets import (  # noqa: F401
    CPU_LOW_LEVEL_ENV_STEPS,
    FAST_BASELINE_UPDATES,
    FAST_ENV_STEPS,
    FAST_SAC,
    META_DPMM_PRIOR,
    PRESET_X_OBSERVATION,
    QUICK_DEPLOY,
    baseline_preset,
    deploy_preset,
    get_preset,
    low_level_group_preset,
    low_level_preset,
    meta_preset,
    meta_sweep_preset,
    paper_budget,
    pipeline_low_level,
    protocol_config,
    sac_run_preset,
    shared_low_level,
    sweep_preset,
)
from remap_jax.config.ranges import (  # noqa: F401
    HP_RANGES,
    META_HP_NAMES,
    META_STAGE_HP_NAMES,
    SAC_HP_NAMES,
    HPRange,
    check_hparam,
)
from remap_jax.config.runs import (  # noqa: F401
    MetaSweepConfig,
    SACRunConfig,
    SweepConfig,
)
from remap_jax.config.sac import (  # noqa: F401
    COMPUTE_DTYPES,
    PREFILL_POLICIES,
    STD_HEADS,
    ComputeDtype,
    PrefillPolicy,
    SACConfig,
    StdHead,
    validate_sac,
)
from remap_jax.config.serialize import (  # noqa: F401
    MOVED_FIELDS,
    RENAMED_FIELDS,
    from_dict,
    normalized,
    to_dict,
)
from remap_jax.config.validation import (  # noqa: F401
    validate,
)

_HPARAMS = ("SACHParams", "DPMMHParams", "MetaHParams")


def __getattr__(name: str) -> Any:
    """The sweepable-hyperparameter structs (:mod:`remap_jax.hparams`, which imports JAX) by
    their old address, loaded only when asked for."""
    if name in _HPARAMS:
        from remap_jax import hparams

        return getattr(hparams, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
