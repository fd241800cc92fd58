"""SAC on a task env given by its config: the stacks :func:`remap_jax.sac.train.make_train`
takes, built from :mod:`envs` (the batched training stack of ``envs.wrap`` and the evaluation
stack without auto-reset), with an optional wrapper around both (the low-level controllers put
the SMAI command and the curriculum there, :func:`remap_jax.low_level.make_low_level`)."""

from __future__ import annotations

from collections.abc import Callable

import jax
from brax.envs.base import Env, State

import envs
from remap_jax.config import UNSHARDED, EnvConfig, ParallelConfig, SACConfig, validate
from remap_jax.sac.train import SACProgram, make_train

TRACKED = "tracking_error"  # the task envs' per-step |target - Phi_u(s)| (envs.base), which the loop logs


def tracking_metrics(state: State) -> dict[str, jax.Array]:
    """The per-env metrics the off-policy loop logs for a task env (its ``step_metrics``): the
    tracking error ``|target - Phi_u(s)|``."""
    return {TRACKED: state.metrics[TRACKED]}


def make_env_train(
    env_cfg: EnvConfig, cfg: SACConfig, wrap_stack: Callable[[Env, bool], Env] | None = None, parallel: ParallelConfig = UNSHARDED
) -> SACProgram:
    """SAC on ``env_cfg``'s env in the data shards of ``parallel``; ``wrap_stack(stack,
    training)`` goes around the batched training (``training=True``) and evaluation stacks and
    must keep ``info["last_obs"]``, ``info["truncation"]`` and the metric ``tracking_error``."""
    validate(env_cfg)
    env = envs.make_from_config(env_cfg)
    wrap = wrap_stack or (lambda s, training: s)
    return make_train(
        lambda n, training: wrap(envs.wrap(env, n, auto_reset=training), training), cfg, env_cfg.horizon, tracking_metrics, parallel
    )
