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

from collections.abc import Callable, Sequence
from typing import NamedTuple

import envs._quiet  # noqa: F401  (before brax: its and mujoco.mjx's import-time noise)

# isort: split

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from brax.envs.base import Env, State

from envs import tasks as T
from envs.wrappers import select
from remap_jax.baselines.scoring import records_of, scored_step, scoring_stack
from remap_jax.config import RL2Config, validate
from remap_jax.sac.networks import MLP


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


class RL2Net(nn.Module):
    """The core and its heads: ``(h, StepInput) -> (h', (mean, log_std, value))``, a diagonal
    Gaussian policy (a learned state-independent log-std; actions clipped to [-1, 1] by the
    loop) and a value over the core's features."""

    hidden: int
    act_size: int
    head_hidden: Sequence[int] = (256,)

    @nn.compact
    def __call__(self, h: jax.Array, inp: StepInput) -> tuple[jax.Array, tuple[jax.Array, jax.Array, jax.Array]]:
        h, y = RecurrentCore(self.hidden)(h, inp)
        mean = MLP(tuple(self.head_hidden), self.act_size)(y)
        value = MLP(tuple(self.head_hidden), 1)(y)[..., 0]
        log_std = self.param("log_std", nn.initializers.zeros, (self.act_size,))
        return h, (mean, jnp.broadcast_to(log_std, mean.shape), value)


def gaussian_logp(a: jax.Array, mean: jax.Array, log_std: jax.Array) -> jax.Array:
    return jnp.sum(-0.5 * ((a - mean) / jnp.exp(log_std)) ** 2 - log_std - 0.5 * jnp.log(2.0 * jnp.pi), axis=-1)


def gaussian_entropy(log_std: jax.Array) -> jax.Array:
    return jnp.sum(log_std + 0.5 * jnp.log(2.0 * jnp.pi * jnp.e), axis=-1)


class RL2State(NamedTuple):
    params: dict
    opt: optax.OptState
    env_state: State
    h: jax.Array  # (E, hidden)
    prev_action: jax.Array  # (E, act)
    prev_reward: jax.Array  # (E,)
    prev_done: jax.Array  # (E,)
    trial_start: jax.Array  # (E,) bool: the next step starts a trial
    episode: jax.Array  # (E,) the episode of its trial the next step is in
    task: T.Task  # (E,) each env's trial's task
    key: jax.Array
    env_steps: jax.Array
    updates: jax.Array


class RL2Program(NamedTuple):
    init: Callable[[jax.Array], RL2State]
    rollout: Callable[[RL2State], tuple[RL2State, dict]]
    update: Callable[[RL2State], tuple[RL2State, dict]]
    net: RL2Net


def make_train(make_stack: Callable[[int], Env], cfg: RL2Config, step_metrics: Callable[[State], dict[str, jax.Array]]) -> RL2Program:
    """RL2 by recurrent PPO on the stack ``make_stack(num_envs)`` builds (a task env's batched
    stack without auto-reset: this loop resets, with the trial's task inside a trial and a new
    task at a trial's start).  ``update(state)``: a rollout of ``rollout_len`` steps per env, its
    trial-return advantages, then ``epochs`` x ``minibatches`` PPO steps, each minibatch a set of
    envs whose sequences are unrolled again from the rollout's first hidden state."""
    validate(cfg)
    stack = make_stack(cfg.num_envs)
    E, A = cfg.num_envs, stack.action_size
    net = RL2Net(cfg.hidden, A, cfg.head_hidden)
    tx = optax.chain(optax.clip_by_global_norm(cfg.max_grad_norm), optax.adam(cfg.lr))
    tasks_cfg = cfg.env.tasks

    def step_input(st: RL2State) -> StepInput:
        return StepInput(st.env_state.obs, st.prev_action, st.prev_reward, st.prev_done, st.trial_start)

    def init(key: jax.Array) -> RL2State:
        k_net, k_env, key = jax.random.split(key, 3)
        s = stack.reset(k_env)
        zf = jnp.zeros((E,))
        st = RL2State(None, None, s, initial_hidden((E,), cfg.hidden), jnp.zeros((E, A)), zf, zf, jnp.ones((E,), bool),
                      jnp.zeros((E,), jnp.int32), T.Task(s.info["task_id"], s.info["target"]), key, jnp.int32(0), jnp.int32(0))  # fmt: skip
        params = net.init(k_net, st.h, step_input(st))
        return st._replace(params=params, opt=tx.init(params))

    def rollout(st: RL2State) -> tuple[RL2State, dict]:
        def one(st, k):
            k_a, k_r, k_t = jax.random.split(k, 3)
            inp = step_input(st)
            h, (mean, log_std, value) = net.apply(st.params, st.h, inp)
            a = mean + jnp.exp(log_std) * jax.random.normal(k_a, mean.shape)
            ns = stack.step(st.env_state, jnp.clip(a, -1.0, 1.0))
            episode, new_trial = trial_clock(st.episode, ns.done, cfg.episodes_per_trial)
            fresh = jax.vmap(lambda k: T.sample_task(k, tasks_cfg))(jax.random.split(k_t, E))
            task = T.Task(jnp.where(new_trial, fresh.task_id, st.task.task_id), jnp.where(new_trial, fresh.target, st.task.target))
            ended = ns.done > 0
            s = select(ended, stack.reset_with_task(k_r, task), ns)
            out = {"inp": inp, "action": a, "logp": gaussian_logp(a, mean, log_std), "value": value, "reward": ns.reward,
                   "trial_end": new_trial, "task_id": st.task.task_id, "target": st.task.target,
                   **{f"m_{k}": v for k, v in step_metrics(ns).items()}}  # fmt: skip
            st = st._replace(env_state=s, h=h, prev_action=a, prev_reward=ns.reward, prev_done=ns.done, trial_start=new_trial,
                             episode=episode, task=task, env_steps=st.env_steps + E)  # fmt: skip
            return st, out

        k_roll, key = jax.random.split(st.key)
        st, traj = jax.lax.scan(one, st._replace(key=key), jax.random.split(k_roll, cfg.rollout_len))
        return st, traj

    def loss_fn(params, h0, traj, adv, ret):
        _, (mean, log_std, value) = jax.lax.scan(lambda h, inp: net.apply(params, h, inp), h0, traj["inp"])
        logp = gaussian_logp(traj["action"], mean, log_std)
        return ppo_loss(logp, traj["logp"], adv, value, ret, gaussian_entropy(log_std), cfg.clip, cfg.value_coef, cfg.entropy_coef)

    def update(st: RL2State) -> tuple[RL2State, dict]:
        h0 = st.h
        st, traj = rollout(st)
        last_value = net.apply(st.params, st.h, step_input(st))[1][2]
        adv, ret = trial_advantages(traj["reward"], traj["value"], last_value, traj["trial_end"], cfg.gamma, cfg.gae_lambda)
        adv = (adv - jnp.mean(adv)) / (jnp.std(adv) + 1e-8)
        per = E // cfg.minibatches
        learn = {k: traj[k] for k in ("inp", "action", "logp")}

        def epoch(carry, k):
            params, opt = carry
            order = jax.random.permutation(k, E).reshape(cfg.minibatches, per)

            def minibatch(carry, idx):
                params, opt = carry
                take = lambda x: jnp.take(x, idx, axis=1)  # noqa: E731  (envs are axis 1 of the time-major rollout)
                (_, info), g = jax.value_and_grad(loss_fn, has_aux=True)(
                    params, h0[idx], jax.tree_util.tree_map(take, learn), take(adv), take(ret)
                )
                upd, opt = tx.update(g, opt, params)
                return (optax.apply_updates(params, upd), opt), info

            return jax.lax.scan(minibatch, (params, opt), order)

        k_ep, key = jax.random.split(st.key)
        (params, opt), info = jax.lax.scan(epoch, (st.params, st.opt), jax.random.split(k_ep, cfg.epochs))
        metrics = {**jax.tree_util.tree_map(jnp.mean, info), "reward": jnp.mean(traj["reward"]),
                   **{k[2:]: jnp.mean(v) for k, v in traj.items() if k.startswith("m_")}}  # fmt: skip
        return st._replace(params=params, opt=opt, key=key, updates=st.updates + 1), metrics

    return RL2Program(init, rollout, update, net)


