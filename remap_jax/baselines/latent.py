"""CEMRL (Bing et al. 2022) and MELTS (the paper's Bayesian non-parametric baseline): the meta
stage's task inference, trained on the body itself, with SAC acting on the body directly.

Both are what ReMAP's meta stage (:mod:`remap_jax.meta`) is, run on the target body in place
of the simplified agent; they differ from each other in the prior alone
(:class:`remap_jax.config.LatentConfig`, ``dpmm.prior``): a Gaussian mixture of a fixed number
of components (CEMRL, ``"gmm"``) or the Dirichlet-process mixture with birth and merge moves
(MELTS, ``"dpmm"``).

- A context entry is ``(x, v, r, x', v')`` of the body's abstract state ``R(s)``
  (:func:`remap_jax.vae.context_row`, :func:`context_rows`): what ReMAP's encoder reads on the
  body at deployment, so that the comparison is between where and how the task inference is
  learned, not what it sees.
- The GRU encoder and the decoder ``(z, a, R(s)) -> (R(s'), r, task)`` (``a`` the body's
  action) are :class:`remap_jax.vae.VAE`; they learn ``L_I = L_rec + beta_KL KL(q || prior)``
  (:func:`remap_jax.vae.inference_loss`, paper eq. `rec_loss`) from the replay, one step on each
  SAC batch, decoupled from the policy (no gradient from SAC into the encoder, as both methods
  train it).  A transition that ended its episode is left out of ``L_rec``: under auto-reset
  its next abstract state is the new episode's.
- The prior is refitted every ``refit_every`` env steps (one :func:`remap_jax.dpmm.update`,
  warm-started) on posterior samples of ``latent_buffer_size`` replay contexts; the KL is to
  ``N(0, I)`` until its first fit, as in the meta stage.
- SAC sees ``(s, z)``: ``z`` a posterior sample when it acts in training and in its updates
  (the next state's ``z`` from the window with the transition pushed in; the same ``z`` where
  the episode ended), the posterior mean when it is scored.
"""

from __future__ import annotations

import envs._quiet  # noqa: F401  (before brax: its and mujoco.mjx's import-time noise)

# isort: split

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax
from brax.envs.base import Env, State

from envs import tasks as T
from remap_jax import dpmm
from remap_jax import vae as V
from remap_jax.baselines import context as C
from remap_jax.baselines.context import ContextBatch, ContextLearner, ContextProgram, policy_obs
from remap_jax.config import LatentConfig, validate
from remap_jax.hparams import MetaStageHParams
from remap_jax.sac import losses as L
from remap_jax.sac.agent import AgentState, make_agent


class LatentState(NamedTuple):
    agent: AgentState  # SAC over (s, z)
    vae: dict
    vae_opt: optax.OptState
    prior: dpmm.DPMMState
    fitted: jax.Array  # bool: the prior has been fitted at least once


def abstract(stack: Env, s: State) -> jax.Array:
    """``R(s) = (x, v)`` of a batch of states, ``(num_envs, 2)``."""
    return jnp.stack(stack.abstract_state(s), axis=-1)


def context_rows(obs_size: int, act_size: int) -> C.ContextRows:
    """The meta stage's context entries on a body: ``(x, v, r, x', v')``, kept in the replay as
    ``entry``."""
    return C.ContextRows(V.CONTEXT_WIDTH, lambda stack, s, a, ns: {"entry": V.context_row(abstract(stack, s), ns.reward, abstract(stack, ns))},
                         lambda f: f["entry"])  # fmt: skip


