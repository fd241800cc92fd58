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
from remap_jax import replay
from remap_jax import vae as V
from remap_jax.baselines.scoring import records_of, scored_step, scoring_stack
from remap_jax.config import PearlConfig, SACConfig, validate
from remap_jax.hparams import PearlStageHParams
from remap_jax.sac import losses as L
from remap_jax.sac.agent import Agent, AgentState, make_agent
from remap_jax.sac.networks import MLP
from remap_jax.sac.train import chunk_scan, prefill_scan
from remap_jax.sac.train import transition as sac_transition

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


class ContextBatch(NamedTuple):
    """Replay rows with a context of their task: ``ctx (B, N, width)`` and its ``mask (B, N)``
    (:func:`transition_rows`), and the transition to learn from."""

    ctx: jax.Array
    mask: jax.Array
    obs: jax.Array
    action: jax.Array
    reward: jax.Array
    next_obs: jax.Array
    done: jax.Array
    truncation: jax.Array


class PearlState(NamedTuple):
    agent: AgentState  # SAC over (s, z)
    encoder: dict
    encoder_opt: optax.OptState


class PearlLearner(NamedTuple):
    init: Callable[[jax.Array, PearlStageHParams], PearlState]
    update: Callable[[PearlState, ContextBatch, PearlStageHParams, jax.Array], tuple[PearlState, dict]]
    posterior: Callable[[PearlState, jax.Array, jax.Array], tuple[jax.Array, jax.Array]]
    act: Callable[[PearlState, jax.Array, jax.Array, jax.Array], jax.Array]
    act_deterministic: Callable[[PearlState, jax.Array, jax.Array], jax.Array]
    agent: Agent
    encoder: ContextEncoder


def policy_obs(obs: jax.Array, z: jax.Array) -> jax.Array:
    """What PEARL's actor and critics see: ``(s, z)``."""
    return jnp.concatenate([obs, z], axis=-1)


def make_learner(
    obs_size: int, act_size: int, latent_dim: int, sac: SACConfig, encoder_hidden: Sequence[int] = (200, 200, 200)
) -> PearlLearner:
    """PEARL's learner for a body of ``obs_size`` observations and ``act_size`` actions."""
    agent = make_agent(obs_size + latent_dim, act_size, sac)
    encoder = ContextEncoder(latent_dim, tuple(encoder_hidden))
    width = 2 * obs_size + act_size + 1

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

    def act(state: PearlState, obs: jax.Array, z: jax.Array, key: jax.Array) -> jax.Array:
        return agent.act(state.agent, policy_obs(obs, z), key)

    def act_deterministic(state: PearlState, obs: jax.Array, z: jax.Array) -> jax.Array:
        return agent.act_deterministic(state.agent, policy_obs(obs, z))

    return PearlLearner(init, update, posterior, act, act_deterministic, agent, encoder)


class PearlTrainState(NamedTuple):
    agent: PearlState
    env_state: State
    buffer: replay.ReplayState  # rows: a transition and its episode's uid
    ctx: jax.Array  # (num_envs, context_len, width): each env's window of its episode, oldest first
    mask: jax.Array  # (num_envs, context_len)
    episode: jax.Array  # (num_envs,) int32: the uid of each env's current episode (> 0, unique)
    key: jax.Array
    env_steps: jax.Array
    episodes: jax.Array


class PearlProgram(NamedTuple):
    init: Callable[[jax.Array, PearlStageHParams], PearlTrainState]
    run_chunk: Callable[[PearlTrainState, PearlStageHParams, int], tuple[PearlTrainState, dict]]
    evaluate: Callable[[PearlTrainState, jax.Array], dict]
    context_of: Callable[[replay.ReplayState, jax.Array], tuple[jax.Array, jax.Array]]
    learner: PearlLearner
    stack: Env


