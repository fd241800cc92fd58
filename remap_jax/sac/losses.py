"""SAC losses (Haarnoja et al. 2018, with automatic temperature); each returns ``(loss, info)``.

Bootstrapping is masked by *termination* only: ``discount = gamma * (1 - done * (1 - truncation))``,
so an episode cut by its horizon still bootstraps from the next state.

A distributional critic (``TwinCritic.num_atoms > 0``, C51) is fitted by cross-entropy to the
soft Bellman target distribution projected onto its support (:func:`project_distribution`); the
target takes the distribution of the twin whose mean is smaller (clipped double-Q on
distributions, as FastTD3 does), and the actor maximises the smaller of the two means.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from remap_jax.sac.networks import Actor, TwinCritic, q_values, sample_action, support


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
    (``action_mask``: see :func:`~remap_jax.sac.networks.sample_action`, here and below); for a
    distributional critic :func:`categorical_critic_loss`."""
    next_a, next_logp = sample_action(actor, actor_params, t.next_obs, key, action_mask)
    alpha = jnp.exp(log_alpha)
    if critic.num_atoms:
        return categorical_critic_loss(critic_params, target_critic_params, t, next_a, next_logp, alpha, gamma, critic)
    next_q = jnp.min(critic.apply(target_critic_params, t.next_obs, next_a), axis=-1)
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
    q = jnp.min(q_values(critic, critic.apply(critic_params, t.obs, a)), axis=-1)
    alpha = jax.lax.stop_gradient(jnp.exp(log_alpha))
    loss = jnp.mean(alpha * logp - q)
    return loss, ({"actor_loss": loss, "entropy": -jnp.mean(logp)}, logp)


def project_distribution(values: jax.Array, probs: jax.Array, atoms: jax.Array) -> jax.Array:
    """The categorical projection of C51 (Bellemare et al. 2017, Algorithm 1): the distribution
    with mass ``probs[..., j]`` at ``values[..., j]`` moved onto the evenly spaced ``atoms``.
    Each value is clipped to ``[atoms[0], atoms[-1]]`` and its mass split between the two
    atoms around it in proportion to closeness, ``m_i = sum_j p_j max(0, 1 - |b_j - i|)`` with
    ``b_j = (clip(values_j) - z_0) / dz`` (a value on an atom gives it all its mass)."""
    dz = (atoms[-1] - atoms[0]) / (atoms.shape[-1] - 1)
    b = (jnp.clip(values, atoms[0], atoms[-1]) - atoms[0]) / dz  # (..., J)
    i = jnp.arange(atoms.shape[-1], dtype=b.dtype)
    w = jnp.clip(1.0 - jnp.abs(b[..., None, :] - i[:, None]), 0.0, 1.0)  # (..., K, J)
    return jnp.sum(w * probs[..., None, :], axis=-1)


def categorical_critic_loss(
    critic_params, target_critic_params, t: Transition, next_a: jax.Array, next_logp: jax.Array, alpha: jax.Array, gamma: jax.Array,
    critic: TwinCritic,
) -> tuple[jax.Array, dict]:  # fmt: skip
    """``-sum_i E[sum_k m_k log p_i,k(s, a)]``: each twin's cross-entropy to the soft Bellman
    target ``m``, the target twin's distribution with the smaller mean at ``(s', a')``, each atom
    moved to ``r + d (z_k - alpha log pi(a'|s'))`` and projected onto the support
    (:func:`project_distribution`)."""
    atoms = support(critic)
    next_logits = critic.apply(target_critic_params, t.next_obs, next_a)  # (B, 2, K)
    next_p = jax.nn.softmax(next_logits, axis=-1)
    pick = jnp.argmin(jnp.sum(next_p * atoms, axis=-1), axis=-1)  # the twin with the smaller mean
    p = jnp.take_along_axis(next_p, pick[..., None, None], axis=-2)[..., 0, :]
    d = bootstrap_discount(t, gamma)[..., None]
    values = t.reward[..., None] + d * (atoms - alpha * next_logp[..., None])
    target = jax.lax.stop_gradient(project_distribution(values, p, atoms))
    logits = critic.apply(critic_params, t.obs, t.action)
    loss = -jnp.mean(jnp.sum(target[..., None, :] * jax.nn.log_softmax(logits, axis=-1), axis=(-2, -1)))
    q = q_values(critic, logits)
    return loss, {"critic_loss": loss, "q_mean": jnp.mean(q), "target_mean": jnp.mean(jnp.sum(target * atoms, axis=-1))}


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