def make_eval(cfg: RL2Config, episodes: int, records: int, record_every: int) -> Callable[[dict, jax.Array, T.Task], dict]:
    """RL2 scored as the deployment protocol scores ReMAP: ``run(params, key, task)`` plays, per
    task of ``task`` (``episodes`` of them), one trial of ``episodes_per_trial`` episodes of
    ``records x record_every`` env steps with the mean action, the hidden state carried across
    them, and records the last episode's squared error ``(target - Phi_u(s))^2`` every
    ``record_every`` steps (the earlier episodes are the trial's adaptation, as ReMAP's
    adaptation episodes are its).  A body that falls stays where it fell.  Returns
    :func:`remap_jax.deploy.summarize`'s records."""
    validate(cfg)
    steps = records * record_every
    body, stack = scoring_stack(cfg.env, episodes, steps)
    net = RL2Net(cfg.hidden, body.action_size, cfg.head_hidden)

    def run(params: dict, key: jax.Array, task: T.Task) -> dict:
        def episode(carry, k):
            h, prev_a, prev_r, first = carry
            s0 = stack.reset_with_task(k, task)
            zf = jnp.zeros((episodes,))

            def one(c, t):
                s, h, pa, pr, pd, start, alive, fall = c
                h, (mean, _, _) = net.apply(params, h, StepInput(s.obs, pa, pr, pd, start))
                ns = stack.step(s, jnp.clip(mean, -1.0, 1.0))
                done = jnp.where(t == steps - 1, 1.0, ns.done * (alive > 0))  # the episode's end is a done for the next episode's input
                s, alive, fall, sq = scored_step(stack, task, s, ns, alive, fall, t)
                return (s, h, mean, ns.reward, done, jnp.zeros_like(start), alive, fall), sq

            c0 = (s0, h, prev_a, prev_r, jnp.where(first, 0.0, 1.0) * jnp.ones_like(zf), jnp.full((episodes,), first), jnp.ones_like(zf),
                  jnp.full((episodes,), -1, jnp.int32))  # fmt: skip
            (_, h, a, r, _, _, _, fall), sq = jax.lax.scan(one, c0, jnp.arange(steps))
            return (h, a, r, jnp.asarray(False)), (records_of(sq, record_every), fall)

        carry = (
            initial_hidden((episodes,), cfg.hidden),
            jnp.zeros((episodes, body.action_size)),
            jnp.zeros((episodes,)),
            jnp.asarray(True),
        )
        _, (sq, fall) = jax.lax.scan(episode, carry, jax.random.split(key, cfg.episodes_per_trial))
        return {"sq_error": sq[-1], "fall_step": fall[-1], "task_id": task.task_id, "target": task.target}

    return run
