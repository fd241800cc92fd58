"""The four locomotion tasks (paper Table `tab:low_level_task_config`, SPEC section 1).

Task ids double as the SMAI guidance channels of the low-level controller:
``0 goal_forward, 1 goal_backward, 2 velocity_forward, 3 velocity_backward``.
Goal tasks track the x position, velocity tasks the x velocity; the reward is the negative L1
distance ``-|target - quantity|``.  The task lives in the env state (``info["task_id"]``,
``info["target"]``), never in the observation.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from envs.config import TASK_NAMES, EnvConfig, TaskConfig

GOAL_FORWARD, GOAL_BACKWARD, VELOCITY_FORWARD, VELOCITY_BACKWARD = range(4)
NUM_TASKS = len(TASK_NAMES)
GOAL_IDS, VELOCITY_IDS = (GOAL_FORWARD, GOAL_BACKWARD), (VELOCITY_FORWARD, VELOCITY_BACKWARD)
# channel -> tracks velocity (True) or position (False)
IS_VELOCITY = jnp.array([i in VELOCITY_IDS for i in range(NUM_TASKS)])
# the end of a range that is open: goal forward (0, 10] is open at its low end,
# goal backward [-10, 0) at its high end; velocity ranges are closed.
_OPEN_LOW = jnp.array([True, False, False, False])


class Task(NamedTuple):
    """One task instance: which task (int32 id) and its target (float32)."""

    task_id: jax.Array
    target: jax.Array


def make_task(task_id: int | jax.Array, target: float | jax.Array) -> Task:
    """A task with the dtypes the env state keeps (int32 id, float32 target)."""
    return Task(jnp.asarray(task_id, jnp.int32), jnp.asarray(target, jnp.float32))


def task_ids(cfg: TaskConfig) -> jax.Array:
    """The ids of the enabled tasks."""
    return jnp.array([TASK_NAMES.index(n) for n in cfg.enabled], jnp.int32)


def sample_target(key: jax.Array, task_id: jax.Array, cfg: TaskConfig) -> jax.Array:
    """A target drawn uniformly from ``task_id``'s range, respecting open ends."""
    ranges = jnp.array(cfg.ranges(), jnp.float32)
    lo, hi = ranges[task_id, 0], ranges[task_id, 1]
    u = jax.random.uniform(key, (), jnp.float32)  # in [0, 1)
    return jnp.where(_OPEN_LOW[task_id], hi - u * (hi - lo), lo + u * (hi - lo))


def sample_task(key: jax.Array, cfg: TaskConfig) -> Task:
    """A task drawn uniformly from the enabled tasks, then its target from its range."""
    k_id, k_target = jax.random.split(key)
    ids = task_ids(cfg)
    task_id = ids[jax.random.randint(k_id, (), 0, ids.shape[0])]
    return Task(task_id, sample_target(k_target, task_id, cfg))


def task_quantity(x: jax.Array, vx: jax.Array, channel: jax.Array) -> jax.Array:
    """``Phi_u``: the quantity channel ``u`` tracks (x for goal channels, vx for velocity)."""
    return jnp.where(IS_VELOCITY[channel], vx, x)


def task_reward(task: Task, x: jax.Array, vx: jax.Array, relative_floor: jax.Array | float = 0.0) -> jax.Array:
    """The task reward ``-|target - quantity|`` (paper Table `tab:low_level_task_config`); where
    ``relative_floor > 0`` (a number, or one per task: :func:`reward_floor`) the relative form
    ``-|target - quantity| / max(|target|, relative_floor)``."""
    return -scaled_error(task.target, task_quantity(x, vx, task.task_id), relative_floor)


def scaled_error(target: jax.Array, quantity: jax.Array, relative_floor: jax.Array | float = 0.0) -> jax.Array:
    """``|target - quantity| / reward_scale(target)``: the task reward's cost, minus the reward of
    :func:`task_reward` for a quantity already read (deployment's contexts and its target
    inference, which inverts it)."""
    return jnp.abs(target - quantity) / reward_scale(target, relative_floor)


def reward_scale(target: jax.Array, relative_floor: jax.Array | float = 0.0) -> jax.Array:
    """What :func:`task_reward` divides the error by: ``max(|target|, relative_floor)`` where the
    floor is above 0, 1 (the plain form) where it is 0; the floor broadcasts against ``target``."""
    floor = jnp.asarray(relative_floor, jnp.float32)
    return jnp.where(floor > 0, jnp.maximum(jnp.abs(target), floor), 1.0)


def reward_floor(cfg: EnvConfig, task_id: jax.Array) -> jax.Array:
    """The ``relative_floor`` argument of :func:`task_reward` that ``cfg.reward`` asks for on
    tasks ``task_id`` (0: the plain form): ``cfg.relative_floor`` on every task under
    ``"relative"``, on the velocity tasks only under ``"relative_velocity"`` (the goals keep the
    plain form), 0 otherwise.  The env's step and deployment's contexts read the reward
    through it."""
    on = {"relative": True, "relative_velocity": IS_VELOCITY[task_id]}.get(cfg.reward, False)
    return jnp.broadcast_to(jnp.where(on, cfg.relative_floor, 0.0), jnp.shape(task_id)).astype(jnp.float32)
