"""The loop the context-based baselines share (PEARL, CEMRL, MELTS): SAC on ``(s, z)`` with ``z``
from the posterior of each env's window of its current episode, and the protocol scorer that
plays them.

A method brings two things:

- its :class:`ContextRows`, what a context entry is: PEARL's ``(s, a, r, s')`` of the body's
  observation (:func:`remap_jax.baselines.pearl.transition_rows`), or the meta stage's
  ``(x, v, r, x', v')`` of the body's abstract state (:func:`remap_jax.vae.context_row`,
  CEMRL and MELTS);
- its learner (:class:`ContextLearner`): how the posterior is formed from a window and how one
  update on a :class:`ContextBatch` moves the encoder and SAC; and, for a learned prior, a
  ``refit`` every ``refit_every`` env steps on contexts drawn from the replay.

The replay keeps each transition once, with its episode's uid (and the fields the rows
need); a sampled row's context is read back from the rows of the same env before it
(``num_envs`` rows apart in the ring) that belong to the same episode: the window the env
acted on (:func:`make_train`'s ``context_of``).  Every task env samples a new task at each
reset, so an episode is a task.
"""

from __future__ import annotations

import envs._quiet  # noqa: F401  (before brax: its and mujoco.mjx's import-time noise)

# isort: split

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from brax.envs.base import Env, State

from envs import tasks as T
from envs.config import EnvConfig
from remap_jax import replay
from remap_jax import vae as V
from remap_jax.baselines.scoring import records_of, scored_step, scoring_stack
from remap_jax.config import SACConfig
from remap_jax.sac.agent import Agent
from remap_jax.sac.train import chunk_scan, prefill_scan
from remap_jax.sac.train import transition as sac_transition


class ContextRows(NamedTuple):
    """What a method's context entry is: its ``width``; ``stored(stack, s, a, ns)``, the replay
    fields a step adds beside the transition (``{}`` when the transition is enough); and
    ``row(fields)``, the entry of a step from those fields and the transition's (``obs, action,
    reward, next_obs``), for a live step and a replay row alike."""

    width: int
    stored: Callable[[Env, State, jax.Array, State], dict]
    row: Callable[[dict], jax.Array]


class ContextBatch(NamedTuple):
    """Replay rows with a context of their task: ``ctx (B, N, width)`` and its ``mask (B, N)``,
    the transition to learn from, its own context entry ``row (B, width)`` (the newest of the
    next step's window) and the episode's ``task_id (B,)``."""

    ctx: jax.Array
    mask: jax.Array
    obs: jax.Array
    action: jax.Array
    reward: jax.Array
    next_obs: jax.Array
    done: jax.Array
    truncation: jax.Array
    row: jax.Array | None = None
    task_id: jax.Array | None = None


class ContextLearner(NamedTuple):
    """A method's learner: ``init(key, hp)`` and ``update(state, batch, hp, key)`` on its state
    (a NamedTuple whose ``agent`` field is the SAC state over ``(s, z)``),
    ``posterior(state, ctx, mask) -> (mean, var)`` of ``q(z | c)``,
    ``act_deterministic(state, obs, z)``, the SAC :class:`Agent`, and ``refit(state, contexts,
    mask, hp, key) -> (state, info)`` for a learned prior (None: none)."""

    init: Callable[[jax.Array, Any], Any]
    update: Callable[[Any, ContextBatch, Any, jax.Array], tuple[Any, dict]]
    posterior: Callable[[Any, jax.Array, jax.Array], tuple[jax.Array, jax.Array]]
    act_deterministic: Callable[[Any, jax.Array, jax.Array], jax.Array]
    agent: Agent
    refit: Callable[[Any, jax.Array, jax.Array, Any, jax.Array], tuple[Any, dict]] | None = None


def policy_obs(obs: jax.Array, z: jax.Array) -> jax.Array:
    """What a context method's actor and critics see: ``(s, z)``."""
    return jnp.concatenate([obs, z], axis=-1)


class ContextTrainState(NamedTuple):
    agent: Any  # the learner's state
    env_state: State
    buffer: replay.ReplayState  # rows: a transition, its stored fields, its episode's uid and task
    ctx: jax.Array  # (num_envs, context_len, width): each env's window of its episode, oldest first
    mask: jax.Array  # (num_envs, context_len)
    episode: jax.Array  # (num_envs,) int32: the uid of each env's current episode (> 0, unique)
    key: jax.Array
    env_steps: jax.Array
    episodes: jax.Array