def make_train(
    make_stack: Callable[[int, bool], Env], cfg: PearlConfig, step_metrics: Callable[[State], dict[str, jax.Array]]
) -> PearlProgram:
    """PEARL on the stacks ``make_stack(num_envs, training)`` builds (as
    :func:`remap_jax.sac.train.make_train` takes them).

    Each env acts with ``z`` sampled from the posterior of its episode's last ``context_len``
    transitions (none at the episode's start: the prior); every task env samples a new task
    at each reset, so an episode is a task.  The replay keeps the transitions alone, each with
    its episode's uid; a sampled row's context is read back from the rows of the same env
    before it (``num_envs`` rows apart in the ring) that belong to the same episode, the window
    the env acted on (:func:`context_of`).  After ``sac.prefill_steps`` steps of uniform
    actions, each env step is followed by ``sac.grad_updates_per_step`` updates
    (:func:`make_learner`)."""
    validate(cfg)
    sac, n_ctx = cfg.sac, cfg.context_len
    stack, eval_stack = make_stack(sac.num_envs, True), make_stack(sac.num_envs, False)
    obs_size, act_size = stack.observation_size, stack.action_size
    learner = make_learner(obs_size, act_size, cfg.latent_dim, sac, cfg.encoder_hidden)
    width, num_envs = 2 * obs_size + act_size + 1, sac.num_envs

    def context_of(buf: replay.ReplayState, idx: jax.Array) -> tuple[jax.Array, jax.Array]:
        """The contexts of replay rows ``idx`` (B,): ``(B, context_len, width)`` oldest first, and
        their masks (1 where the row ``k`` steps back is filled and of the same episode)."""
        back = jnp.arange(n_ctx, 0, -1)  # context_len .. 1 steps back: oldest first
        prev = (idx[:, None] - num_envs * back[None, :]) % replay.capacity(buf)
        rows = replay.gather(buf, prev)
        filled = replay.age(buf, idx)[:, None] + num_envs * back[None, :] < buf.size
        mask = (filled & (rows["episode"] == buf.data["episode"][idx][:, None])).astype(jnp.float32)
        return transition_rows(rows["obs"], rows["action"], rows["reward"], rows["next_obs"]) * mask[..., None], mask

    def sample_batch(buf: replay.ReplayState, key: jax.Array) -> ContextBatch:
        idx = replay.sample_index(buf, key, sac.batch_size)
        row = replay.gather(buf, idx)
        ctx, mask = context_of(buf, idx)
        return ContextBatch(ctx, mask, row["obs"], row["action"], row["reward"], row["next_obs"], row["done"], row["truncation"])

    def env_step(state: PearlTrainState, key: jax.Array, prefill: bool) -> tuple[PearlTrainState, dict]:
        k_z, k_a = jax.random.split(key)
        s = state.env_state
        mean, var = learner.posterior(state.agent, state.ctx, state.mask)
        z = mean + jnp.sqrt(var) * jax.random.normal(k_z, mean.shape)
        obs_z = policy_obs(s.obs, z)
        a = (learner.agent.act_prefill if prefill else learner.agent.act)(state.agent.agent, obs_z, k_a)
        ns = stack.step(s, a)
        t = sac_transition(s, a, ns)
        buf = replay.add(state.buffer, {**t._asdict(), "episode": state.episode})
        ctx, mask = V.push(state.ctx, state.mask, transition_rows(t.obs, t.action, t.reward, t.next_obs))
        ended = ns.done > 0
        ctx, mask = jnp.where(ended[:, None, None], 0.0, ctx), jnp.where(ended[:, None], 0.0, mask)
        n_done = jnp.sum(ended).astype(jnp.int32)
        agent = state.agent._replace(agent=learner.agent.observe(state.agent.agent, obs_z))
        metrics = {"reward": jnp.mean(ns.reward), "episodes_done": n_done, **jax.tree_util.tree_map(jnp.mean, step_metrics(ns))}
        return state._replace(agent=agent, env_state=ns, buffer=buf, ctx=ctx, mask=mask, episode=jnp.where(ended, state.episode + num_envs, state.episode),
                              env_steps=state.env_steps + num_envs, episodes=state.episodes + n_done), metrics  # fmt: skip

    def init(key: jax.Array, hp: PearlStageHParams) -> PearlTrainState:
        k_agent, k_env, k_pre, key = jax.random.split(key, 4)
        env_state = stack.reset(k_env)
        t = sac_transition(env_state, jnp.zeros((num_envs, act_size)), env_state)
        example = jax.tree_util.tree_map(lambda x: x[0], {**t._asdict(), "episode": jnp.zeros(num_envs, jnp.int32)})
        state = PearlTrainState(learner.init(k_agent, hp), env_state, replay.init(example, sac.replay_size),
                                jnp.zeros((num_envs, n_ctx, width)), jnp.zeros((num_envs, n_ctx)), jnp.arange(1, num_envs + 1, dtype=jnp.int32),
                                key, jnp.int32(0), jnp.int32(0))  # fmt: skip
        return prefill_scan(env_step, state, k_pre, sac.prefill_steps)

    def run_chunk(state: PearlTrainState, hp: PearlStageHParams, n_steps: int) -> tuple[PearlTrainState, dict]:
        def update(state, key):
            def one(agent, k):
                k_b, k_u = jax.random.split(k)
                return learner.update(agent, sample_batch(state.buffer, k_b), hp, k_u)

            agent, m = jax.lax.scan(one, state.agent, jax.random.split(key, sac.grad_updates_per_step))
            return agent, jax.tree_util.tree_map(jnp.mean, m)

        state, metrics = chunk_scan(env_step, update, state, n_steps)
        return state, jax.tree_util.tree_map(jnp.mean, metrics)

    def evaluate(state: PearlTrainState, key: jax.Array) -> dict:
        """One episode per env on fresh tasks, the deterministic action on the posterior mean of
        the episode's window: the return and each of ``step_metrics`` per step."""

        def one(carry, _):
            s, ctx, mask = carry
            z, _ = learner.posterior(state.agent, ctx, mask)
            a = learner.act_deterministic(state.agent, s.obs, z)
            ns = eval_stack.step(s, a)
            ctx, mask = V.push(ctx, mask, transition_rows(s.obs, a, ns.reward, ns.obs))
            alive = 1.0 - s.done
            kept = jax.tree_util.tree_map(lambda new, old: jnp.where(alive > 0, new, old), step_metrics(ns), step_metrics(s))
            return (ns, ctx, mask), (ns.reward * alive, kept)

        s0 = eval_stack.reset(key)
        carry = (s0, jnp.zeros((num_envs, n_ctx, width)), jnp.zeros((num_envs, n_ctx)))
        _, (rew, per_step) = jax.lax.scan(one, carry, None, length=cfg.env.horizon)
        return {"return": jnp.mean(jnp.sum(rew, axis=0)), **{f"{k}_per_step": jnp.mean(v, axis=1) for k, v in per_step.items()}}

    return PearlProgram(init, run_chunk, evaluate, context_of, learner, stack)


