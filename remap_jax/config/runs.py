"""The configs of the programs that run a learner outside the stages: SAC alone and the sweeps."""

from __future__ import annotations

from dataclasses import dataclass, field

from envs.config import EnvConfig
from remap_jax.config.meta import MetaConfig
from remap_jax.config.parallel import ParallelConfig
from remap_jax.config.sac import SACConfig


@dataclass(frozen=True)
class SACRunConfig:
    """SAC alone on one env (``sac_train.py``, ``sweep.py``): the env, the learner, how long."""

    env: EnvConfig
    sac: SACConfig
    total_steps: int  # vectorized env steps after the prefill
    chunk_steps: int
    checkpoint_every: int = 10  # chunks
    parallel: ParallelConfig = field(default_factory=ParallelConfig)  # data shards of the SAC program (remap_jax.parallel)


@dataclass(frozen=True)
class SweepConfig:
    """A SAC hyperparameter grid times seeds as one vmapped program (``sweep.py``)."""

    env: EnvConfig
    sac: SACConfig
    grid: tuple[str, ...] = ("lr_critic=1e-3,3e-4", "tau=0.005,0.02")  # name=v1,v2,... (names of SAC_HP_NAMES)
    seeds: int = 2
    rounds: int = 4  # evaluations; the state is checkpointed after each
    steps_per_round: int = 500  # vectorized env steps between evaluations
    devices: int = 1  # members spread over this many devices (remap_jax.parallel.map_members)
    parallel: ParallelConfig = field(default_factory=ParallelConfig)  # no data shards in a sweep (sweep.py refuses them)


@dataclass(frozen=True)
class MetaSweepConfig:
    """A meta-training hyperparameter grid times seeds as one vmapped program (``meta_sweep.py``);
    ``meta.parallel`` must leave the data unsharded (members, not data, are spread over ``devices``)."""

    meta: MetaConfig
    grid: tuple[str, ...] = ("beta_kl=1e-3,1e-4",)  # name=v1,v2,... (names of META_HP_NAMES)
    seeds: int = 2
    devices: int = 1  # members spread over this many devices (remap_jax.parallel.map_members)
