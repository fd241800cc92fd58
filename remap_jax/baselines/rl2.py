"""RL2's recurrent core (Duan et al. 2016, "RL^2: Fast Reinforcement Learning via Slow
Reinforcement Learning", section 2.2): a GRU over ``(s_t, a_{t-1}, r_{t-1}, d_{t-1})``.

A *trial* is ``episodes_per_trial`` episodes of one task.  The hidden state carries across the
episodes of a trial (so what the agent learned in the first episode shapes the second) and is
reset to zeros at a trial's first step, where the previous action, reward and termination flag
are zeros as well: nothing of the last trial's task reaches the next one.  There is no explicit
task variable; the policy and value heads read the core's features.

:func:`trial_clock` is the bookkeeping of the vmapped envs (which episode of its trial each env
is in, and where a new trial, with a new task, starts); :func:`unroll` runs the core over a
time-major sequence, for the rollout and for the loss over stored sequences alike.
"""

from __future__ import annotations

from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp


class StepInput(NamedTuple):
    """One step's input to the core (leading batch axes allowed)."""

    obs: jax.Array  # (..., obs)
    prev_action: jax.Array  # (..., act)
    prev_reward: jax.Array  # (...)
    prev_done: jax.Array  # (...) 1.0 where the previous step ended an episode
    trial_start: jax.Array  # (...) bool: this step is a trial's first


def trial_clock(episode: jax.Array, done: jax.Array, episodes_per_trial: int) -> tuple[jax.Array, jax.Array]:
    """After a step that ended (``done``) or continued an episode: ``(episode', new_trial)``,
    the index of the episode within its trial that the next step is in, and whether the next
    step starts a new trial (the last episode of the trial ended)."""
    ended = done > 0
    new_trial = ended & (episode >= episodes_per_trial - 1)
    return jnp.where(ended, jnp.where(new_trial, 0, episode + 1), episode).astype(jnp.int32), new_trial


class RecurrentCore(nn.Module):
    """``(h, StepInput) -> (h', features)``: one GRU step, the hidden state and the previous
    step's action, reward and flag zeroed at a trial's start."""

    hidden: int

    @nn.compact
    def __call__(self, h: jax.Array, inp: StepInput) -> tuple[jax.Array, jax.Array]:
        start = jnp.asarray(inp.trial_start, bool)[..., None]
        prev = jnp.concatenate([inp.prev_action, jnp.asarray(inp.prev_reward)[..., None], jnp.asarray(inp.prev_done)[..., None]], -1)
        x = jnp.concatenate([inp.obs, jnp.where(start, 0.0, prev)], axis=-1).astype(jnp.float32)
        return nn.GRUCell(self.hidden)(jnp.where(start, 0.0, h), x)


def initial_hidden(batch_shape: tuple[int, ...], hidden: int) -> jax.Array:
    """The hidden state of a trial's start (zeros)."""
    return jnp.zeros((*batch_shape, hidden), jnp.float32)


def unroll(core: RecurrentCore, params: dict, h0: jax.Array, inputs: StepInput) -> tuple[jax.Array, jax.Array]:
    """The core over a time-major sequence (every field ``(T, ...)``): ``(h_T, features (T, ..., hidden))``."""

    def step(h, inp):
        h, y = core.apply(params, h, inp)
        return h, y

    return jax.lax.scan(step, h0, inputs)
