"""The SAC learner without an environment: ``make_agent(obs_size, act_size, cfg) -> Agent``.

Three users share it: :mod:`remap_jax.sac.train` (SAC on a vmapped env: the low-level
controllers and ``sac_train.py``), the high-level policy of :mod:`remap_jax.meta` (observations
``(s, sg(z))`` built from the encoder) and the stride predictor of :mod:`remap_jax.deploy`.

``Agent`` is a set of pure functions over an :class:`AgentState` pytree:
``init(key, hp)``, ``update(state, batch, hp, key) -> (state, info)`` (one gradient step of the
critic, actor and temperature, then the Polyak target update), ``update_many(state, batches,
hp, key)`` (a scan of such steps over stacked batches), ``observe(state, obs)`` (the
running observation statistics, a no-op unless ``cfg.normalize_observations``), ``act``,
``act_deterministic`` and ``act_prefill`` (the replay prefill's actions, ``cfg.prefill_policy``).
Replay holds raw observations; they are normalised with the current statistics when sampled,
as brax's SAC does.
"""

from __future__ import annotations

import envs._quiet  # noqa: F401  (before brax: its and mujoco.mjx's import-time noise)

# isort: split

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax
from brax.training.acme import running_statistics, specs

from remap_jax import parallel as data_parallel
from remap_jax.config import UNSHARDED, ParallelConfig, SACConfig
from remap_jax.hparams import SACHParams
from remap_jax.sac import losses as L
from remap_jax.sac.networks import Actor, TwinCritic, mean_action, sample_action


class AgentState(NamedTuple):
    actor_params: dict
    critic_params: dict
    target_params: dict
    log_alpha: jax.Array
    actor_opt: optax.OptState
    critic_opt: optax.OptState
    alpha_opt: optax.OptState
    obs_stats: running_statistics.RunningStatisticsState
    grad_steps: jax.Array  # int32


class Agent(NamedTuple):
    init: Callable[[jax.Array, SACHParams], AgentState]
    update: Callable[[AgentState, L.Transition, SACHParams, jax.Array], tuple[AgentState, dict]]
    update_many: Callable[..., tuple[AgentState, dict]]
    observe: Callable[[AgentState, jax.Array], AgentState]
    act: Callable[[AgentState, jax.Array, jax.Array], jax.Array]
    act_deterministic: Callable[[AgentState, jax.Array], jax.Array]
    act_prefill: Callable[[AgentState, jax.Array, jax.Array], jax.Array]
    normalize: Callable[[AgentState, jax.Array], jax.Array]
    actor: Actor
    critic: TwinCritic


def optimizers(hp: SACHParams, flat: bool = False, weight_decay: float = 0.0) -> tuple[optax.GradientTransformation, ...]:
    """Adam for the actor, the critics and the temperature (learning rates are sweepable).
    ``flat`` (``SACConfig.flat_optimizer``) runs each network's Adam on its parameters raveled
    into one vector (``optax.flatten``): the same arithmetic in a few kernels instead of a few
    per parameter array.  ``weight_decay > 0`` (``SACConfig.weight_decay``) makes the actor's
    and critics' Adam AdamW (decoupled weight decay, Loshchilov & Hutter 2019)."""
    wrap = optax.flatten if flat else (lambda o: o)

    def net(lr):
        return wrap(optax.adamw(lr, weight_decay=weight_decay) if weight_decay > 0 else optax.adam(lr))

    return net(hp.lr_actor), net(hp.lr_critic), optax.adam(hp.lr_alpha)


