"""RL2's recurrent core (Duan et al. 2016, "RL^2: Fast Reinforcement Learning via Slow
Reinforcement Learning", section 2.2): a GRU over ``(s_t, a_{t-1}, r_{t-1}, d_{t-1})``.

A *trial* is ``episodes_per_trial`` episodes of one task.  The hidden state carries across the
episodes of a trial (so what the agent learned in the first episode shapes the second) and is
reset to zeros at a trial's first step, where the previous action, reward and termination flag
are zeros as well: nothing of the last trial's task reaches the next one.  There is no explicit
task variable; the policy and value heads read the core's features.

:func:`trial_clock` is the bookkeeping of the vmapped envs (which episode of its trial each env
is in, and where a new trial, with a new task, starts); :func:`unroll` runs the core over a
time-major sequence, for the rollout and for the loss over stored sequences alike.  RL2 learns
by recurrent PPO (``docs/choices.md``, "Baselines"): :func:`trial_advantages` (GAE whose return
is the trial's) and :func:`ppo_loss`.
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


def trial_advantages(reward: jax.Array, value: jax.Array, last_value: jax.Array, trial_end: jax.Array, gamma: float, lam: float
                     ) -> tuple[jax.Array, jax.Array]:  # fmt: skip
    """Generalised advantage estimates over a time-major rollout (``(T, ...)``) whose return is
    the trial's: ``delta_t = r_t + gamma V_{t+1} (1 - e_t) - V_t`` and ``A_t = delta_t + gamma
    lam (1 - e_t) A_{t+1}``, ``e_t`` 1 where step ``t`` ended a trial (an episode that ends
    inside a trial does not end the return: the next episode's start is the next state of the
    same trial).  ``last_value``: ``V`` of the state after the rollout.  Returns ``(A, A + V)``."""
    next_value = jnp.concatenate([value[1:], last_value[None]], axis=0)
    keep = 1.0 - trial_end.astype(jnp.float32)
    delta = reward + gamma * next_value * keep - value

    def back(adv, x):
        d, k = x
        adv = d + gamma * lam * k * adv
        return adv, adv

    _, adv = jax.lax.scan(back, jnp.zeros_like(last_value), (delta, keep), reverse=True)
    return adv, adv + value


def ppo_loss(logp: jax.Array, old_logp: jax.Array, advantage: jax.Array, value: jax.Array, ret: jax.Array, entropy: jax.Array,
             clip: float, value_coef: float, entropy_coef: float) -> tuple[jax.Array, dict]:  # fmt: skip
    """PPO's clipped objective (Schulman et al. 2017, eq. 7) with a value loss and an entropy
    bonus: ``-E[min(rho A, clip(rho, 1 - eps, 1 + eps) A)] + c_v E[(V - R)^2] - c_e E[H]``,
    ``rho = exp(logp - old_logp)``."""
    ratio = jnp.exp(logp - old_logp)
    surrogate = jnp.minimum(ratio * advantage, jnp.clip(ratio, 1.0 - clip, 1.0 + clip) * advantage)
    policy, value_loss, ent = -jnp.mean(surrogate), jnp.mean((value - ret) ** 2), jnp.mean(entropy)
    loss = policy + value_coef * value_loss - entropy_coef * ent
    return loss, {"policy_loss": policy, "value_loss": value_loss, "entropy": ent, "clip_fraction": jnp.mean(jnp.abs(ratio - 1.0) > clip)}