class ContextProgram(NamedTuple):
    """A context method's loop: ``init``, ``run_chunk`` (what training runs) and ``evaluate``,
    and the parts ``run_chunk`` is made of, for benchmarks and tests: ``env_step(state, key,
    prefill)`` (one vectorized step with ``z`` from each env's window), ``steps(state, hp, n)``
    (``n`` env steps, each followed by the updates), ``refit(state, hp)`` (the prior's, None
    without one), ``sample_batch(buffer, key, size)`` and ``context_of(buffer, idx)``."""

    init: Callable[[jax.Array, Any], ContextTrainState]
    run_chunk: Callable[[ContextTrainState, Any, int], tuple[ContextTrainState, dict]]
    evaluate: Callable[[ContextTrainState, jax.Array], dict]
    context_of: Callable[[replay.ReplayState, jax.Array], tuple[jax.Array, jax.Array]]
    learner: ContextLearner
    stack: Env
    env_step: Callable[[ContextTrainState, jax.Array, bool], tuple[ContextTrainState, dict]]
    steps: Callable[[ContextTrainState, Any, int], tuple[ContextTrainState, dict]]
    refit: Callable[[ContextTrainState, Any], tuple[ContextTrainState, dict]] | None
    sample_batch: Callable[[replay.ReplayState, jax.Array, int], ContextBatch]


def _step_fields(rows: ContextRows, stack: Env, s: State, a: jax.Array, ns: State, next_obs: jax.Array) -> dict:
    return {"obs": s.obs, "action": a, "reward": ns.reward, "next_obs": next_obs, **rows.stored(stack, s, a, ns)}


