"""Deployment / meta-knowledge reutilization on a body (paper section `metareuse`, SPEC section 4).

The closed loop of one episode, vectorized over episodes (and over seeds by ``jax.vmap``) as
one ``lax.while_loop`` over *low-level* steps with a hold counter:

* at a high-level decision: ``s_bar = R(s)``; the frozen encoder maps the context of
  ``(s_bar, r, s_bar')`` tuples (one per high-level step) to ``z``; the frozen high-level policy
  gives ``a_high``, ``alpha = (a_high + 1)/2``; the frozen decoder's task logits at
  ``(z, a_high, s_bar)`` give the channel ``u`` (argmax; never the true label);
  :func:`residual_magnitude` gives ``m_t``; the SMAI command ``g = m_t e(u)`` is held for
  ``k_t`` low-level steps chosen by the stride predictor;
* every low-level step: the frozen controller acts on ``(s, g)``;
* at the end of a stride: the context gets ``(s_bar, r, s_bar')`` with ``r = -|target - Phi(s)|``
  (the task reward in the form the meta module trained on: over ``|target|`` where its
  ``env.reward`` is ``"relative"``, on velocity tasks where it is ``"relative_velocity"``,
  :func:`envs.tasks.reward_floor`), the step's squared error is recorded, and (during adaptation) the
  stride predictor gets the transition ``(obs, k, -|m_t - Phi_u(s)| - stride_cost k)``.

The stride predictor is the only learner (a small SAC agent; each stride is a one-step episode,
a contextual bandit); everything else is an argument of the jitted program and cannot change.
``target_source``: ``task`` feeds the episode's true target as ``m*``; ``inferred`` estimates
it from the context (:func:`infer_target`).  Falls freeze the body at its last state.
``channel_source = "oracle"`` (a diagnostic only) takes the true task as the channel, so that
tracking errors of the controller can be told from task-inference errors; the decoder's
argmax is still computed and scored (``decoded``, ``task_accuracy``), so the same run says how
well the decoder reads contexts of a body that tracks its commands.

Deployment protocols (``DeployConfig.protocol``, docs/choices.md "Deployment protocols"):
``paper_text`` is the above; ``strict`` the same with the inferred target (no true task
anywhere); ``authors`` switches on ``DeployConfig.leaks``, the departures of the authors'
deployment script (``evaluation/multi_task_inference_high_level_cross_agent_deployment.py``):

* ``finetune_decoder``: during adaptation the decoder's task head (all but its first layer,
  :data:`FINETUNED_LAYERS`) takes one Adam step per decision round on the cross-entropy of its
  logits against the *true* task (the episodes deciding in that round are the batch); the
  evaluation episodes run with that decoder (:attr:`RunResult.vae_params`).  The frozen module
  is never changed (it is an argument);
* ``hysteresis``: the executed task moves to a newly decoded one only after
  ``task_switch_threshold`` decisions in a row decoded it (:func:`hysteresis_step`);
* ``goal_lock``: from high-level step ``lock_start_step`` on, once the most executed task so far
  is a goal task with a share >= ``lock_ratio``, it is executed to the episode's end
  (:func:`goal_lock_step`);
* ``route_goal``: an executed goal task puts its command into the *true* task's channel
  (even when that is a velocity task, as the authors' script does);
* ``stochastic_controller``: the controller samples its action instead of taking the mean.

The leaks are data, not program: ``run``'s ``switches`` (:func:`leak_switches`, one traced bool
per :data:`remap_jax.config.LEAKS`; default ``cfg.leaks``), so one compiled program serves
every protocol (``experiments/deploy_protocols.py`` compiles once per target kind).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from brax.envs.base import State

import envs
from envs import tasks as T
from envs.wrappers import select, step_or_hold
from remap_jax import replay
from remap_jax import vae as V
from remap_jax.config import (
    LEAKS,
    TASK_NAMES,
    ConfigError,
    DeployConfig,
    LowLevelConfig,
    MetaConfig,
    SACConfig,
    TaskConfig,
    validate,
    validate_deployable_meta,
)
from remap_jax.hparams import SACHParams
from remap_jax.low_level import controller_obs, smai
from remap_jax.meta import MetaModule, policy_latent, policy_latent_size, policy_state, posterior_z
from remap_jax.sac import losses as L
from remap_jax.sac.agent import AgentState, make_agent

STRIDE_OBS = 6  # g (4), Phi_u(s), m_t - Phi_u(s)
# the decoder's task-head layers that "finetune_decoder" trains (the authors unfreeze all but
# the first layer of theirs: fc1, fc2, last_fc)
FINETUNED_LAYERS = ("task_1", "task_out")


def hysteresis_step(pred, executed, candidate, count, threshold: int, first):
    """The authors' task hysteresis (``TASK_SWITCH_THRESHOLD``), one decision: at the first
    decision the prediction is executed; a prediction equal to the executed task clears the
    candidate; another counts up if it repeats the candidate (else becomes the candidate with
    count 1) and is executed once its count reaches ``threshold``.  Returns ``(executed,
    candidate, count)``; ``candidate = -1`` is none."""
    same = pred == executed
    count = jnp.where(same, 0, jnp.where(pred == candidate, count + 1, 1))
    candidate = jnp.where(same, -1, pred)
    switch = ~same & (count >= threshold)
    executed = jnp.where(first, pred, jnp.where(switch, pred, executed))
    clear = first | switch
    return executed, jnp.where(clear, -1, candidate), jnp.where(clear, 0, count)


def goal_lock_step(executed, counts, locked, hl, start: int, ratio: float):
    """The authors' goal lock (``LOCK_START_STEP``, ``LOCK_RATIO``), one decision: ``counts``
    (``(n, 4)``, the executed tasks so far) gets ``executed``; from high-level step ``start`` on
    an unlocked episode whose most executed task is a goal task with share >= ``ratio`` locks
    onto it; a locked episode executes its lock.  Returns ``(executed, counts, locked)``;
    ``locked = -1`` is none."""
    counts = counts + jax.nn.one_hot(executed, 4, dtype=counts.dtype)
    dominant = jnp.argmax(counts, -1).astype(jnp.int32)
    share = jnp.max(counts, -1) / jnp.maximum(jnp.sum(counts, -1), 1.0)
    lock_now = (locked < 0) & (hl >= start) & ~T.IS_VELOCITY[dominant] & (share >= ratio)
    locked = jnp.where(lock_now, dominant, locked)
    return jnp.where(locked >= 0, locked, executed), counts, locked


def leak_switches(leaks) -> jax.Array:
    """The traced switches of ``leaks`` (names of :data:`remap_jax.config.LEAKS`): one bool each,
    in that order."""
    return jnp.asarray([name in leaks for name in LEAKS])


def program_config(cfg: DeployConfig) -> DeployConfig:
    """What of a deploy config the compiled program depends on: the protocol's fields that are
    data (``protocol``, ``leaks``; ``target_source`` is a traced flag too) set to the defaults,
    so that configs differing only there share one program."""
    return dataclasses.replace(cfg, protocol="paper_text", leaks=(), target_source="task")


def finetune_labels(vae_params) -> dict:
    """``optax.multi_transform`` labels: ``train`` for :data:`FINETUNED_LAYERS` of the decoder's
    task head, ``freeze`` for every other leaf."""
    flat = jax.tree_util.tree_flatten_with_path(vae_params)[0]
    train = {path for path, _ in flat if any(getattr(k, "key", None) in FINETUNED_LAYERS for k in path)}
    labels = [("train" if path in train else "freeze") for path, _ in flat]
    return jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(vae_params), labels)


def residual_magnitude(m_prev: jax.Array, m_star: jax.Array, a_high: jax.Array, is_velocity: jax.Array, v_lim: float) -> jax.Array:
    """``m_t = m_{t-1} + alpha (m*_t - m_{t-1})``, ``alpha = (a_high + 1)/2``; velocity commands
    clipped to ``[-v_lim, v_lim]``."""
    alpha = (jnp.clip(a_high, -1.0, 1.0) + 1.0) / 2.0
    m = m_prev + alpha * (m_star - m_prev)
    return jnp.where(is_velocity, jnp.clip(m, -v_lim, v_lim), m)


def stride_of(action: jax.Array, max_stride: int) -> jax.Array:
    """tanh output in ``[-1, 1]`` -> integer stride in ``1..max_stride``."""
    return (1 + jnp.round((jnp.clip(action[..., 0], -1, 1) + 1) / 2 * (max_stride - 1))).astype(jnp.int32)


def infer_target(
    ctx: jax.Array, mask: jax.Array, channel: jax.Array, quantity: jax.Array, relative_floor: jax.Array | float = 0.0
) -> jax.Array:
    """``target_source = "inferred"``: the target magnitude from the context alone.  The reward
    at the newest entry, ``r = -|m* - Phi'| / s(m*)`` (``s = 1``, or ``max(|m*|, relative_floor)``
    under the relative reward, :func:`envs.tasks.task_reward`; the floor a number or one per
    episode, :func:`envs.tasks.reward_floor` of ``channel``), leaves a few candidates for
    ``m*`` (:func:`target_candidates`); the one that also explains the entry before it (its
    reward's distance to ``r_prev`` smallest, the first on a tie) is taken.  With one entry the
    channel's direction decides (forward: the largest candidate, backward: the smallest); with
    none (or no candidate) the current quantity is returned (no move)."""
    is_vel = T.IS_VELOCITY[channel]
    q_last = jnp.where(is_vel, ctx[..., -1, 4], ctx[..., -1, 3])
    q_prev = jnp.where(is_vel, ctx[..., -2, 4], ctx[..., -2, 3])
    d_last, d_prev = jnp.abs(ctx[..., -1, 2]), jnp.abs(ctx[..., -2, 2])
    floor = jnp.asarray(relative_floor, jnp.float32)
    cands, valid = target_candidates(q_last, d_last, floor)
    fit = jnp.where(valid, jnp.abs(T.scaled_error(cands, q_prev[..., None], floor[..., None]) - d_prev[..., None]), jnp.inf)
    two = jnp.take_along_axis(cands, jnp.argmin(fit, axis=-1)[..., None], axis=-1)[..., 0]
    forward = (channel == T.GOAL_FORWARD) | (channel == T.VELOCITY_FORWARD)
    one = jnp.where(forward, jnp.max(jnp.where(valid, cands, -jnp.inf), -1), jnp.min(jnp.where(valid, cands, jnp.inf), -1))
    est = jnp.where(mask[..., -2] > 0, two, one)
    return jnp.where((mask[..., -1] > 0) & jnp.any(valid, -1), est, quantity)


def target_candidates(q: jax.Array, d: jax.Array, relative_floor: jax.Array | float = 0.0) -> tuple[jax.Array, jax.Array]:
    """``(candidates, valid)`` (``(..., 4)``): the targets ``m`` with ``|m - q| / s(m) = d``.
    Plain reward (``s = 1``, where the floor is 0): ``q + d`` and ``q - d``.  Relative
    (``s = max(|m|, f)``, where the floor ``f > 0``): ``q +- d f`` where ``|m| <= f``, and
    ``q / (1 - d)``, ``q / (1 + d)`` where ``|m| >= f`` (``m - q = +-d |m|``); each is kept only
    where it solves the equation on its own side of the floor.  At the start (``q = 0``) every
    target beyond the floor gives ``d = 1``: only ``+-f``, the nearest targets that explain the
    reward, are kept, so a strict deployment moves off the start toward the channel's direction
    and reads the target once it has moved.  The floor is a number or one per entry of ``q``."""
    f = jnp.asarray(relative_floor, jnp.float32)
    plain = jnp.stack([q + d, q - d, q, q], -1)  # the last two: not candidates of the plain form
    c = jnp.stack([q + d * f, q - d * f, q / (1.0 - d), q / (1.0 + d)], -1)  # q / 0 at d = 1: not finite, not kept
    f = f[..., None]
    solves = jnp.isfinite(c) & (jnp.abs(T.scaled_error(c, q[..., None], f) - d[..., None]) <= 1e-4 * (1.0 + d[..., None]))
    side = jnp.concatenate([jnp.abs(c[..., :2]) <= f, jnp.abs(c[..., 2:]) >= f], -1)  # at |m| = f both forms agree
    return jnp.where(f > 0, jnp.nan_to_num(c), plain), jnp.where(f > 0, solves & side, jnp.array([True, True, False, False]))


class Decision(NamedTuple):
    """The high-level decision an episode holds until its stride ends (one entry per episode)."""

    magnitude: jax.Array  # m_t, the command's magnitude (the residual update, paper eq. `residual`)
    channel: jax.Array  # u, the command's SMAI channel
    steps_left: jax.Array  # low-level steps left in the stride k_t
    sbar_start: jax.Array  # (n, 2) the abstract state (x, vx) where the stride began
    stride_obs: jax.Array  # the stride predictor's input at the decision
    stride_act: jax.Array  # and its action (the stride it chose)


class TaskFilter(NamedTuple):
    """The authors' heuristics on the decoded task ("hysteresis", "goal_lock")."""

    executed: jax.Array  # the executed task (the decoded one after hysteresis and lock)
    candidate: jax.Array  # hysteresis: the task waiting to be executed (-1: none)
    count: jax.Array  # hysteresis: decisions in a row that decoded the candidate
    task_counts: jax.Array  # goal lock: (n, NUM_TASKS) executed tasks so far
    locked: jax.Array  # goal lock: the locked task (-1: none)


class Decoder(NamedTuple):
    """The meta module's VAE parameters the episodes decode with: fine-tuned by
    "finetune_decoder" during adaptation, else the frozen module's."""

    params: dict
    opt: optax.OptState


class StepCarry(NamedTuple):
    """The deployment scan's state after each low-level step (one episode per env)."""

    s: State  # body env state (batched)
    ctx: jax.Array  # (n, H, CONTEXT_WIDTH) the context window of (s_bar, r, s_bar') rows
    mask: jax.Array  # (n, H) its filled rows
    decision: Decision
    tasks: TaskFilter
    decoder: Decoder
    hl_step: jax.Array  # high-level decisions made so far per episode
    alive: jax.Array  # 1 until the body falls
    records: dict  # per high-level step: squared error, latent, stride, command, channel, ...
    stride: AgentState  # the stride predictor (the only part that learns, while adapting)
    buffer: replay.ReplayState  # its replay
    key: jax.Array
    t: jax.Array  # low-level steps so far
    env_steps: jax.Array


class RunResult(NamedTuple):
    stride: AgentState
    buffer: replay.ReplayState
    records: dict
    env_steps: jax.Array
    # the meta module's VAE parameters after the run: with "finetune_decoder" and adaptation,
    # the fine-tuned decoder (the next run's to use); otherwise the module's own
    vae_params: dict


class DeployProgram(NamedTuple):
    init_stride: Callable[[jax.Array], tuple[AgentState, replay.ReplayState]]
    # run(modules, stride_state, buffer, key, tasks, adapt, inferred=None, switches=None) -> RunResult;
    # ``inferred`` (a traced bool; None: ``cfg.target_source == "inferred"``) picks the target
    # source at run time, so both modes are one compiled program; ``switches`` (traced,
    # :func:`leak_switches`; None: ``cfg.leaks``) the leaks, so every protocol is one too
    run: Callable[..., RunResult]


class Modules(NamedTuple):
    """The frozen parts deployment is given."""

    meta: MetaModule
    controller: AgentState


def episode_tasks(key: jax.Array, tasks: TaskConfig, per_task: int, targets: jax.Array | None = None) -> T.Task:
    """``per_task`` episodes of each of the four tasks (task-major), targets drawn from the task
    ranges or given as ``targets`` ``(4, per_task)``."""
    ids = jnp.repeat(jnp.arange(T.NUM_TASKS, dtype=jnp.int32), per_task)
    if targets is None:
        targets = jax.vmap(lambda k, i: T.sample_target(k, i, tasks))(jax.random.split(key, ids.shape[0]), ids)
    return T.Task(ids, jnp.asarray(targets, jnp.float32).reshape(-1))


def target_table(targets: Sequence[Sequence[float]], per_task: int) -> jax.Array:
    """``(4, per_task)`` evaluation targets (:func:`episode_tasks`'s ``targets``): each task's
    given ones taken in turn by its episodes."""
    t = np.asarray(targets, np.float32)
    return jnp.asarray(t[:, np.arange(per_task) % t.shape[1]])


def controller_x(low_cfg: LowLevelConfig, cfg: DeployConfig) -> str:
    """How the controller sees x in deployment: as trained (``LowLevelConfig.x_observation``),
    or ``DeployConfig.controller_x``; hiding x on velocity channels fits a controller trained
    with "absolute" or "hidden_on_velocity" (their goal channels see x alike), not "relative"."""
    trained = low_cfg.x_observation
    if cfg.controller_x is None or cfg.controller_x == trained:
        return trained
    if trained != "absolute":
        raise ConfigError("deploy.controller_x", cfg.controller_x, f"None for a controller trained with x_observation={trained!r}")
    return cfg.controller_x


@functools.lru_cache(maxsize=16)
def make_deploy(meta_cfg: MetaConfig, low_cfg: LowLevelConfig, cfg: DeployConfig) -> DeployProgram:
    """The closed loop of a body (module docstring).  One program per config triple (frozen,
    hashable) in a process, as for :func:`remap_jax.low_level.make_low_level`."""
    validate(cfg)
    validate_deployable_meta(meta_cfg)
    x_mode = controller_x(low_cfg, cfg)
    HL, K = cfg.high_level_steps, cfg.max_stride
    max_low = HL * K
    body = envs.make_from_config(dataclasses.replace(low_cfg.env, horizon=max_low + 1))
    vae = V.make_vae(meta_cfg)
    policy = make_agent(2 + policy_latent_size(meta_cfg), 1, meta_cfg.sac)
    controller = make_agent(body.observation_size + 4, body.action_size, low_cfg.sac)
    s_cfg = SACConfig(hidden=cfg.stride_hidden, num_envs=1, batch_size=cfg.stride_batch, replay_size=cfg.stride_replay)
    stride = make_agent(STRIDE_OBS, 1, s_cfg)
    s_hp = SACHParams.default(gamma=0.0, lr_actor=1e-3, lr_critic=1e-3, lr_alpha=1e-3, target_entropy_scale=1.0)
    H = meta_cfg.context_len

    def floor(task_id):  # the contexts' reward in the form the module was trained on, per task
        return T.reward_floor(meta_cfg.env, task_id)

    v_lim = cfg.velocity_limit
    example = L.Transition(jnp.zeros(STRIDE_OBS), jnp.zeros(1), jnp.zeros(()), jnp.zeros(STRIDE_OBS), jnp.zeros(()), jnp.zeros(()))
    leak_index = {name: i for i, name in enumerate(LEAKS)}

    def decoder_opt(vae_params):
        return optax.multi_transform({"train": optax.adam(cfg.finetune_lr), "freeze": optax.set_to_zero()}, finetune_labels(vae_params))

    def init_stride(key: jax.Array) -> tuple[AgentState, replay.ReplayState]:
        return stride.init(key, s_hp), replay.init(example, cfg.stride_replay)

    def run(mods: Modules, st: AgentState, buf: replay.ReplayState, key: jax.Array, task: T.Task, adapt: bool, inferred=None,
            switches=None):  # fmt: skip
        n = task.task_id.shape[0]
        inferred = jnp.asarray(cfg.target_source == "inferred" if inferred is None else inferred)
        switches = leak_switches(cfg.leaks) if switches is None else jnp.asarray(switches)

        def on(name: str) -> jax.Array:
            return switches[leak_index[name]]

        stack = envs.wrap(body, n, horizon=max_low + 1, auto_reset=False)
        k_reset, key = jax.random.split(key)
        s0 = stack.reset_with_task(k_reset, task)
        rec = {"sq_error": jnp.zeros((n, HL)), "z": jnp.zeros((n, HL, meta_cfg.latent_dim)),
               "stride": jnp.zeros((n, HL), jnp.int32), "x": jnp.zeros((n, HL)), "vx": jnp.zeros((n, HL)), "command": jnp.zeros((n, HL)),
               "channel": jnp.zeros((n, HL), jnp.int32), "decoded": jnp.zeros((n, HL), jnp.int32),
               "executed": jnp.zeros((n, HL), jnp.int32),
               "fall_step": jnp.full((n,), -1, jnp.int32)}  # fmt: skip
        zf, zi, none = jnp.zeros((n,)), jnp.zeros((n,), jnp.int32), jnp.full((n,), -1, jnp.int32)
        tx = decoder_opt(mods.meta.vae_params)
        c0 = StepCarry(
            s=s0, ctx=jnp.zeros((n, H, V.CONTEXT_WIDTH)), mask=jnp.zeros((n, H)),
            decision=Decision(zf, zi, zi, jnp.zeros((n, 2)), jnp.zeros((n, STRIDE_OBS)), jnp.zeros((n, 1))),
            tasks=TaskFilter(zi, none, zi, jnp.zeros((n, T.NUM_TASKS)), none),
            decoder=Decoder(mods.meta.vae_params, tx.init(mods.meta.vae_params) if adapt else optax.EmptyState()),
            hl_step=zi, alive=jnp.ones((n,)), records=rec, stride=st, buffer=buf, key=key, t=jnp.int32(0), env_steps=jnp.int32(0),
        )  # fmt: skip
        true_id, true_target = task.task_id, task.target

        def write(table, hl, mask, v):
            """``table[e, hl[e]] = v[e]`` for the envs in ``mask`` (records per high-level step)."""
            rows, i = jnp.arange(n), jnp.minimum(hl, HL - 1)
            return table.at[rows, i].set(select(mask, v, table[rows, i]))

        def abstract(s):
            x, vx = stack.abstract_state(s)
            return jnp.stack([x, vx], -1)

        def finetune_step(c: StepCarry, z, a_high, sbar, need) -> StepCarry:
            """One Adam step of the decoder's task head on the cross-entropy of its logits against
            the true task, over the episodes deciding now ("finetune_decoder")."""

            def loss(p):
                logits = vae.apply(p, jax.lax.stop_gradient(z), a_high, sbar, method=V.VAE.decode)[2]
                ce = -jnp.take_along_axis(jax.nn.log_softmax(logits), true_id[:, None], -1)[:, 0]
                return jnp.sum(ce * need) / jnp.maximum(jnp.sum(need), 1)

            grads = jax.grad(loss)(c.decoder.params)
            updates, opt = tx.update(grads, c.decoder.opt, c.decoder.params)
            new = Decoder(optax.apply_updates(c.decoder.params, updates), opt)
            return c._replace(decoder=jax.tree_util.tree_map(lambda a, b: jnp.where(jnp.any(need), a, b), new, c.decoder))

        def decide(c: StepCarry, k_act) -> StepCarry:
            sbar = abstract(c.s)
            params, f, d = c.decoder.params, c.tasks, c.decision
            z, z_policy = posterior_z(vae, params, c.ctx, c.mask, meta_cfg, jax.random.fold_in(k_act, 1))
            seen = jnp.concatenate([policy_state(sbar, meta_cfg), policy_latent(vae, params, z_policy, meta_cfg)], -1)
            a_high = policy.act_deterministic(mods.meta.policy, seen)
            logits = vae.apply(params, z, a_high, sbar, method=V.VAE.decode)[2]
            decoded = jnp.argmax(logits, -1).astype(jnp.int32)
            need = (d.steps_left == 0) & (c.hl_step < HL)
            held = hysteresis_step(decoded, f.executed, f.candidate, f.count, cfg.task_switch_threshold, c.hl_step == 0)
            executed, candidate, count = jax.tree_util.tree_map(
                lambda h, o: jnp.where(on("hysteresis"), h, o), held, (decoded, f.candidate, f.count)
            )
            lock = goal_lock_step(executed, f.task_counts, f.locked, c.hl_step, cfg.lock_start_step, cfg.lock_ratio)
            executed, counts, locked = jax.tree_util.tree_map(
                lambda h, o: jnp.where(on("goal_lock"), h, o), lock, (executed, f.task_counts, f.locked)
            )
            u = executed if cfg.channel_source == "model" else true_id
            goal_executed = ~T.IS_VELOCITY[u]  # the magnitude is a position (no velocity clip) when the executed task is a goal
            u = jnp.where(on("route_goal") & goal_executed, true_id, u)
            q_u = stack.task_quantity(c.s, u)
            m_prev = jnp.where((c.hl_step == 0) | (u != d.channel), q_u, d.magnitude)
            m_star = jnp.where(inferred, infer_target(c.ctx, c.mask, u, q_u, floor(u)), true_target)
            m = residual_magnitude(m_prev, m_star, a_high[:, 0], ~goal_executed, v_lim)
            g = smai(u, m)
            p_obs = jnp.concatenate([g, q_u[:, None], (m - q_u)[:, None]], -1)
            p_act = stride.act(c.stride, p_obs, k_act) if adapt else stride.act_deterministic(c.stride, p_obs)
            k = stride_of(p_act, K)
            new = (Decision(m, u, k, sbar, p_obs, p_act), TaskFilter(executed, candidate, count, counts, locked))
            decision, tasks = select(need, new, (d, f))
            # the decoder's reading is scored in both channel sources (with "oracle" it is not acted on)
            rec = {
                **c.records,
                "z": write(c.records["z"], c.hl_step, need, z),
                "decoded": write(c.records["decoded"], c.hl_step, need, decoded),
                "executed": write(c.records["executed"], c.hl_step, need, tasks.executed),
            }
            c = c._replace(decision=decision, tasks=tasks, records=rec)
            if not adapt:
                return c
            return jax.lax.cond(on("finetune_decoder"), lambda c: finetune_step(c, z, a_high, sbar, need & (c.alive > 0)), lambda c: c, c)

        def body_fn(c: StepCarry) -> StepCarry:
            key, k_act, k_upd, k_ctl = jax.random.split(c.key, 4)
            c = decide(c._replace(key=key), k_act)
            d = c.decision
            running = c.hl_step < HL
            obs = controller_obs(x_mode, c.s.obs, d.channel, d.magnitude)  # (s, g = smai(u, m)), x as x_mode says
            action = jnp.where(
                on("stochastic_controller"), controller.act(mods.controller, obs, k_ctl), controller.act_deterministic(mods.controller, obs)
            )
            ns = stack.step(c.s, action)
            move = running & (c.alive > 0)
            s, alive, fall_step = step_or_hold(move, c.s, ns, c.alive, c.records["fall_step"], c.t)
            k_left = jnp.where(running, d.steps_left - 1, d.steps_left)
            close = running & (k_left == 0)
            # the end of a stride: context, records, the stride predictor's transition
            sbar1 = abstract(s)
            q_true = stack.task_quantity(s, true_id)
            r = -T.scaled_error(true_target, q_true, floor(true_id))  # the meta stage's reward form (T.task_reward)
            ctx, mask = select(close, V.push(c.ctx, c.mask, V.context_row(d.sbar_start, r, sbar1)), (c.ctx, c.mask))

            def put(name, v):
                return write(c.records[name], c.hl_step, close, v)

            k_used = stride_of(d.stride_act, K)  # the stride that just ended

            rec = {**c.records, "sq_error": put("sq_error", (true_target - q_true) ** 2),
                   "stride": put("stride", k_used), "x": put("x", sbar1[:, 0]), "vx": put("vx", sbar1[:, 1]),
                   "command": put("command", d.magnitude), "channel": put("channel", d.channel),
                   "fall_step": fall_step}  # fmt: skip
            q_u = stack.task_quantity(s, d.channel)
            p_rew = -jnp.abs(d.magnitude - q_u) - cfg.stride_cost * k_used
            st, buf = c.stride, c.buffer
            if adapt:
                tr = L.Transition(d.stride_obs, d.stride_act, p_rew, d.stride_obs, jnp.ones((n,)), jnp.zeros((n,)))
                buf = replay.add_masked(buf, tr, close)

                def upd(st):
                    k_s, k_u = jax.random.split(k_upd)
                    return stride.update(st, replay.sample(buf, k_s, cfg.stride_batch), s_hp, k_u)[0]

                st = jax.lax.cond(jnp.any(close) & (buf.size >= cfg.stride_batch), upd, lambda st: st, st)
            return c._replace(s=s, ctx=ctx, mask=mask, decision=d._replace(steps_left=k_left), hl_step=c.hl_step + close, alive=alive,
                              records=rec, stride=st,
                              buffer=buf, t=c.t + 1, env_steps=c.env_steps + jnp.sum(move).astype(jnp.int32))  # fmt: skip

        c = jax.lax.while_loop(lambda c: jnp.any(c.hl_step < HL) & (c.t < max_low), body_fn, c0)
        return RunResult(c.stride, c.buffer, {**c.records, "task_id": true_id, "target": true_target}, c.env_steps, c.decoder.params)

    return DeployProgram(init_stride, run)


def summarize(records: dict) -> dict:
    """The ``eval.json`` numbers (SPEC section 3) from records with a leading seed axis:
    ``sq_error (S, E, HL)``, ``decoded (S, E, HL)`` (the decoder's task at each high-level step),
    ``fall_step (S, E)`` (the low-level step at which an episode fell, -1 if it did not),
    ``task_id (S, E)``, ``target (S, E)``.  Scalars: means over episodes per
    seed, then mean (and ``*_std``) over seeds; per-task curves (MSE mean and std, the decoder's
    accuracy, and ``decoded_share``: the share of its high-level steps decoded as each task, in
    :data:`TASK_NAMES`' order, a row of the confusion matrix): over all episodes of all seeds.
    Records without ``decoded`` (a method with no task decoder, :mod:`remap_jax.baselines`)
    give no accuracy."""
    sq = np.asarray(records["sq_error"], np.float64)
    tid = np.asarray(records["task_id"])
    fall = np.asarray(records["fall_step"])
    decoded = "decoded" in records
    dec = np.asarray(records["decoded"]) if decoded else None
    cor = (dec == tid[..., None]).astype(np.float64) if decoded else None  # the decoder read the true task
    out: dict = {}

    def pooled(ids):
        m = np.isin(tid[0], ids)
        return sq[:, m, :].mean(axis=1)  # (S, HL)

    goal, vel = pooled(T.GOAL_IDS), pooled(T.VELOCITY_IDS)
    per_seed = {
        "goal_mse_mean": goal.mean(axis=1), "goal_mse_final": goal[:, -1],
        "vel_mse_mean": vel.mean(axis=1), "vel_mse_first10": vel[:, :10].mean(axis=1), "vel_mse_final": vel[:, -1],
        "fall_rate": (fall > 0).mean(axis=1), **({"task_accuracy": cor.mean(axis=(1, 2))} if decoded else {}),
    }  # fmt: skip
    for k, v in per_seed.items():
        out[k], out[f"{k}_std"] = float(v.mean()), float(v.std())
    fallen = fall[fall > 0]
    # low-level steps of the episodes' falls (the controller's training horizon is the scale)
    out["fall_step_quartiles"] = np.percentile(fallen, [25, 50, 75]).tolist() if fallen.size else None
    out["per_task"] = {}
    for i, name in enumerate(TASK_NAMES):
        m = tid[0] == i
        eps = sq[:, m, :].reshape(-1, sq.shape[-1])  # every episode of every seed
        out["per_task"][name] = {"targets": np.asarray(records["target"])[0, m].tolist(), "mse_per_step": eps.mean(axis=0).tolist(),
                                 "mse_std_per_step": eps.std(axis=0).tolist()}  # fmt: skip
        if decoded:
            acc = cor[:, m, :].reshape(-1, cor.shape[-1])
            share = [float(np.mean(dec[:, m, :] == j)) for j in range(len(TASK_NAMES))]
            out["per_task"][name] |= {"accuracy": float(acc.mean()), "accuracy_per_step": acc.mean(axis=0).tolist(), "decoded_share": share}
    return out