def make_learner(obs_size: int, act_size: int, cfg: LatentConfig) -> ContextLearner:
    """The learner of ``cfg`` for a body of ``obs_size`` observations and ``act_size`` actions."""
    agent = make_agent(obs_size + cfg.latent_dim, act_size, cfg.sac)
    vae = V.VAE(cfg.gru_hidden, cfg.latent_dim, cfg.decoder_hidden)

    def opt(hp: MetaStageHParams):
        return optax.adam(hp.meta.lr_vae)

    def encode(params, ctx, mask):
        return vae.apply(params, ctx, mask, method=V.VAE.encode)

    def init(key: jax.Array, hp: MetaStageHParams) -> LatentState:
        k_v, k_a, k_p = jax.random.split(key, 3)
        z = jnp.zeros
        params = vae.init(k_v, z((1, cfg.context_len, V.CONTEXT_WIDTH)), z((1, cfg.context_len)), z((1, act_size)), z((1, 2)), k_v)
        prior = dpmm.init(k_p, cfg.dpmm, jax.random.normal(k_p, (cfg.latent_buffer_size, cfg.latent_dim)), hp.dpmm)
        return LatentState(agent.init(k_a, hp.sac), params, opt(hp).init(params), prior, jnp.array(False))

    def posterior(state: LatentState, ctx: jax.Array, mask: jax.Array) -> tuple[jax.Array, jax.Array]:
        mean, logvar = encode(state.vae, ctx, mask)
        return mean, jnp.exp(logvar)

    def update(state: LatentState, batch: ContextBatch, hp: MetaStageHParams, key: jax.Array) -> tuple[LatentState, dict]:
        k_z, k_n, k_a, k_v = jax.random.split(key, 4)
        ended = batch.done > 0
        n_ctx, n_mask = V.push(batch.ctx, batch.mask, batch.row)
        # both windows in one pass of the GRU (one scan over the context instead of two)
        mean, logvar = encode(state.vae, jnp.concatenate([batch.ctx, n_ctx]), jnp.concatenate([batch.mask, n_mask]))
        B = batch.ctx.shape[0]
        z, z_next = V.sample_latent(mean[:B], logvar[:B], k_z), V.sample_latent(mean[B:], logvar[B:], k_n)
        z, z_next = jax.lax.stop_gradient(z), jax.lax.stop_gradient(jnp.where(ended[:, None], z, z_next))
        t = L.Transition(
            policy_obs(batch.obs, z), batch.action, batch.reward, policy_obs(batch.next_obs, z_next), batch.done, batch.truncation
        )
        ag, a_info = agent.update(state.agent, t, hp.sac, k_a)
        e = batch.row  # (x, v, r, x', v') of the transition
        rows = {"ctx": batch.ctx, "mask": batch.mask, "action": batch.action, "obs": e[:, 0:2], "next_obs": e[:, 3:5], "reward": e[:, 2],
                "task_id": batch.task_id, "weight": 1.0 - ended}  # fmt: skip
        (_, info), g = jax.value_and_grad(V.inference_loss, has_aux=True)(state.vae, vae, rows, state.prior, state.fitted, hp.meta, k_v)
        upd, vae_opt = opt(hp).update(g, state.vae_opt, state.vae)
        return state._replace(agent=ag, vae=optax.apply_updates(state.vae, upd), vae_opt=vae_opt), {**a_info, **info}

    def refit(state: LatentState, ctx: jax.Array, mask: jax.Array, hp: MetaStageHParams, key: jax.Array) -> tuple[LatentState, dict]:
        """One pass of the prior on posterior samples of the contexts ``ctx`` (the first
        initialises it from them, as the meta stage's first epoch does)."""
        k_e, k_i = jax.random.split(key)
        z = V.latent_samples(vae, state.vae, ctx, mask, k_e)
        start = jax.lax.cond(state.fitted, lambda: state.prior, lambda: dpmm.init(k_i, cfg.dpmm, z, hp.dpmm))
        prior, info = dpmm.update(start, z)
        return state._replace(prior=prior, fitted=jnp.array(True)), {"components": info["n_effective"], "prior_elbo": info["elbo"]}

    def act_deterministic(state: LatentState, obs: jax.Array, z: jax.Array) -> jax.Array:
        return agent.act_deterministic(state.agent, policy_obs(obs, z))

    return ContextLearner(init, update, posterior, act_deterministic, agent, refit)


def learner_of(cfg: LatentConfig) -> Callable[[int, int], ContextLearner]:
    """``(obs_size, act_size) ->`` :func:`make_learner` of ``cfg`` for a body."""
    return lambda obs_size, act_size: make_learner(obs_size, act_size, cfg)


def make_train(
    make_stack: Callable[[int, bool], Env], cfg: LatentConfig, step_metrics: Callable[[State], dict[str, jax.Array]]
) -> ContextProgram:
    """CEMRL or MELTS (``cfg``) on the stacks ``make_stack(num_envs, training)`` builds: the
    context methods' loop (:func:`remap_jax.baselines.context.make_train`) with this learner,
    the prior refitted every ``cfg.refit_every`` env steps."""
    validate(cfg)
    return C.make_train(
        make_stack, cfg.sac, cfg.context_len, learner_of(cfg), context_rows, step_metrics, cfg.refit_every, cfg.latent_buffer_size
    )


def make_eval(cfg: LatentConfig, episodes: int, records: int, record_every: int) -> Callable[[LatentState, jax.Array, T.Task], dict]:
    """CEMRL or MELTS scored as the deployment protocol scores ReMAP
    (:func:`remap_jax.baselines.context.make_eval`): one episode per task, the deterministic
    action on the posterior mean of the episode's window."""
    validate(cfg)
    return C.make_eval(cfg.env, cfg.context_len, learner_of(cfg), context_rows, episodes, records, record_every)