def make_train(
    make_stack: Callable[[int, bool], Env],
    sac: SACConfig,
    context_len: int,
    learner_of: Callable[[int, int], ContextLearner],
    rows_of: Callable[[int, int], ContextRows],
    step_metrics: Callable[[State], dict[str, jax.Array]],
    refit_every: int = 0,
    latent_buffer_size: int = 0,
) -> ContextProgram:
    """A context method on the stacks ``make_stack(num_envs, training)`` builds (as
    :func:`remap_jax.sac.train.make_train` takes them); ``learner_of(obs_size, act_size)`` and
    ``rows_of(obs_size, act_size)`` give its learner and its context entries for the body.

    Each env acts with ``z`` sampled from the posterior of its episode's last ``context_len``
    transitions (none at the episode's start: the posterior of an empty window).  After
    ``sac.prefill_steps`` steps of uniform actions, each env step is followed by
    ``sac.grad_updates_per_step`` updates on batches of ``sac.batch_size`` rows.  With a
    ``refit``, the learner's prior is refitted every ``refit_every`` env steps (``run_chunk``'s
    steps must be a multiple of it) on the contexts of ``latent_buffer_size`` replay rows."""
    n_ctx, num_envs = context_len, sac.num_envs
    stack, eval_stack = make_stack(num_envs, True), make_stack(num_envs, False)
    obs_size, act_size = stack.observation_size, stack.action_size
    learner, rows = learner_of(obs_size, act_size), rows_of(obs_size, act_size)
    width = rows.width

    def context_of(buf: replay.ReplayState, idx: jax.Array) -> tuple[jax.Array, jax.Array]:
        """The contexts of replay rows ``idx`` (B,): ``(B, context_len, width)`` oldest first, and
        their masks (1 where the row ``k`` steps back is filled and of the same episode)."""
        back = jnp.arange(n_ctx, 0, -1)  # context_len .. 1 steps back: oldest first
        prev = (idx[:, None] - num_envs * back[None, :]) % replay.capacity(buf)
        past = replay.gather(buf, prev)
        filled = replay.age(buf, idx)[:, None] + num_envs * back[None, :] < buf.size
        mask = (filled & (past["episode"] == buf.data["episode"][idx][:, None])).astype(jnp.float32)
        return rows.row(past) * mask[..., None], mask

    def sample_batch(buf: replay.ReplayState, key: jax.Array, size: int) -> ContextBatch:
        idx = replay.sample_index(buf, key, size)
        r = replay.gather(buf, idx)
        ctx, mask = context_of(buf, idx)
        return ContextBatch(
            ctx, mask, r["obs"], r["action"], r["reward"], r["next_obs"], r["done"], r["truncation"], rows.row(r), r["task_id"]
        )

    def env_step(state: ContextTrainState, key: jax.Array, prefill: bool) -> tuple[ContextTrainState, dict]:
        k_z, k_a = jax.random.split(key)
        s = state.env_state
        mean, var = learner.posterior(state.agent, state.ctx, state.mask)
        z = mean + jnp.sqrt(var) * jax.random.normal(k_z, mean.shape)
        obs_z = policy_obs(s.obs, z)
        a = (learner.agent.act_prefill if prefill else learner.agent.act)(state.agent.agent, obs_z, k_a)
        ns = stack.step(s, a)
        t = sac_transition(s, a, ns)
        fields = {**t._asdict(), **rows.stored(stack, s, a, ns)}
        buf = replay.add(state.buffer, {**fields, "episode": state.episode, "task_id": s.info["task_id"]})
        ctx, mask = V.push(state.ctx, state.mask, rows.row(fields))
        ended = ns.done > 0
        ctx, mask = jnp.where(ended[:, None, None], 0.0, ctx), jnp.where(ended[:, None], 0.0, mask)
        n_done = jnp.sum(ended).astype(jnp.int32)
        agent = state.agent._replace(agent=learner.agent.observe(state.agent.agent, obs_z))
        metrics = {"reward": jnp.mean(ns.reward), "episodes_done": n_done, **jax.tree_util.tree_map(jnp.mean, step_metrics(ns))}
        return state._replace(agent=agent, env_state=ns, buffer=buf, ctx=ctx, mask=mask, episode=jnp.where(ended, state.episode + num_envs, state.episode),
                              env_steps=state.env_steps + num_envs, episodes=state.episodes + n_done), metrics  # fmt: skip

    def init(key: jax.Array, hp: Any) -> ContextTrainState:
        k_agent, k_env, k_pre, key = jax.random.split(key, 4)
        env_state = stack.reset(k_env)
        a0 = jnp.zeros((num_envs, act_size))
        fields = {**sac_transition(env_state, a0, env_state)._asdict(), **rows.stored(stack, env_state, a0, env_state)}
        example = jax.tree_util.tree_map(
            lambda x: x[0], {**fields, "episode": jnp.zeros(num_envs, jnp.int32), "task_id": env_state.info["task_id"]}
        )
        state = ContextTrainState(learner.init(k_agent, hp), env_state, replay.init(example, sac.replay_size),
                                  jnp.zeros((num_envs, n_ctx, width)), jnp.zeros((num_envs, n_ctx)), jnp.arange(1, num_envs + 1, dtype=jnp.int32),
                                  key, jnp.int32(0), jnp.int32(0))  # fmt: skip
        return prefill_scan(env_step, state, k_pre, sac.prefill_steps)

    def steps(state: ContextTrainState, hp: Any, n_steps: int) -> tuple[ContextTrainState, dict]:
        def update(state, key):
            def one(agent, k):
                k_b, k_u = jax.random.split(k)
                return learner.update(agent, sample_batch(state.buffer, k_b, sac.batch_size), hp, k_u)

            agent, m = jax.lax.scan(one, state.agent, jax.random.split(key, sac.grad_updates_per_step))
            return agent, jax.tree_util.tree_map(jnp.mean, m)

        state, metrics = chunk_scan(env_step, update, state, n_steps)
        return state, jax.tree_util.tree_map(jnp.mean, metrics)

    def refit(state: ContextTrainState, hp: Any) -> tuple[ContextTrainState, dict]:
        key, k_b, k_r = jax.random.split(state.key, 3)
        b = sample_batch(state.buffer, k_b, latent_buffer_size)
        agent, info = learner.refit(state.agent, b.ctx, b.mask, hp, k_r)
        return state._replace(agent=agent, key=key), info

    def run_chunk(state: ContextTrainState, hp: Any, n_steps: int) -> tuple[ContextTrainState, dict]:
        if learner.refit is None:
            return steps(state, hp, n_steps)
        if n_steps % refit_every:
            raise ValueError(f"a chunk of {n_steps} env steps is not a multiple of refit_every={refit_every}")

        def block(state, _):
            state, m = steps(state, hp, refit_every)
            state, info = refit(state, hp)
            return state, {**m, **info}

        state, m = jax.lax.scan(block, state, None, length=n_steps // refit_every)
        return state, jax.tree_util.tree_map(lambda v: jnp.mean(v.astype(jnp.float32)), m)

    def evaluate(state: ContextTrainState, key: jax.Array) -> dict:
        """One episode per env on fresh tasks, the deterministic action on the posterior mean of
        the episode's window: the return and each of ``step_metrics`` per step."""

        def one(carry, _):
            s, ctx, mask = carry
            z, _ = learner.posterior(state.agent, ctx, mask)
            a = learner.act_deterministic(state.agent, s.obs, z)
            ns = eval_stack.step(s, a)
            ctx, mask = V.push(ctx, mask, rows.row(_step_fields(rows, eval_stack, s, a, ns, ns.obs)))
            alive = 1.0 - s.done
            kept = jax.tree_util.tree_map(lambda new, old: jnp.where(alive > 0, new, old), step_metrics(ns), step_metrics(s))
            return (ns, ctx, mask), (ns.reward * alive, kept)

        s0 = eval_stack.reset(key)
        carry = (s0, jnp.zeros((num_envs, n_ctx, width)), jnp.zeros((num_envs, n_ctx)))
        _, (rew, per_step) = jax.lax.scan(one, carry, None, length=eval_stack.unwrapped.cfg.horizon)
        return {"return": jnp.mean(jnp.sum(rew, axis=0)), **{f"{k}_per_step": jnp.mean(v, axis=1) for k, v in per_step.items()}}

    return ContextProgram(init, run_chunk, evaluate, context_of, learner, stack, env_step, steps,
                          None if learner.refit is None else refit, sample_batch)  # fmt: skip


def make_eval(
    env_cfg: EnvConfig,
    context_len: int,
    learner_of: Callable[[int, int], ContextLearner],
    rows_of: Callable[[int, int], ContextRows],
    episodes: int,
    records: int,
    record_every: int,
) -> Callable[[Any, jax.Array, T.Task], dict]:
    """A context method scored as the deployment protocol scores ReMAP: ``run(state, key, task)``
    plays one episode per task of ``task`` (``episodes`` of them,
    :func:`remap_jax.deploy.episode_tasks`) with the deterministic action on the posterior
    mean of the episode's window, and records the squared error ``(target - Phi_u(s))^2``
    every ``record_every`` env steps, ``records`` times (the shared time axis: ``record_every``
    env steps of simulated time a record, where a ReMAP record is one stride).  An episode that
    falls stays where it fell (its error is held) and its low-level step is recorded.  Returns
    :func:`remap_jax.deploy.summarize`'s records: ``sq_error (E, records)``, ``fall_step (E,)``
    (-1: it did not fall), ``task_id``, ``target``."""
    n_steps = records * record_every
    body, stack = scoring_stack(env_cfg, episodes, n_steps)
    learner, rows = learner_of(body.observation_size, body.action_size), rows_of(body.observation_size, body.action_size)

    def run(state: Any, key: jax.Array, task: T.Task) -> dict:
        def one(carry, t):
            s, ctx, mask, alive, fall_step = carry
            z, _ = learner.posterior(state, ctx, mask)
            a = learner.act_deterministic(state, s.obs, z)
            ns = stack.step(s, a)
            ctx, mask = V.push(ctx, mask, rows.row(_step_fields(rows, stack, s, a, ns, ns.obs)))
            s, alive, fall_step, sq = scored_step(stack, task, s, ns, alive, fall_step, t)
            return (s, ctx, mask, alive, fall_step), sq

        carry = (stack.reset_with_task(key, task), jnp.zeros((episodes, context_len, rows.width)), jnp.zeros((episodes, context_len)),
                 jnp.ones(episodes), jnp.full((episodes,), -1, jnp.int32))  # fmt: skip
        (_, _, _, _, fall_step), sq = jax.lax.scan(one, carry, jnp.arange(n_steps))
        return {"sq_error": records_of(sq, record_every), "fall_step": fall_step, "task_id": task.task_id, "target": task.target}

    return run
