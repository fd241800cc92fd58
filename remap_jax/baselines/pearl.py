"""PEARL's task inference and update (Rakelly et al. 2019, "Efficient Off-Policy Meta-Reinforcement
Learning via Probabilistic Context Variables"): a permutation-invariant context encoder, SAC on
``(s, z)``.

Each context transition ``c_n = (s, a, r, s')`` gives a Gaussian factor
``Psi(z | c_n) = N(mu_n, diag sigma_n^2)`` (an MLP, ``sigma^2`` through a softplus), and the
posterior is the paper's factored ``q(z | c) ~ prod_n Psi(z | c_n)``, normalised as its code
forms it (no prior factor):

    1 / sigma^2 = sum_n 1 / sigma_n^2,        mu = sigma^2 * sum_n mu_n / sigma_n^2

per latent dimension.  The order of the transitions cannot matter; a masked (padded) transition
is no factor; an empty context gives the prior ``N(0, I)``, which is what PEARL samples ``z``
from before it has seen a transition of the task.  The KL of the training loss is to that prior
(:func:`remap_jax.vae.kl_standard_normal`).

:func:`make_learner` is the paper's meta-training step (its Algorithm 1, the inner loop): ``z``
a reparameterised sample of the posterior of a context from the row's task; the encoder trained
by the critic's loss and the KL (``L_critic + kl_weight * KL``: the encoder learns from the
Bellman update, not from a reconstruction), the actor and the temperature on the same ``z``
without a gradient into the encoder.
"""

from __future__ import annotations

import envs._quiet  # noqa: F401  (before brax: its and mujoco.mjx's import-time noise)

# isort: split

from collections.abc import Callable, Sequence
from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from brax.envs.base import Env, State

from envs import tasks as T
from remap_jax import vae as V
from remap_jax.baselines import context as C
from remap_jax.baselines.context import ContextBatch, ContextLearner, ContextProgram, policy_obs
from remap_jax.config import PearlConfig, SACConfig, validate
from remap_jax.hparams import PearlStageHParams
from remap_jax.sac import losses as L
from remap_jax.sac.agent import AgentState, make_agent
from remap_jax.sac.networks import MLP

MIN_VAR = 1e-7  # the least factor variance (the reciprocal stays finite)


def product_of_gaussians(mean: jax.Array, var: jax.Array, mask: jax.Array) -> tuple[jax.Array, jax.Array]:
    """The normalised product of the factors ``N(mean[..., n, :], var[..., n, :])`` over the
    transitions ``n`` where ``mask[..., n] > 0``: ``(mean, var)`` of shape ``(..., latent)``.
    With no unmasked factor the result is ``N(0, I)``."""
    keep = (mask > 0)[..., None]
    precision = jnp.where(keep, 1.0 / jnp.maximum(var, MIN_VAR), 0.0)
    total = jnp.sum(precision, axis=-2)
    empty = jnp.sum(keep, axis=-2) == 0
    post_var = jnp.where(empty, 1.0, 1.0 / jnp.where(empty, 1.0, total))
    post_mean = jnp.where(empty, 0.0, post_var * jnp.sum(precision * jnp.where(keep, mean, 0.0), axis=-2))
    return post_mean, post_var


def transition_rows(obs: jax.Array, action: jax.Array, reward: jax.Array, next_obs: jax.Array) -> jax.Array:
    """One context entry per transition: ``(s, a, r, s')`` concatenated, ``(..., 2 obs + act + 1)``."""
    return jnp.concatenate([obs, action, jnp.asarray(reward)[..., None], next_obs], axis=-1).astype(jnp.float32)


class ContextEncoder(nn.Module):
    """``(ctx (..., N, width), mask (..., N)) -> (mean, var)`` of ``q(z | c)``: the same MLP on
    every transition (PEARL's three hidden layers of 200), its factors multiplied by
    :func:`product_of_gaussians`."""

    latent_dim: int
    hidden: Sequence[int] = (200, 200, 200)

    @nn.compact
    def __call__(self, ctx: jax.Array, mask: jax.Array) -> tuple[jax.Array, jax.Array]:
        out = MLP(tuple(self.hidden), 2 * self.latent_dim)(ctx)
        mean, raw = jnp.split(out, 2, axis=-1)
        return product_of_gaussians(mean, jax.nn.softplus(raw), mask)


class PearlState(NamedTuple):
    agent: AgentState  # SAC over (s, z)
    encoder: dict
    encoder_opt: optax.OptState


