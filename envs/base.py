"""The task-env contract shared by the simplified agent and the MJX bodies (SPEC section 3).

A :class:`TaskEnv` is a brax ``Env``: ``reset(key) -> State``, ``step(state, action) -> State``.
It owns the task: ``reset`` samples one from the config's task suite (``reset_with_task`` takes
one explicitly, for evaluation), ``set_task`` switches it mid-episode (for the curriculum), and
``step`` replaces the body's reward with the task reward ``-|target - Phi_u(s)|`` (over
``|target|`` under ``cfg.reward == "relative"``, on the velocity tasks only under
``"relative_velocity"``; ``"forward"`` keeps brax's own locomotion reward
for SAC benchmarks).
Subclasses only say how the body resets and steps and what its abstract state ``(x, vx)`` is.
"""

from __future__ import annotations

import envs._quiet  # noqa: F401  (before brax: its and mujoco.mjx's import-time noise)

# isort: split

import abc

import jax
import jax.numpy as jnp
from brax.envs.base import Env, State

from envs import tasks as T
from envs.config import EnvConfig


class TaskEnv(Env, abc.ABC):
    """A body plus the task suite of ``cfg.tasks``; the task is kept in ``state.info``."""

    def __init__(self, cfg: EnvConfig):
        self.cfg = cfg

    # -- what a body provides ---------------------------------------------------------------
    @abc.abstractmethod
    def _body_reset(self, key: jax.Array) -> State: ...

    @abc.abstractmethod
    def _body_step(self, state: State, action: jax.Array) -> State: ...

    @abc.abstractmethod
    def abstract_state(self, state: State) -> tuple[jax.Array, jax.Array]:
        """``R(s) = (x, vx)``: the body's position and velocity along the task axis."""

    @property
    @abc.abstractmethod
    def dt(self) -> float:
        """Seconds of simulated time per env step."""

    # -- the contract -----------------------------------------------------------------------
    def reset(self, rng: jax.Array) -> State:
        k_body, k_task = jax.random.split(rng)
        return self.reset_with_task(k_body, T.sample_task(k_task, self.cfg.tasks))

    def reset_with_task(self, rng: jax.Array, task: T.Task) -> State:
        """Reset the body and fix the episode's task (evaluation uses explicit targets)."""
        state = self._body_reset(rng)
        zero = jnp.zeros((), jnp.float32)
        state = state.replace(
            reward=zero,
            done=zero,
            info={**state.info, "task_id": jnp.asarray(task.task_id, jnp.int32), "target": jnp.asarray(task.target, jnp.float32)},
        )
        return self._with_task_metrics(state)

    def step(self, state: State, action: jax.Array) -> State:
        # done is cleared first: bodies that never terminate (HalfCheetah, the simplified
        # agent) leave it as they found it, and it must not carry over from the last step
        zero = jnp.zeros_like(state.done)
        nstate = self._body_step(state.replace(done=zero, metrics=dict(state.metrics)), action)
        x, vx = self.abstract_state(nstate)
        task = self.task(nstate)
        reward = nstate.reward if self.cfg.reward == "forward" else T.task_reward(task, x, vx, T.reward_floor(self.cfg, task.task_id))
        return self._with_task_metrics(nstate.replace(reward=reward.astype(jnp.float32), done=jnp.asarray(nstate.done, jnp.float32)))

    def task(self, state: State) -> T.Task:
        return T.Task(state.info["task_id"], state.info["target"])

    def set_task(self, state: State, task: T.Task) -> State:
        """Switch the task mid-episode; the next step's reward uses the new task."""
        info = {**state.info, "task_id": jnp.asarray(task.task_id, jnp.int32), "target": jnp.asarray(task.target, jnp.float32)}
        return self._with_task_metrics(state.replace(info=info))

    def task_quantity(self, state: State, channel: jax.Array) -> jax.Array:
        """``Phi_u(s)``: x for goal channels, vx for velocity channels."""
        x, vx = self.abstract_state(state)
        return T.task_quantity(x, vx, channel)

    def _with_task_metrics(self, state: State) -> State:
        q = self.task_quantity(state, state.info["task_id"])
        metrics = {**state.metrics, "task_quantity": q, "tracking_error": jnp.abs(state.info["target"] - q)}
        # strong float32 everywhere: a weak-typed metric (brax's Ant sets some) would make the
        # step's output differ in type from reset's and every jitted step compile twice
        metrics = {k: jnp.asarray(v, jnp.float32) for k, v in metrics.items()}
        return state.replace(metrics=metrics)

    @property
    def name(self) -> str:
        return self.cfg.name

    @property
    def backend(self) -> str:
        return "jax"