def make_agent(
    obs_size: int, act_size: int, cfg: SACConfig, action_mask: jax.Array | None = None, parallel: ParallelConfig = UNSHARDED
) -> Agent:
    """The learner for ``obs_size``-dim observations and ``act_size``-dim actions, run in the data
    shards of ``parallel`` (:mod:`remap_jax.parallel`; the default: unsharded).

    ``action_mask`` (``(act_size,)`` of 0/1, may be traced) trains a policy padded to
    ``act_size`` dimensions as one over the unmasked ones: masked dimensions are 0 in every
    action and absent from the log-probabilities, and the target entropy counts only the
    unmasked ones (:func:`~remap_jax.sac.networks.sample_action`).  Several bodies'
    controllers share one vmapped update that way (:mod:`remap_jax.low_level_group`)."""
    actor = Actor(cfg.hidden, act_size, cfg.std_head, cfg.compute_dtype)
    critic = TwinCritic(cfg.critic_hidden or cfg.hidden, cfg.stacked_critics, cfg.critic_layer_norm, cfg.num_atoms, cfg.v_min, cfg.v_max,
                        cfg.compute_dtype)  # fmt: skip
    act_dims = act_size if action_mask is None else jnp.sum(action_mask)

    def normalize(state: AgentState, obs: jax.Array) -> jax.Array:
        if not cfg.normalize_observations:
            return obs
        return running_statistics.normalize(obs, state.obs_stats, max_abs_value=cfg.obs_clip or None)

    def observe(state: AgentState, obs: jax.Array) -> AgentState:
        if not cfg.normalize_observations:
            return state
        axis = data_parallel.AXIS if data_parallel.sharded(parallel) else None
        return state._replace(obs_stats=running_statistics.update(state.obs_stats, obs, pmap_axis_name=axis))

    def init(key: jax.Array, hp: SACHParams) -> AgentState:
        k_a, k_c = jax.random.split(key)
        actor_params = actor.init(k_a, jnp.zeros(obs_size))
        critic_params = critic.init(k_c, jnp.zeros(obs_size), jnp.zeros(act_size))
        log_alpha = jnp.log(hp.init_alpha)
        o_a, o_c, o_al = optimizers(hp, cfg.flat_optimizer, cfg.weight_decay)
        stats = running_statistics.init_state(specs.Array((obs_size,), jnp.dtype("float32")))
        return AgentState(
            actor_params, critic_params, critic_params, log_alpha, o_a.init(actor_params), o_c.init(critic_params), o_al.init(log_alpha),
            stats, jnp.int32(0),
        )  # fmt: skip

    def step(state: AgentState, batch: L.Transition, hp: SACHParams, key: jax.Array, policy: bool = True) -> tuple[AgentState, dict]:
        # one gradient step on a batch whose observations are already normalised; data-parallel
        # shards (parallel.data_shards > 1) average each gradient across shards, so every shard
        # applies the same update to its copy of the parameters.  ``policy=False`` (a static
        # choice, SACConfig.policy_delay) steps the critics and their targets only
        k_c, k_a = jax.random.split(key)
        o_a, o_c, o_al = optimizers(hp, cfg.flat_optimizer, cfg.weight_decay)
        (_, c_info), g = jax.value_and_grad(L.critic_loss, has_aux=True)(
            state.critic_params, state.target_params, state.actor_params, state.log_alpha, batch, k_c, hp.gamma, actor, critic, action_mask
        )
        upd, critic_opt = o_c.update(data_parallel.mean(g, parallel), state.critic_opt, state.critic_params)
        critic_params = optax.apply_updates(state.critic_params, upd)
        state = state._replace(critic_params=critic_params, target_params=L.polyak(state.target_params, critic_params, hp.tau),
                               critic_opt=critic_opt, grad_steps=state.grad_steps + 1)  # fmt: skip
        if not policy:
            return state, c_info
        (_, (a_info, logp)), g = jax.value_and_grad(L.actor_loss, has_aux=True)(
            state.actor_params, critic_params, state.log_alpha, batch, k_a, actor, critic, action_mask
        )
        upd, actor_opt = o_a.update(data_parallel.mean(g, parallel), state.actor_opt, state.actor_params)
        actor_params = optax.apply_updates(state.actor_params, upd)
        target_entropy = -hp.target_entropy_scale * act_dims
        (_, al_info), g = jax.value_and_grad(L.alpha_loss, has_aux=True)(state.log_alpha, logp, target_entropy)
        upd, alpha_opt = o_al.update(data_parallel.mean(g, parallel), state.alpha_opt)
        # a fixed temperature (SACConfig.fixed_alpha) keeps log alpha at its initial value
        log_alpha = state.log_alpha if cfg.fixed_alpha else optax.apply_updates(state.log_alpha, upd)
        state = state._replace(actor_params=actor_params, log_alpha=log_alpha, actor_opt=actor_opt, alpha_opt=alpha_opt)
        return state, {**c_info, **a_info, **al_info}

    def normalize_batch(state: AgentState, batch: L.Transition) -> L.Transition:
        return batch._replace(obs=normalize(state, batch.obs), next_obs=normalize(state, batch.next_obs))

    def update(state: AgentState, batch: L.Transition, hp: SACHParams, key: jax.Array) -> tuple[AgentState, dict]:
        return step(state, normalize_batch(state, batch), hp, key)

    def update_many(state: AgentState, batches: L.Transition, hp: SACHParams, key: jax.Array, unroll: int = 1) -> tuple[AgentState, dict]:
        """One update per batch of ``batches`` (leaves ``(n, batch, ...)``) as a scan; the
        observations are normalised once, up front, since no update changes the statistics.
        With ``cfg.policy_delay = d > 1`` the actor and the temperature step on every ``d``-th
        batch only (the last of each run of ``d``; ``n`` is a multiple of ``d``), the critics
        on all (TD3's delayed policy update, Fujimoto et al. 2018).  The metrics are stacked
        per update (per run of ``d`` updates: the full update's)."""
        n = jax.tree_util.tree_leaves(batches)[0].shape[0]
        xs = (normalize_batch(state, batches), jax.random.split(key, n))
        d = cfg.policy_delay
        if d == 1:
            return jax.lax.scan(lambda st, x: step(st, x[0], hp, x[1]), state, xs, unroll=min(unroll, n))
        if n % d:
            raise ValueError(f"{n} updates are not a whole number of policy_delay={d} runs")

        def run(st, x):
            head, last = jax.tree_util.tree_map(lambda v: v[: d - 1], x), jax.tree_util.tree_map(lambda v: v[d - 1], x)
            st, _ = jax.lax.scan(lambda s, y: step(s, y[0], hp, y[1], policy=False), st, head)
            return step(st, last[0], hp, last[1])

        runs = jax.tree_util.tree_map(lambda v: v.reshape(n // d, d, *v.shape[1:]), xs)
        return jax.lax.scan(run, state, runs, unroll=min(unroll, n // d))

    def act(state: AgentState, obs: jax.Array, key: jax.Array) -> jax.Array:
        return sample_action(actor, state.actor_params, normalize(state, obs), key, action_mask)[0]

    def act_deterministic(state: AgentState, obs: jax.Array) -> jax.Array:
        return mean_action(actor, state.actor_params, normalize(state, obs), action_mask)

    def act_prefill(state: AgentState, obs: jax.Array, key: jax.Array) -> jax.Array:
        """An action of the replay prefill: uniform on ``[-1, 1]`` (masked dimensions 0) or, with
        ``prefill_policy="initial"``, a sample of the policy in ``state`` (brax's SAC fills its
        buffer with the untrained policy)."""
        if cfg.prefill_policy == "initial":
            return act(state, obs, key)
        a = jax.random.uniform(key, (*obs.shape[:-1], act_size), minval=-1.0, maxval=1.0)
        return a if action_mask is None else a * action_mask

    return Agent(init, update, update_many, observe, act, act_deterministic, act_prefill, normalize, actor, critic)