def make_eval(cfg: PearlConfig, episodes: int, records: int, record_every: int) -> Callable[[PearlState, jax.Array, T.Task], dict]:
    """PEARL scored as the deployment protocol scores ReMAP: ``run(state, key, task)`` plays one
    episode per task of ``task`` (``episodes`` of them, :func:`remap_jax.deploy.episode_tasks`)
    with the deterministic action on the posterior mean of the episode's window, and records
    the squared error ``(target - Phi_u(s))^2`` every ``record_every`` env steps, ``records``
    times (the shared time axis: ``record_every`` env steps of simulated time a record, where a
    ReMAP record is one stride).  An episode that falls stays where it fell (its error is held)
    and its low-level step is recorded.  Returns :func:`remap_jax.deploy.summarize`'s records:
    ``sq_error (E, records)``, ``fall_step (E,)`` (-1: it did not fall), ``task_id``, ``target``."""
    validate(cfg)
    steps = records * record_every
    body, stack = scoring_stack(cfg.env, episodes, steps)
    learner = make_learner(body.observation_size, body.action_size, cfg.latent_dim, cfg.sac, cfg.encoder_hidden)
    width = 2 * body.observation_size + body.action_size + 1

    def run(state: PearlState, key: jax.Array, task: T.Task) -> dict:
        def one(carry, t):
            s, ctx, mask, alive, fall_step = carry
            z, _ = learner.posterior(state, ctx, mask)
            a = learner.act_deterministic(state, s.obs, z)
            ns = stack.step(s, a)
            ctx, mask = V.push(ctx, mask, transition_rows(s.obs, a, ns.reward, ns.obs))
            s, alive, fall_step, sq = scored_step(stack, task, s, ns, alive, fall_step, t)
            return (s, ctx, mask, alive, fall_step), sq

        carry = (stack.reset_with_task(key, task), jnp.zeros((episodes, cfg.context_len, width)), jnp.zeros((episodes, cfg.context_len)),
                 jnp.ones(episodes), jnp.full((episodes,), -1, jnp.int32))  # fmt: skip
        (_, _, _, _, fall_step), sq = jax.lax.scan(one, carry, jnp.arange(steps))
        return {"sq_error": records_of(sq, record_every), "fall_step": fall_step, "task_id": task.task_id, "target": task.target}

    return run
