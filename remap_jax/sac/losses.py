"""SAC losses (Haarnoja et al. 2018, with automatic temperature); each returns ``(loss, info)``.

Bootstrapping is masked by *termination* only: ``discount = gamma * (1 - done * (1 - truncation))``,
so an episode cut by its horizon still bootstraps from the next state.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from remap_jax.sac.networks import Actor, TwinCritic, sample_action


class Transition(NamedTuple):
    obs: jax.Array
    action: jax.Array
    reward: jax.Array
    next_obs: jax.Array
    done: jax.Array  # 1 when the episode ended (either way)
    truncation: jax.Array  # 1 when it ended at the horizon without terminating


def bootstrap_discount(t: Transition, gamma: jax.Array) -> jax.Array:
    """``gamma`` unless the episode *terminated* at this transition."""
    return gamma * (1.0 - t.done * (1.0 - t.truncation))


def critic_loss(
    critic_params,
    target_critic_params,
    actor_params,
    log_alpha: jax.Array,
    t: Transition,
    key: jax.Array,
    gamma: jax.Array,
    actor: Actor,
    critic: TwinCritic,
    action_mask: jax.Array | None = None,
) -> tuple[jax.Array, dict]:
    """``0.5 sum_i E[(Q_i(s, a) - y)^2]``, ``y = r + d (min_i Qtarg_i(s', a') - alpha log pi(a'|s'))``
    (``action_mask``: see :func:`~remap_jax.sac.networks.sample_action`, here and below)."""
    next_a, next_logp = sample_action(actor, actor_params, t.next_obs, key, action_mask)
    next_q = jnp.min(critic.apply(target_critic_params, t.next_obs, next_a), axis=-1)
    alpha = jnp.exp(log_alpha)
    target = jax.lax.stop_gradient(t.reward + bootstrap_discount(t, gamma) * (next_q - alpha * next_logp))
    q = critic.apply(critic_params, t.obs, t.action)
    loss = 0.5 * jnp.mean(jnp.sum((q - target[..., None]) ** 2, axis=-1))
    return loss, {"critic_loss": loss, "q_mean": jnp.mean(q), "target_mean": jnp.mean(target)}


def actor_loss(
    actor_params,
    critic_params,
    log_alpha: jax.Array,
    t: Transition,
    key: jax.Array,
    actor: Actor,
    critic: TwinCritic,
    action_mask: jax.Array | None = None,
) -> tuple[jax.Array, tuple[dict, jax.Array]]:
    """``E[alpha log pi(a|s) - min_i Q_i(s, a)]``, ``a ~ pi`` reparameterized; the aux is
    ``(info, log pi(a|s))``, the log-probabilities for :func:`alpha_loss`."""
    a, logp = sample_action(actor, actor_params, t.obs, key, action_mask)
    q = jnp.min(critic.apply(critic_params, t.obs, a), axis=-1)
    alpha = jax.lax.stop_gradient(jnp.exp(log_alpha))
    loss = jnp.mean(alpha * logp - q)
    return loss, ({"actor_loss": loss, "entropy": -jnp.mean(logp)}, logp)


def alpha_loss(log_alpha: jax.Array, logp: jax.Array, target_entropy: jax.Array) -> tuple[jax.Array, dict]:
    """``E[alpha (-log pi(a|s) - target_entropy)]`` over log-probabilities ``logp`` of actions
    drawn from the policy (held fixed): alpha grows when the entropy is below its target and
    shrinks above it.  The update passes the actor loss's own sample, so the temperature needs
    no policy evaluation of its own."""
    alpha = jnp.exp(log_alpha)
    loss = jnp.mean(alpha * jax.lax.stop_gradient(-logp - target_entropy))
    return loss, {"alpha_loss": loss, "alpha": alpha}


def polyak(target, online, tau: jax.Array):
    """``target <- (1 - tau) target + tau online``."""
    return jax.tree_util.tree_map(lambda t, o: (1.0 - tau) * t + tau * o, target, online)
