"""What the baselines' protocol scorers share (``context.make_eval`` for PEARL, CEMRL and MELTS,
``rl2.make_eval``): the scoring stack, one scored env step (a body that fell stays where it
fell, its low-level step kept; the squared error ``(target - Phi_u(s))^2``) and the records
taken every ``record_every`` steps, as :func:`remap_jax.deploy.summarize` reads them."""

from __future__ import annotations

import envs._quiet  # (before brax: its and mujoco.mjx's import-time noise)

# isort: split

import dataclasses

import jax
from brax.envs.base import State

import envs
from envs import tasks as T
from envs.config import EnvConfig
from envs.wrappers import step_or_hold


def scoring_stack(env_cfg: EnvConfig, episodes: int, steps: int):
    """``(body, stack)``: the env of ``env_cfg`` with a horizon past ``steps`` (no episode is cut
    while it is scored) and its batch of ``episodes`` envs without auto-reset."""
    body = envs.make_from_config(dataclasses.replace(env_cfg, horizon=steps + 1))
    return body, envs.wrap(body, episodes, horizon=steps + 1, auto_reset=False)


def scored_step(stack, task: T.Task, s: State, ns: State, alive: jax.Array, fall_step: jax.Array, t: jax.Array):
    """After the step ``s -> ns`` (the ``t``-th of the episode): ``(s', alive', fall_step', sq)``,
    a body that fell (terminated, not truncated) held where it fell from then on."""
    s, alive, fall_step = step_or_hold(alive > 0, s, ns, alive, fall_step, t)
    x, vx = stack.abstract_state(s)
    return s, alive, fall_step, (task.target - T.task_quantity(x, vx, task.task_id)) ** 2


def records_of(sq: jax.Array, record_every: int) -> jax.Array:
    """``(steps, E)`` squared errors -> ``(E, records)``: the error at the end of each record's steps."""
    return sq[record_every - 1 :: record_every].T