def make_learner(
    obs_size: int, act_size: int, latent_dim: int, sac: SACConfig, encoder_hidden: Sequence[int] = (200, 200, 200)
) -> ContextLearner:
    """PEARL's learner for a body of ``obs_size`` observations and ``act_size`` actions
    (:class:`remap_jax.baselines.context.ContextLearner`; no refitted prior)."""
    agent = make_agent(obs_size + latent_dim, act_size, sac)
    encoder = ContextEncoder(latent_dim, tuple(encoder_hidden))
    width = context_rows(obs_size, act_size).width

    def init(key: jax.Array, hp: PearlStageHParams) -> PearlState:
        k_a, k_e = jax.random.split(key)
        params = encoder.init(k_e, jnp.zeros((1, width)), jnp.ones(1))
        return PearlState(agent.init(k_a, hp.sac), params, optax.adam(hp.pearl.lr_encoder).init(params))

    def posterior(state: PearlState, ctx: jax.Array, mask: jax.Array) -> tuple[jax.Array, jax.Array]:
        return encoder.apply(state.encoder, ctx, mask)

    def sample_z(params: dict, ctx: jax.Array, mask: jax.Array, key: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
        mean, var = encoder.apply(params, ctx, mask)
        return mean + jnp.sqrt(var) * jax.random.normal(key, mean.shape), mean, var

    def update(state: PearlState, batch: ContextBatch, hp: PearlStageHParams, key: jax.Array) -> tuple[PearlState, dict]:
        k_z, k_c, k_a = jax.random.split(key, 3)
        ag = state.agent

        def encoder_loss(params):
            z, mean, var = sample_z(params, batch.ctx, batch.mask, k_z)
            t = L.Transition(agent.normalize(ag, policy_obs(batch.obs, z)), batch.action, batch.reward,
                             agent.normalize(ag, policy_obs(batch.next_obs, jax.lax.stop_gradient(z))), batch.done, batch.truncation)  # fmt: skip
            critic, _ = L.critic_loss(ag.critic_params, ag.target_params, ag.actor_params, ag.log_alpha, t, k_c, hp.sac.gamma,
                                         agent.actor, agent.critic)  # fmt: skip
            kl = jnp.mean(V.kl_standard_normal(mean, jnp.log(var)))
            return critic + hp.pearl.kl_weight * kl, (z, {"kl": kl, "posterior_var": jnp.mean(var)})

        (loss, (z, info)), g = jax.value_and_grad(encoder_loss, has_aux=True)(state.encoder)
        upd, enc_opt = optax.adam(hp.pearl.lr_encoder).update(g, state.encoder_opt, state.encoder)
        z = jax.lax.stop_gradient(z)  # the same sample: the critics' and actor's step sees what the encoder's did
        t = L.Transition(policy_obs(batch.obs, z), batch.action, batch.reward, policy_obs(batch.next_obs, z), batch.done, batch.truncation)
        ag, a_info = agent.update(ag, t, hp.sac, k_a)
        return PearlState(ag, optax.apply_updates(state.encoder, upd), enc_opt), {**a_info, **info, "encoder_loss": loss}

    def act_deterministic(state: PearlState, obs: jax.Array, z: jax.Array) -> jax.Array:
        return agent.act_deterministic(state.agent, policy_obs(obs, z))

    return ContextLearner(init, update, posterior, act_deterministic, agent)


def learner_of(cfg: PearlConfig) -> Callable[[int, int], ContextLearner]:
    """``(obs_size, act_size) -> `` :func:`make_learner` of ``cfg`` for a body."""
    return lambda obs_size, act_size: make_learner(obs_size, act_size, cfg.latent_dim, cfg.sac, cfg.encoder_hidden)


def context_rows(obs_size: int, act_size: int) -> C.ContextRows:
    """PEARL's context entries: the transition itself (:func:`transition_rows`)."""
    return C.ContextRows(2 * obs_size + act_size + 1, lambda stack, s, a, ns: {},
                         lambda f: transition_rows(f["obs"], f["action"], f["reward"], f["next_obs"]))  # fmt: skip


def make_train(
    make_stack: Callable[[int, bool], Env], cfg: PearlConfig, step_metrics: Callable[[State], dict[str, jax.Array]]
) -> ContextProgram:
    """PEARL on the stacks ``make_stack(num_envs, training)`` builds: the context methods' loop
    (:func:`remap_jax.baselines.context.make_train`) with PEARL's learner (:func:`make_learner`)
    and entries (:func:`context_rows`).  Each env acts with ``z`` sampled from the posterior of
    its episode's last ``context_len`` transitions (none at the episode's start: the prior)."""
    validate(cfg)
    return C.make_train(make_stack, cfg.sac, cfg.context_len, learner_of(cfg), context_rows, step_metrics)


def make_eval(cfg: PearlConfig, episodes: int, records: int, record_every: int) -> Callable[[PearlState, jax.Array, T.Task], dict]:
    """PEARL scored as the deployment protocol scores ReMAP
    (:func:`remap_jax.baselines.context.make_eval`): one episode per task, the deterministic
    action on the posterior mean of the episode's window."""
    validate(cfg)
    return C.make_eval(cfg.env, cfg.context_len, learner_of(cfg), context_rows, episodes, records, record_every)
