"""SAC on any registered env: ``make_train(env_cfg, cfg) -> (init, run_chunk, train)``.

``init(key, hparams) -> SACState`` builds networks, optimizers, the vmapped envs and the replay
buffer, and fills the buffer with ``prefill_steps`` random-action steps per env.
``run_chunk(state, hparams, n) -> (state, metrics)`` runs ``n`` vectorized env steps, each
followed by ``grad_updates_per_step`` gradient updates, as one ``lax.scan``; the Python driver
calls it chunk by chunk to checkpoint and log.  ``train(key, hparams, n)`` is both in one pure
function, so seeds and hyperparameter sweeps are ``jax.vmap(train)``.  ``evaluate(state, key)``
rolls the deterministic policy for one episode per env.

Still to come (issue 4): observation normalisation, the ``sac_train.py`` / ``sweep.py``
drivers with checkpoints, and the benchmark against brax's SAC.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax

import envs
from remap_jax import replay
from remap_jax.config import EnvConfig, SACConfig, SACHParams, validate
from remap_jax.sac import losses as L
from remap_jax.sac.networks import Actor, TwinCritic, mean_action, sample_action


class SACState(NamedTuple):
    actor_params: dict
    critic_params: dict
    target_params: dict
    log_alpha: jax.Array
    actor_opt: optax.OptState
    critic_opt: optax.OptState
    alpha_opt: optax.OptState
    env_state: envs.wrappers.State
    buffer: replay.ReplayState
    key: jax.Array
    env_steps: jax.Array  # int32, transitions simulated (prefill included)
    grad_steps: jax.Array  # int32


def make_train(env_cfg: EnvConfig, cfg: SACConfig) -> tuple[Callable, Callable, Callable, Callable]:
    validate(env_cfg)
    validate(cfg)
    env = envs.make_from_config(env_cfg)
    stack = envs.wrap(env, cfg.num_envs)
    obs_size, act_size = env.observation_size, env.action_size
    actor, critic = Actor(cfg.hidden, act_size), TwinCritic(cfg.hidden)

    def optimizers(hp: SACHParams):
        return optax.adam(hp.lr_actor), optax.adam(hp.lr_critic), optax.adam(hp.lr_alpha)

    def transition(s, a, ns) -> L.Transition:
        return L.Transition(s.obs, a, ns.reward, ns.info["last_obs"], ns.done, ns.info["truncation"])

    def env_step(state: SACState, key: jax.Array, random: bool) -> tuple[SACState, dict]:
        s = state.env_state
        if random:
            a = jax.random.uniform(key, (cfg.num_envs, act_size), minval=-1.0, maxval=1.0)
        else:
            a, _ = sample_action(actor, state.actor_params, s.obs, key)
        ns = stack.step(s, a)
        buf = replay.add(state.buffer, transition(s, a, ns))
        metrics = {
            "reward": jnp.mean(ns.reward),
            "episodes_done": jnp.sum(ns.done),
            "tracking_error": jnp.mean(ns.metrics["tracking_error"]),
        }
        return state._replace(env_state=ns, buffer=buf, env_steps=state.env_steps + cfg.num_envs), metrics

    def init(key: jax.Array, hp: SACHParams) -> SACState:
        k_a, k_c, k_env, k_pre, key = jax.random.split(key, 5)
        actor_params = actor.init(k_a, jnp.zeros(obs_size))
        critic_params = critic.init(k_c, jnp.zeros(obs_size), jnp.zeros(act_size))
        log_alpha = jnp.log(hp.init_alpha)
        o_a, o_c, o_al = optimizers(hp)
        env_state = stack.reset(k_env)
        example = jax.tree_util.tree_map(lambda x: x[0], transition(env_state, jnp.zeros((cfg.num_envs, act_size)), env_state))
        state = SACState(
            actor_params, critic_params, critic_params, log_alpha, o_a.init(actor_params), o_c.init(critic_params), o_al.init(log_alpha),
            env_state, replay.init(example, cfg.replay_size), key, jnp.int32(0), jnp.int32(0),
        )  # fmt: skip
        state, _ = jax.lax.scan(lambda st, k: env_step(st, k, True), state, jax.random.split(k_pre, max(cfg.prefill_steps, 1)))
        return state

    def update(state: SACState, hp: SACHParams, key: jax.Array) -> tuple[SACState, dict]:
        k_s, k_c, k_a, k_al = jax.random.split(key, 4)
        o_a, o_c, o_al = optimizers(hp)
        batch = replay.sample(state.buffer, k_s, cfg.batch_size)
        (_, c_info), g = jax.value_and_grad(L.critic_loss, has_aux=True)(
            state.critic_params, state.target_params, state.actor_params, state.log_alpha, batch, k_c, hp.gamma, actor, critic
        )
        upd, critic_opt = o_c.update(g, state.critic_opt)
        critic_params = optax.apply_updates(state.critic_params, upd)
        (_, a_info), g = jax.value_and_grad(L.actor_loss, has_aux=True)(
            state.actor_params, critic_params, state.log_alpha, batch, k_a, actor, critic
        )
        upd, actor_opt = o_a.update(g, state.actor_opt)
        actor_params = optax.apply_updates(state.actor_params, upd)
        target_entropy = -hp.target_entropy_scale * act_size
        (_, al_info), g = jax.value_and_grad(L.alpha_loss, has_aux=True)(state.log_alpha, actor_params, batch, k_al, target_entropy, actor)
        upd, alpha_opt = o_al.update(g, state.alpha_opt)
        log_alpha = optax.apply_updates(state.log_alpha, upd)
        state = state._replace(
            actor_params=actor_params, critic_params=critic_params, target_params=L.polyak(state.target_params, critic_params, hp.tau),
            log_alpha=log_alpha, actor_opt=actor_opt, critic_opt=critic_opt, alpha_opt=alpha_opt, grad_steps=state.grad_steps + 1,
        )  # fmt: skip
        return state, {**c_info, **a_info, **al_info}

    def run_chunk(state: SACState, hp: SACHParams, n_steps: int) -> tuple[SACState, dict]:
        def one(state, _):
            key, k_env, k_up = jax.random.split(state.key, 3)
            state, m_env = env_step(state._replace(key=key), k_env, False)
            state, m_up = jax.lax.scan(lambda st, k: update(st, hp, k), state, jax.random.split(k_up, cfg.grad_updates_per_step))
            return state, {**m_env, **jax.tree_util.tree_map(jnp.mean, m_up)}

        state, metrics = jax.lax.scan(one, state, None, length=n_steps)
        return state, jax.tree_util.tree_map(jnp.mean, metrics)

    def train(key: jax.Array, hp: SACHParams, n_steps: int) -> tuple[SACState, dict]:
        return run_chunk(init(key, hp), hp, n_steps)

    eval_stack = envs.wrap(env, cfg.num_envs, auto_reset=False)

    def evaluate(state: SACState, key: jax.Array) -> dict:
        """One deterministic episode per env (mean action) on fresh tasks: per-step task reward
        and tracking error ``|target - Phi_u(s)|``, averaged over envs, shape (horizon,)."""

        def one(s, _):
            ns = eval_stack.step(s, mean_action(actor, state.actor_params, s.obs))
            alive = 1.0 - s.done  # a body that fell keeps its last error, reward counts stop
            return ns, (ns.reward * alive, jnp.where(alive > 0, ns.metrics["tracking_error"], s.metrics["tracking_error"]))

        _, (rew, err) = jax.lax.scan(one, eval_stack.reset(key), None, length=env_cfg.horizon)
        return {"return": jnp.mean(jnp.sum(rew, axis=0)), "tracking_error_per_step": jnp.mean(err, axis=1)}

    return init, run_chunk, train, evaluate
