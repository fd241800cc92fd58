"""The off-policy loop: ``make_train(make_stack, cfg, horizon, step_metrics) -> SACProgram(init,
run_chunk, train, evaluate)``, SAC on any batched brax-style stack, as brax's
``train(environment, ...)`` takes its env: this package imports no env code
(:func:`remap_jax.env_train.make_env_train` builds the stacks from an env config).

``make_stack(num_envs, training)`` returns the batched stack of ``num_envs`` envs: with
``training`` the auto-resetting training stack (its ``info["last_obs"]`` is the observation
before a reset), without it the evaluation stack (no auto-reset).  Both keep
``info["truncation"]``.  ``step_metrics(state)`` reads the per-env metrics the loop logs from
a stack's state (``{name: (num_envs,) array}``, e.g. the task envs' tracking error,
:func:`remap_jax.env_train.tracking_metrics`): their means per step in training, and per
evaluation step.

``init(key, hp) -> SACState`` builds the learner (:func:`remap_jax.sac.agent.make_agent`), the
vmapped envs and the replay buffer, and fills the buffer with ``prefill_steps`` steps per env
(uniform random actions or the initial policy's, ``cfg.prefill_policy``).
``run_chunk(state, hp, n) -> (state, metrics)`` runs ``n`` vectorized env steps, each followed
by ``grad_updates_per_step`` gradient updates, as one ``lax.scan``; the Python
driver calls it chunk by chunk to checkpoint and log; ``run_round`` is a chunk followed by an
evaluation.  ``train(key, hp, n_evals, eval_every)``
is the whole run in one pure function: ``n_evals`` rounds of ``eval_every`` steps, each ended
by a deterministic evaluation, so seeds and hyperparameter sweeps are ``jax.vmap(train)``.
``evaluate(state, key)`` rolls the deterministic policy for one episode per env.

With ``parallel.data_shards > 1`` (``make_train``'s argument ``parallel``, the stage's
:class:`~remap_jax.config.ParallelConfig`) the same functions run data-parallel
(:mod:`remap_jax.parallel`): envs, replay rows and batches split over a mesh axis, gradients
averaged; the state keeps the global layout (full env batch and buffer, one copy of the agent),
so drivers and checkpoints do not change.  The training stacks then hold one shard's envs
(``make_stack`` is called with the per-shard count).

The pieces, :func:`transition` (a replay row), :func:`update_scan` (a step's gradient
updates), :func:`prefill_scan` (the buffer's first steps) and :func:`chunk_scan` (env steps,
each followed by its updates), are also those of the body group
(:mod:`remap_jax.low_level_group`).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple, TypeVar

import jax
import jax.numpy as jnp
from brax.envs.base import Env, State

from remap_jax import parallel as data_parallel
from remap_jax import replay
from remap_jax.config import UNSHARDED, ParallelConfig, SACConfig, validate, validate_sac_split
from remap_jax.hparams import SACHParams
from remap_jax.sac import losses as L
from remap_jax.sac.agent import Agent, AgentState, make_agent


class SACState(NamedTuple):
    agent: AgentState
    env_state: State
    buffer: replay.ReplayState
    key: jax.Array
    env_steps: jax.Array  # int32, transitions simulated (prefill included)
    episodes: jax.Array  # int32, episodes finished (prefill included)


class SACProgram(NamedTuple):
    init: Callable[[jax.Array, SACHParams], SACState]
    run_chunk: Callable[[SACState, SACHParams, int], tuple[SACState, dict]]
    run_round: Callable[[SACState, SACHParams, jax.Array, int], tuple[SACState, dict]]
    train: Callable[[jax.Array, SACHParams, int, int], tuple[SACState, dict]]
    evaluate: Callable[[SACState, jax.Array], dict]
    agent: Agent
    stack: Env  # the batched training stack (envs.wrap)
    eval_stack: Env


def transition(s, a, ns) -> L.Transition:
    """The replay row of one step: the next observation is the one *before* any auto-reset."""
    return L.Transition(s.obs, a, ns.reward, ns.info["last_obs"], ns.done, ns.info["truncation"])


def update_scan(
    agent: Agent,
    cfg: SACConfig,
    agent_state: AgentState,
    buffer: replay.ReplayState,
    hp: SACHParams,
    key: jax.Array,
    prepare: Callable[[Any], L.Transition] | None = None,
) -> tuple[AgentState, dict]:
    """``cfg.grad_updates_per_step`` updates on fresh uniform batches of ``buffer`` (one scan,
    unrolled ``cfg.update_unroll`` times); the metrics are their means.  All the batches are
    drawn in one sample, before the scan: one gather per replay field per env step instead of
    one per update.  ``prepare`` turns the sampled rows into transitions (e.g. the high-level
    policy's observations with latents from the encoder, :mod:`remap_jax.meta`), once for all
    the batches; the rows must be transitions already without it."""
    n, b = cfg.grad_updates_per_step, cfg.batch_size
    k_s, k_up = jax.random.split(key)
    rows = replay.sample(buffer, k_s, n * b)
    rows = prepare(rows) if prepare is not None else rows
    batches = jax.tree_util.tree_map(lambda x: x.reshape(n, b, *x.shape[1:]), rows)
    agent_state, m = agent.update_many(agent_state, batches, hp, k_up, cfg.update_unroll)
    return agent_state, jax.tree_util.tree_map(jnp.mean, m)


S = TypeVar("S")  # a loop's state: a NamedTuple with ``agent`` and ``key`` (SACState, GroupState)
EnvStep = Callable[[S, jax.Array, bool], tuple[S, dict]]  # (state, key, prefill) -> (state, metrics)


def prefill_scan(env_step: EnvStep, state: S, key: jax.Array, steps: int) -> S:
    """``state`` after ``steps`` (at least one) prefill env steps: the replay's first rows,
    acted by ``env_step``'s prefill actions (``cfg.prefill_policy``)."""
    return jax.lax.scan(lambda st, k: env_step(st, k, True), state, jax.random.split(key, max(steps, 1)))[0]


def chunk_scan(env_step: EnvStep, update: Callable[[S, jax.Array], tuple[AgentState, dict]], state: S, n_steps: int) -> tuple[S, dict]:
    """``n_steps`` env steps, each followed by ``update(state, key)`` (the step's gradient
    updates, e.g. :func:`update_scan`), as one ``lax.scan``; each step draws its keys from
    ``state.key``.  The metrics are stacked per step (the env step's and the update's)."""

    def one(state, _):
        key, k_env, k_up = jax.random.split(state.key, 3)
        state, m_env = env_step(state._replace(key=key), k_env, False)
        agent, m_up = update(state, k_up)
        return state._replace(agent=agent), {**m_env, **m_up}

    return jax.lax.scan(one, state, None, length=n_steps)


def make_train(
    make_stack: Callable[[int, bool], Env],
    cfg: SACConfig,
    horizon: int,
    step_metrics: Callable[[State], dict[str, jax.Array]],
    parallel: ParallelConfig = UNSHARDED,
) -> SACProgram:
    """SAC on the stacks ``make_stack`` builds (see the module docstring); ``horizon``: the
    evaluation episode's steps; ``step_metrics``: the per-env metrics of a stack's state that
    the loop logs; ``parallel``: the data shards it runs in (the default: unsharded)."""
    validate(cfg)
    validate(parallel)
    validate_sac_split(cfg, parallel)
    # with data shards (remap_jax.parallel) the stacks below hold one shard's envs; the state
    # keeps the global layout and `map_shards` splits it
    local = data_parallel.per_shard(cfg, parallel) if data_parallel.sharded(parallel) else cfg
    stack = make_stack(local.num_envs, True)
    shard_eval_stack = make_stack(local.num_envs, False)
    eval_stack = make_stack(cfg.num_envs, False) if local is not cfg else shard_eval_stack
    obs_size, act_size = stack.observation_size, stack.action_size
    agent = make_agent(obs_size, act_size, cfg, parallel=parallel)
    layout = SACState(agent=False, env_state=True, buffer=replay.ReplayState(True, False, False), key=False, env_steps=False,
                      episodes=False)  # fmt: skip

    def env_step(state: SACState, key: jax.Array, prefill: bool) -> tuple[SACState, dict]:
        s = state.env_state
        a = (agent.act_prefill if prefill else agent.act)(state.agent, s.obs, key)
        ns = stack.step(s, a)
        buf = replay.add(state.buffer, transition(s, a, ns))
        n_done = data_parallel.total(jnp.sum(ns.done).astype(jnp.int32), parallel)
        metrics = {"reward": jnp.mean(ns.reward), "episodes_done": n_done, **jax.tree_util.tree_map(jnp.mean, step_metrics(ns))}
        state = state._replace(
            agent=agent.observe(state.agent, s.obs), env_state=ns, buffer=buf,
            env_steps=state.env_steps + cfg.num_envs, episodes=state.episodes + n_done,
        )  # fmt: skip
        return state, metrics

    def init_shard(key: jax.Array, hp: SACHParams) -> SACState:
        k_agent, k_env, k_pre, key = jax.random.split(key, 4)
        k_env, k_pre = data_parallel.shard_key(k_env, parallel), data_parallel.shard_key(k_pre, parallel)
        env_state = stack.reset(k_env)
        example = jax.tree_util.tree_map(lambda x: x[0], transition(env_state, jnp.zeros((local.num_envs, act_size)), env_state))
        state = SACState(agent.init(k_agent, hp), env_state, replay.init(example, local.replay_size), key, jnp.int32(0), jnp.int32(0))
        return prefill_scan(env_step, state, k_pre, cfg.prefill_steps)

    def run_chunk_shard(state: SACState, hp: SACHParams, n_steps: int) -> tuple[SACState, dict]:
        def shard_step(state, key, prefill):
            return env_step(state, data_parallel.shard_key(key, parallel), prefill)

        def update(state, key):
            return update_scan(agent, local, state.agent, state.buffer, hp, data_parallel.shard_key(key, parallel))

        state, metrics = chunk_scan(shard_step, update, state, n_steps)
        return state, data_parallel.mean(jax.tree_util.tree_map(jnp.mean, metrics), parallel)

    init = data_parallel.map_shards(init_shard, parallel, (False, False), layout)

    def run_chunk(state: SACState, hp: SACHParams, n_steps: int) -> tuple[SACState, dict]:
        fn = data_parallel.map_shards(lambda st, h: run_chunk_shard(st, h, n_steps), parallel, (layout, False), (layout, False))
        return fn(state, hp)

    def evaluate_shard(state: SACState, key: jax.Array) -> dict:
        def one(s, _):
            ns = shard_eval_stack.step(s, agent.act_deterministic(state.agent, s.obs))
            alive = 1.0 - s.done
            kept = jax.tree_util.tree_map(lambda new, old: jnp.where(alive > 0, new, old), step_metrics(ns), step_metrics(s))
            return ns, (ns.reward * alive, kept)

        _, (rew, per_step) = jax.lax.scan(one, shard_eval_stack.reset(data_parallel.shard_key(key, parallel)), None, length=horizon)
        per_step = {f"{k}_per_step": jnp.mean(v, axis=1) for k, v in per_step.items()}
        return data_parallel.mean({"return": jnp.mean(jnp.sum(rew, axis=0)), **per_step}, parallel)

    def evaluate(state: SACState, key: jax.Array) -> dict:
        """One deterministic episode per env (mean action) on fresh tasks: the return and each
        of ``step_metrics`` per step (``<name>_per_step``, e.g. the tracking error ``|target -
        Phi_u(s)|``), averaged over envs (shape (horizon,)).  A body that falls keeps its last
        value and collects no more reward."""
        return data_parallel.map_shards(evaluate_shard, parallel, (layout, False), False)(state, key)

    def train(key: jax.Array, hp: SACHParams, n_evals: int, eval_every: int) -> tuple[SACState, dict]:
        """``n_evals`` rounds of ``eval_every`` env steps, each followed by an evaluation; the
        metrics are stacked per round (``eval_return``, ``eval_<name>`` of each of
        ``step_metrics`` and the means of the training metrics)."""
        k_init, k_eval = jax.random.split(key)
        return jax.lax.scan(lambda st, k: run_round(st, hp, k, eval_every), init(k_init, hp), jax.random.split(k_eval, n_evals))

    def run_round(state: SACState, hp: SACHParams, key: jax.Array, n_steps: int) -> tuple[SACState, dict]:
        """``run_chunk`` then ``evaluate``: the training metrics' means plus ``eval_return``,
        ``eval_<name>`` of each of ``step_metrics`` (last step of the episode) and ``env_steps``."""
        state, m = run_chunk(state, hp, n_steps)
        ev = evaluate(state, key)
        last = {f"eval_{k[: -len('_per_step')]}": v[-1] for k, v in ev.items() if k.endswith("_per_step")}
        return state, {**m, "eval_return": ev["return"], **last, "env_steps": state.env_steps}

    return SACProgram(init, run_chunk, run_round, train, evaluate, agent, stack, eval_stack)
