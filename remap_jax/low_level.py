"""Low-level SMAI controllers (paper section `lowlevelpretrain`): SAC on a vmapped MJX body whose
observation carries the command ``g = m * onehot(u)`` (eq. `smai_signal`), trained under the
curriculum of :mod:`remap_jax.curriculum`.

:class:`SMAIWrapper` goes around the batched training stack of :func:`envs.wrap`.  Per env and
inside the jitted step (``jnp.where``, never Python) it

* draws commands ``(u, m*)`` from the task suite, with velocity magnitudes scaled by
  ``alpha_e`` (eq. `curriculum_magnitude_scaling`), at every episode start, every ``Delta(e)``
  steps (eq. `curriculum_task_switch`) and, with probability ``perf_switch_prob``, as soon as
  ``|Phi_u(s) - m|`` is under ``perf_switch_threshold``;
* gives new episodes the horizon ``H(e)`` and, from ``E_rand`` on, a widened start ``p_rand``;
* pays ``-(Phi_u(s) - m)^2`` (or ``-|Phi_u(s) - m|``, or the authors' ``-|Phi_u(s) - m| / span``:
  :func:`command_span`) ``- action_cost |a|^2``, plus the near-target bonuses
  (:func:`near_bonus`), the progress toward a goal (:func:`goal_progress`) and ``healthy_bonus``
  per step alive for bodies that can fall (eq. `low_level_reward`).

The epoch is ``episodes finished // rollouts_per_epoch``, counted by the wrapper itself.  The
replay's next observation carries the command that was in force during the step; the new
observation carries the command of the next step.

:func:`evaluate_commands` runs a trained controller on explicit commands with switches and
reports per-channel tracking errors (used by ``low_level_train.py``); :func:`command_report`
scores it per command, held or switching (:data:`TEST_COMMANDS`, :data:`VALIDATION_COMMANDS`;
``eval_controller.py``, and the choice of a group's member on validation commands);
:func:`save_controller` / :func:`load_controller` store what deployment needs;
:func:`training_done` says when training ends (epochs or env-step budget).
"""

from __future__ import annotations

import envs._quiet  # noqa: F401  (before brax: its and mujoco.mjx's import-time noise)

# isort: split

import functools
import math
from collections.abc import Sequence
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import State, Wrapper

from envs import tasks as T
from envs.wrappers import select
from remap_jax import curriculum as C
from remap_jax import parallel
from remap_jax.checkpoint import FrozenSpec, check_config, find_record, read_record, restore_frozen, save_frozen, write_record
from remap_jax.config import TASK_NAMES, ConfigError, LowLevelConfig, from_dict, to_dict, validate
from remap_jax.env_train import make_env_train
from remap_jax.errors import DivergedError
from remap_jax.hparams import SACHParams
from remap_jax.sac.agent import AgentState, make_agent, optimizers
from remap_jax.sac.train import SACProgram

NUM_CHANNELS = T.NUM_TASKS


def smai(task_id: jax.Array, magnitude: jax.Array) -> jax.Array:
    """``g = m * e(u)`` over the ``K_g = 4`` channels (eq. `smai_signal`)."""
    return jax.nn.one_hot(task_id, NUM_CHANNELS, dtype=jnp.float32) * jnp.asarray(magnitude, jnp.float32)[..., None]


def controller_obs(mode: str, body_obs: jax.Array, task_id: jax.Array, magnitude: jax.Array) -> jax.Array:
    """The controller's observation: the body's, with its root x (entry 0) shown as ``mode``
    says (``LowLevelConfig.x_observation``), then the SMAI command ``g``.  ``"absolute"``: x as
    is; ``"hidden_on_velocity"``: 0 on velocity channels; ``"relative"``: 0 on velocity
    channels, ``x - m`` on goal channels (translation-invariant: no x the training never saw)."""
    if mode != "absolute":
        x = body_obs[..., 0]
        goal_x = x - magnitude if mode == "relative" else x
        body_obs = body_obs.at[..., 0].set(jnp.where(T.IS_VELOCITY[task_id], 0.0, goal_x))
    return jnp.concatenate([body_obs, smai(task_id, magnitude)], axis=-1)


def budget_spent(budget, env_steps):
    """Whether ``env_steps`` has reached the env-step budget ``budget`` (``cfg.max_env_steps``;
    0: none, never reached).  Elementwise on Python numbers, numpy or traced arrays, the budget
    as well (the group keeps its bodies' budgets as data, :mod:`remap_jax.low_level_group`)."""
    return (budget > 0) & (env_steps >= budget)


def training_done(cfg: LowLevelConfig, epoch, env_steps, budget=None):
    """Whether a controller's training is over: its curriculum has run ``cfg.epochs`` epochs or
    it has spent its env-step budget (:func:`budget_spent`; ``budget``: ``cfg.max_env_steps``
    unless given, the group passes its traced one).  Elementwise on Python numbers, numpy or
    traced arrays (the group freezes a body inside its jitted step with it, the drivers stop
    on it between chunks)."""
    return (epoch >= cfg.epochs) | budget_spent(cfg.max_env_steps if budget is None else budget, env_steps)


def near_bonus(tiers: tuple[tuple[float, float], ...], err: jax.Array) -> jax.Array:
    """The near-target bonus of ``err = Phi_u(s) - m``: the sum of the bonuses of the
    ``(radius, bonus)`` tiers with ``|err| < radius`` (``LowLevelConfig.goal_near_bonus``)."""
    return sum((b * (jnp.abs(err) < r) for r, b in tiers), jnp.zeros_like(err))


def goal_progress(before: jax.Array, after: jax.Array, magnitude: jax.Array, dt: float, cap: float) -> jax.Array:
    """The body's speed toward the goal ``m`` over a step from x ``before`` to ``after``:
    ``(|before - m| - |after - m|) / dt`` (m/s; negative away from it), clipped to ``+-cap``
    (``LowLevelConfig.goal_progress_cap``).  A potential-based term (potential ``-|x - m| / dt``):
    each metre toward the goal pays alike, whatever the distance."""
    return jnp.clip((jnp.abs(before - magnitude) - jnp.abs(after - magnitude)) / dt, -cap, cap)


def tracking_reward(cfg: LowLevelConfig, quantity, magnitude, action, terminated, can_fall: bool, span=1.0, is_velocity=False,
                    progress=0.0) -> jax.Array:  # fmt: skip
    """Eq. `low_level_reward` (``squared``), the absolute error, or the authors' relative error
    ``|Phi_u(s) - m| / span`` (``span``: :func:`command_span` of the command in force), minus the
    action cost, plus the near-target bonus of the command's channel (``is_velocity``),
    ``cfg.goal_progress`` x ``progress`` (:func:`goal_progress`) on goal channels, and the
    healthy bonus for bodies that can fall."""
    err = quantity - magnitude
    track = {"squared": lambda: -(err**2), "absolute": lambda: -jnp.abs(err), "relative": lambda: -jnp.abs(err) / span}[cfg.reward]()
    r = track - cfg.action_cost * jnp.sum(jnp.square(action), axis=-1)
    if cfg.goal_near_bonus or cfg.velocity_near_bonus:
        r = r + jnp.where(is_velocity, near_bonus(cfg.velocity_near_bonus, err), near_bonus(cfg.goal_near_bonus, err))
    if cfg.goal_progress:
        r = r + cfg.goal_progress * jnp.where(is_velocity, 0.0, progress)
    if can_fall:
        r = r + cfg.healthy_bonus * (1.0 - terminated)
    return r.astype(jnp.float32)


def command_span(cfg: LowLevelConfig, quantity: jax.Array, task: T.Task) -> jax.Array:
    """The ``relative`` reward's divisor for a command given when the tracked quantity of its
    channel is ``quantity``: ``|m|`` on velocity channels, the distance ``|m - x|`` still to
    go on goal channels (the authors' goal offset), at least ``cfg.relative_floor``."""
    span = jnp.where(T.IS_VELOCITY[task.task_id], jnp.abs(task.target), jnp.abs(task.target - quantity))
    return jnp.maximum(span, cfg.relative_floor).astype(jnp.float32)


class SMAIWrapper(Wrapper):
    """SMAI command + curriculum around a batched stack (see the module docstring).

    ``training=False`` (evaluation): commands at the episode start only, full velocity range,
    default resets; :func:`set_command` sets them explicitly.
    """

    def __init__(self, env: Wrapper, cfg: LowLevelConfig, training: bool = True):
        super().__init__(env)
        self.cfg, self.cur, self.training = cfg, cfg.curriculum, training
        self.num_envs = env.num_envs
        base = env.unwrapped
        self.base = base
        self.can_fall = bool(getattr(base, "can_fall", False))
        self.auto_reset = hasattr(env, "reset_mode")
        with jax.ensure_compile_time_eval():  # a body's dt is a constant of its model, also when built under a trace
            self.dt = float(base.dt)

    @property
    def observation_size(self) -> int:
        return int(self.env.observation_size) + NUM_CHANNELS

    def _epoch(self, episodes: jax.Array) -> jax.Array:
        if not self.training:
            return jnp.full_like(episodes, self.cfg.epochs)
        return episodes // self.cfg.rollouts_per_epoch

    def _draw(self, key: jax.Array, epoch: jax.Array) -> T.Task:
        """Per env a command from the task suite, velocity magnitudes scaled by ``alpha_e``."""
        task = jax.vmap(lambda k: T.sample_task(k, self.base.cfg.tasks))(key)
        scale = jnp.where(T.IS_VELOCITY[task.task_id], C.velocity_scale(self.cur, epoch), 1.0)
        return T.Task(task.task_id, task.target * scale)

    def _with_obs(self, s: State) -> State:
        return s.replace(obs=controller_obs(self.cfg.x_observation, s.info["body_obs"], s.info["task_id"], s.info["target"]))

    def set_command(self, state: State, task: T.Task) -> State:
        """Switch every env's command (``task`` fields of shape ``(num_envs,)``); an env whose
        command changes gets its span (:func:`command_span`) from where its body is now."""
        inner = self.env.set_task(state.replace(obs=state.info["body_obs"]), task)
        changed = (task.task_id != state.info["task_id"]) | (task.target != state.info["target"])
        span = jnp.where(changed, self._span(inner), state.info["command_span"])
        return self._with_obs(inner.replace(info={**inner.info, "body_obs": state.info["body_obs"], "command_span": span}))

    def _span(self, s: State) -> jax.Array:
        """:func:`command_span` of each env's command in ``s`` (at its body's present state)."""
        x, vx = self.env.abstract_state(s)
        return command_span(self.cfg, T.task_quantity(x, vx, s.info["task_id"]), T.Task(s.info["task_id"], s.info["target"]))

    def reset(self, rng: jax.Array) -> State:
        k_env, k_cmd, k_next = jax.random.split(rng, 3)
        s = self.env.reset(k_env)
        zeros = jnp.zeros((self.num_envs,), jnp.int32)
        epoch = self._epoch(zeros)
        s = self.env.set_task(s, self._draw(jax.random.split(k_cmd, self.num_envs), epoch))
        info = {**s.info, "body_obs": s.obs, "episodes_total": zeros, "epoch": epoch,
                "smai_key": jax.random.split(k_next, self.num_envs), "command_span": self._span(s)}  # fmt: skip
        if self.training:
            info["horizon"] = C.horizon(self.cur, epoch)
            if self.cfg.stagger_starts:  # first episodes of random length 1..H (LowLevelConfig.stagger_starts)
                k_stagger = jax.random.fold_in(k_next, 1)
                info["horizon"] = jax.random.randint(k_stagger, (self.num_envs,), 1, info["horizon"] + 1)
        s = self._with_obs(s.replace(info=info))
        return s.replace(info={**s.info, "last_obs": s.obs}) if "last_obs" in s.info else s

    def step(self, state: State, action: jax.Array) -> State:
        id_old, m_old = state.info["task_id"], state.info["target"]
        ns = self.env.step(state.replace(obs=state.info["body_obs"]), action)
        q = ns.metrics["task_quantity"]  # of the finished step, under the old command
        terminated = ns.done * (1.0 - ns.info["truncation"])
        progress = 0.0
        if self.cfg.goal_progress:  # x before the step and after it (q, x on the goal channels
            # where it counts; ns itself may be the next episode's start)
            x0 = self.env.abstract_state(state)[0]
            progress = goal_progress(x0, q, m_old, self.dt, self.cfg.goal_progress_cap)
        reward = tracking_reward(self.cfg, q, m_old, action, terminated, self.can_fall, state.info["command_span"], T.IS_VELOCITY[id_old],
                                 progress)  # fmt: skip
        done = ns.done > 0
        finished = jnp.sum(ns.done).astype(jnp.int32)
        if self.training:  # the curriculum's epoch counts the episodes of every data shard
            finished = parallel.total(finished, self.cfg.parallel)
        episodes = state.info["episodes_total"] + finished
        epoch = self._epoch(episodes)
        keys = jax.vmap(lambda k: jax.random.split(k, 4))(state.info["smai_key"])
        info = {**ns.info, "episodes_total": episodes, "epoch": epoch, "smai_key": keys[:, 0]}
        if self.training:
            tau = ns.info["steps"]  # steps taken in the current episode (0 after a restart)
            due = C.is_switch_step(self.cur, epoch, tau) & (tau > 0)
            close = jnp.abs(q - m_old) < self.cur.perf_switch_threshold
            lucky = jax.vmap(lambda k: jax.random.uniform(k))(keys[:, 1]) < self.cur.perf_switch_prob
            redraw = done | due | (close & lucky)
            info["horizon"] = jnp.where(done, C.horizon(self.cur, epoch), ns.info["horizon"])
        else:
            redraw = done
        new = self._draw(keys[:, 2], epoch)
        old = T.Task(ns.info["task_id"], ns.info["target"])
        task = select(redraw, new, old)
        ns = self.env.set_task(ns.replace(info=info), task).replace(metrics=ns.metrics)
        if self.training and self.auto_reset and self.cur.wide_reset_from >= 0:
            widen = done & C.wide_reset(self.cur, epoch)
            ns = jax.lax.cond(jnp.any(widen), lambda s: self._widen(s, widen, keys[:, 3]), lambda s: s, ns)
        # a new command's span from where the body is when it is given (after a widened reset)
        info = {**ns.info, "body_obs": ns.obs, "command_span": jnp.where(redraw, self._span(ns), state.info["command_span"])}
        if "last_obs" in info:  # the training stack's (auto-reset) record for the replay
            info["last_obs"] = controller_obs(self.cfg.x_observation, info["last_obs"], id_old, m_old)
        ns = ns.replace(reward=reward, info=info)
        return self._with_obs(ns)

    def _widen(self, s: State, mask: jax.Array, keys: jax.Array) -> State:
        moved = jax.vmap(lambda st, k: self.base.perturb_start(st, k, self.cur.wide_reset_x, self.cur.wide_reset_v))(s, keys)
        return s.replace(pipeline_state=select(mask, moved.pipeline_state, s.pipeline_state), obs=select(mask, moved.obs, s.obs))


@functools.lru_cache(maxsize=16)
def make_low_level(cfg: LowLevelConfig) -> SACProgram:
    """SAC on the SMAI-wrapped body (:func:`remap_jax.env_train.make_env_train`).

    One program per config (frozen, hashable) in a process: a second run with the same config
    (a resume, a test) gets the same functions, so jax's trace and compile caches serve it."""
    validate(cfg)
    return make_env_train(cfg.env, cfg.sac, wrap_stack=lambda stack, training: SMAIWrapper(stack, cfg, training), parallel=cfg.parallel)


class CommandSchedule(NamedTuple):
    """Explicit commands for evaluation: phase ``p`` holds ``(task_ids[..., p], targets[..., p])``
    from step ``starts[p]`` on (``starts[0] = 0``); leading axes are envs."""

    task_ids: jax.Array  # (num_envs, P) int32
    targets: jax.Array  # (num_envs, P) float32
    starts: jax.Array  # (P,) int32


def evaluate_commands(prog: SACProgram, agent_state: AgentState, key: jax.Array, schedule: CommandSchedule, steps: int) -> dict:
    """Deterministic rollout of the controller on ``schedule`` (no auto-reset; a fallen body
    keeps its last state).  Returns per step ``(steps, num_envs)`` arrays ``quantity``,
    ``target``, ``channel``, ``alive``, ``x``, ``vx`` and ``abs_error_per_channel`` (4,): the
    mean ``|Phi_u(s) - m|`` over alive steps of each channel (NaN for an unused channel)."""
    stack = prog.eval_stack

    def command_at(t):
        phase = jnp.sum(t >= schedule.starts) - 1
        return T.Task(schedule.task_ids[:, phase].astype(jnp.int32), schedule.targets[:, phase].astype(jnp.float32))

    def one(carry, t):
        s, alive = carry
        s = stack.set_command(s, command_at(t))
        ns = stack.step(s, prog.agent.act_deterministic(agent_state, s.obs))
        x, vx = stack.abstract_state(ns)
        out = {"quantity": ns.metrics["task_quantity"], "target": s.info["target"], "channel": s.info["task_id"], "alive": alive,
               "x": x, "vx": vx}  # fmt: skip
        return (ns, alive * (1.0 - ns.done)), out

    s0 = stack.reset(key)
    _, out = jax.lax.scan(one, (s0, jnp.ones(s0.done.shape)), jnp.arange(steps))
    err = jnp.abs(out["quantity"] - out["target"])
    per = []
    for c in range(NUM_CHANNELS):
        w = out["alive"] * (out["channel"] == c)
        per.append(jnp.where(jnp.sum(w) > 0, jnp.sum(w * err) / jnp.maximum(jnp.sum(w), 1.0), jnp.nan))
    out["abs_error_per_channel"] = jnp.stack(per)
    return out


Command = tuple[str, float]  # (task name, target): a goal in m or a velocity in m/s

# the fixed commands a controller is judged on (docs/results/low-level-controller-halfcheetah-cpu-preset.md), and
# validation commands apart from them, on which a group's member is chosen (never on the test ones)
TEST_COMMANDS: tuple[Command, ...] = (
    ("goal_forward", 3.0), ("goal_backward", -3.0), ("goal_forward", 7.0), ("goal_backward", -7.0),
    ("velocity_forward", 1.0), ("velocity_backward", -1.0), ("velocity_forward", 2.0), ("velocity_backward", -2.0),
    ("velocity_forward", 3.0), ("velocity_backward", -3.0),
)  # fmt: skip
VALIDATION_COMMANDS: tuple[Command, ...] = (
    ("goal_forward", 2.0), ("goal_backward", -2.0), ("goal_forward", 5.0), ("goal_backward", -5.0),
    ("velocity_forward", 1.5), ("velocity_backward", -1.5), ("velocity_forward", 2.5), ("velocity_backward", -2.5),
)  # fmt: skip
# the bar of the fixed-command test: mean |error| over the last 100 of 400 steps
TOLERANCE = {"goal": 0.15, "velocity": 0.25}
FINAL_STEPS = 100


def parse_command(text: str) -> Command:
    """``"goal_forward=3"`` -> ``("goal_forward", 3.0)``; the target must lie on the task's side."""
    name, sep, value = text.partition("=")
    if not sep or name not in TASK_NAMES:
        raise ConfigError("commands", text, f"TASK=TARGET with TASK one of {TASK_NAMES}")
    try:
        target = float(value)
    except ValueError:
        raise ConfigError("commands", text, "TASK=TARGET with a numeric target") from None
    forward = name.endswith("forward")
    if not math.isfinite(target) or (forward and target <= 0) or (not forward and target >= 0):
        raise ConfigError("commands", text, f"a finite target {'> 0' if forward else '< 0'} for {name}")
    return name, target


def command_schedule(commands: Sequence[Command], episodes: int, steps: int, switch_every: int = 0) -> CommandSchedule:
    """Episodes ``e`` of command ``c`` (env ``c * episodes + e``): the command held for
    ``steps`` steps, or with ``switch_every > 0`` cycling through ``commands`` from ``c`` on,
    one every ``switch_every`` steps."""
    n_c = len(commands)
    ids = jnp.asarray([TASK_NAMES.index(n) for n, _ in commands], jnp.int32)
    targets = jnp.asarray([t for _, t in commands], jnp.float32)
    phases = 1 if switch_every <= 0 else math.ceil(steps / switch_every)
    order = (jnp.repeat(jnp.arange(n_c), episodes)[:, None] + jnp.arange(phases)[None]) % n_c  # (envs, P)
    starts = jnp.arange(phases, dtype=jnp.int32) * max(switch_every, 0)
    return CommandSchedule(ids[order], targets[order], starts)


def command_report(rollout: dict, commands: Sequence[Command], episodes: int, switch_every: int = 0) -> dict:
    """Per-command scores of an :func:`evaluate_commands` rollout on :func:`command_schedule`:
    the mean ``|Phi_u(s) - m|`` over the episode (held) or over the command's phases
    (switching), over its last :data:`FINAL_STEPS` steps (of the episode, or of each phase),
    and the fall rate (episodes that ended by termination), each over the command's episodes and
    over the steps their body was up.  ``score``: the mean over commands of the final error in
    units of :data:`TOLERANCE`, plus 10 x the mean fall rate (lower is better; what a group's
    member is chosen by)."""
    q, tgt, alive = (np.asarray(rollout[k], np.float64) for k in ("quantity", "target", "alive"))
    err = np.abs(q - tgt)  # (steps, envs)
    steps = err.shape[0]
    phase_len = steps if switch_every <= 0 else switch_every
    in_phase = np.arange(steps) % phase_len
    final = in_phase >= max(phase_len - FINAL_STEPS, 0)
    rows = {}
    for c, (name, target) in enumerate(commands):
        envs = slice(c * episodes, (c + 1) * episodes) if switch_every <= 0 else slice(None)
        mine = np.isclose(tgt[:, envs], target) & (np.asarray(rollout["channel"])[:, envs] == TASK_NAMES.index(name))
        w = alive[:, envs] * mine

        def mean(mask, w=w, envs=envs):
            total = np.sum(w * mask)
            return float(np.sum(w * mask * err[:, envs]) / total) if total > 0 else None

        fallen = 1.0 - alive[-1, envs]
        kind = "velocity" if name.startswith("velocity") else "goal"
        rows[f"{name}={target:g}"] = {"task": name, "target": target, "abs_error_mean": mean(np.ones((steps, 1))),
                                      f"abs_error_last{FINAL_STEPS}": mean(final[:, None]), "fall_rate": float(np.mean(fallen)),
                                      "tolerance": TOLERANCE[kind]}  # fmt: skip
    finals = [r[f"abs_error_last{FINAL_STEPS}"] for r in rows.values()]
    ok = [f / r["tolerance"] for f, r in zip(finals, rows.values(), strict=True) if f is not None]
    falls = float(np.mean([r["fall_rate"] for r in rows.values()]))
    score = float(np.mean(ok + [1e3] * (len(finals) - len(ok)))) + 10.0 * falls  # 1e3: no body up in the final steps
    passed = all(f is not None and f <= r["tolerance"] for f, r in zip(finals, rows.values(), strict=True))
    return {"commands": rows, "score": score, "fall_rate": falls, "within_tolerance": passed, "steps": steps, "episodes": episodes,
            "switch_every": switch_every}  # fmt: skip


def evaluate_on_commands(
    prog: SACProgram, agent_state: AgentState, commands: Sequence[Command], steps: int, episodes: int = 4, switch_every: int = 0,
    key: jax.Array | None = None,
) -> tuple[dict, dict]:  # fmt: skip
    """``(command_report, rollout)`` of the controller on ``commands`` (``episodes`` envs each;
    ``prog`` must have been made for that many eval envs, :func:`make_low_level_eval`)."""
    sched = command_schedule(commands, episodes, steps, switch_every)
    key = jax.random.PRNGKey(11) if key is None else key
    out = jax.jit(lambda s, k, sc: evaluate_commands(prog, s, k, sc, steps))(agent_state, key, sched)
    out = jax.tree_util.tree_map(np.asarray, out)
    return command_report(out, commands, episodes, switch_every), out


def eval_config(cfg: LowLevelConfig, num_envs: int, steps: int) -> LowLevelConfig:
    """``cfg`` as an evaluation of ``num_envs`` envs runs it: episodes of at least ``steps``
    steps (the env's horizon raised if needed), a replay just big enough, one data shard and no
    budget (a controller's networks depend on none of these; controllers whose configs differ
    only there share one evaluation program)."""
    import dataclasses

    env = dataclasses.replace(cfg.env, horizon=max(cfg.env.horizon, steps))
    sac = dataclasses.replace(cfg.sac, num_envs=num_envs, replay_size=max(cfg.sac.batch_size, num_envs) * 2)
    sac = dataclasses.replace(sac, replay_size=sac.replay_size - sac.replay_size % num_envs + num_envs)
    one_shard = dataclasses.replace(cfg.parallel, data_shards=1)
    return dataclasses.replace(cfg, env=env, sac=sac, parallel=one_shard, max_env_steps=0)


def make_low_level_eval(cfg: LowLevelConfig, num_envs: int, steps: int) -> SACProgram:
    """A program of ``cfg``'s controller whose evaluation stack holds ``num_envs`` envs and
    whose episodes last at least ``steps`` steps (:func:`eval_config`)."""
    return make_low_level(eval_config(cfg, num_envs, steps))


# a run dir saves its controller in controller/, as params/ + controller.json
CONTROLLER = FrozenSpec("controller", "controller.json", "trained controller")


def save_controller(directory: str | Path, cfg: LowLevelConfig, agent_state: AgentState, **meta) -> Path:
    """The trained controller as deployment loads it: the agent state and ``controller.json``
    (its config and ``meta``: env steps, ...); a learner with a non-finite part is refused
    (:func:`check_finite`) before anything is written, so the controller saved there stays."""
    check_finite(agent_state, directory)
    return save_frozen(directory, CONTROLLER, agent_state, cfg, **meta)


def controller_record(directory: str | Path) -> tuple[Path, dict]:
    """The controller folder in ``directory`` (the folder itself or a run dir's ``controller/``)
    and its ``controller.json`` (config, epochs, env steps, observation and action sizes)."""
    return find_record(directory, CONTROLLER)


def load_controller(
    directory: str | Path, cfg: LowLevelConfig, obs_size: int, act_size: int, may_differ: tuple[str, ...] = ()
) -> AgentState:
    """The agent state saved by :func:`save_controller` (or :func:`save_compact_controller`)
    for ``cfg`` (checked against it, but for the fields in ``may_differ``)."""

    def template() -> AgentState:
        return make_agent(obs_size, act_size, cfg.sac).init(jax.random.PRNGKey(0), SACHParams.default())

    if (Path(directory) / COMPACT_FILE).exists():
        record = read_record(directory, CONTROLLER)
        check_config(record["config"], to_dict(cfg), f"controller {directory}", type(cfg), may_differ)
        with np.load(Path(directory) / COMPACT_FILE) as arrays:
            return from_compact(dict(arrays), template(), cfg)
    return restore_frozen(directory, CONTROLLER, template, cfg, may_differ)


def load_saved_controller(directory: str | Path, record: dict) -> tuple[LowLevelConfig, AgentState]:
    """``(config, agent state)`` of the controller in ``directory`` with its ``record``
    (:func:`controller_record`), at the config and sizes it was saved with."""
    cfg = from_dict(LowLevelConfig, record["config"])
    return cfg, load_controller(directory, cfg, int(record["obs_size"]), int(record["act_size"]))


# the compact form of a controller: its networks and statistics as one .npz (no optimiser state,
# no target critics), small enough to bring back from a GPU machine and to commit
COMPACT_FILE = "compact.npz"
COMPACT_PARTS = ("actor_params", "critic_params", "obs_stats", "log_alpha", "grad_steps")


def compact_arrays(state: AgentState, with_critic: bool = True) -> dict[str, np.ndarray]:
    """``{tree path: array}`` of the learner's :data:`COMPACT_PARTS` (the critics left out
    unless ``with_critic``: deployment needs only the actor and the statistics)."""
    parts = {k: getattr(state, k) for k in COMPACT_PARTS if with_critic or k != "critic_params"}
    return {jax.tree_util.keystr(p): np.asarray(x) for p, x in jax.tree_util.tree_leaves_with_path(parts)}


def check_finite(state: AgentState, directory: str | Path) -> None:
    """:class:`~remap_jax.errors.DivergedError`, naming the first leaf, where the learner's
    :data:`COMPACT_PARTS` (networks, statistics, temperature) hold a NaN or an infinity: a
    chunk's losses can be finite while its last actor update left the actor non-finite."""
    for path, x in jax.tree_util.tree_leaves_with_path({k: getattr(state, k) for k in COMPACT_PARTS}):
        x = np.asarray(x)
        if np.issubdtype(x.dtype, np.floating) and not np.all(np.isfinite(x)):
            n = x.size - int(np.isfinite(x).sum())
            raise DivergedError(
                f"controller {directory}: {jax.tree_util.keystr(path)} has {n} non-finite values; not saved (what is there is kept)"
            )


def from_compact(arrays: dict[str, np.ndarray], template: AgentState, cfg: LowLevelConfig) -> AgentState:
    """A learner from :func:`compact_arrays`: the saved parts into ``template`` (parts not saved,
    e.g. the critics, keep the template's), the targets equal to the critics, fresh Adam states.
    A saved array of another shape than the template's is an error that names it."""
    parts = {k: getattr(template, k) for k in COMPACT_PARTS}
    flat, treedef = jax.tree_util.tree_flatten_with_path(parts)
    leaves = []
    for path, x in flat:
        name = jax.tree_util.keystr(path)
        if name in arrays and np.shape(arrays[name]) != np.shape(x):
            raise ValueError(f"compact controller: {name} has shape {np.shape(arrays[name])}, the config's network needs {np.shape(x)}")
        leaves.append(jnp.asarray(arrays[name], jnp.result_type(x)) if name in arrays else x)
    parts = jax.tree_util.tree_unflatten(treedef, leaves)
    o_a, o_c, o_al = optimizers(SACHParams.default(), cfg.sac.flat_optimizer, cfg.sac.weight_decay)
    return template._replace(**parts, target_params=parts["critic_params"], actor_opt=o_a.init(parts["actor_params"]),
                             critic_opt=o_c.init(parts["critic_params"]), alpha_opt=o_al.init(parts["log_alpha"]))  # fmt: skip


def save_compact_controller(directory: str | Path, cfg: LowLevelConfig, agent_state: AgentState, with_critic: bool = True, **meta) -> Path:
    """The controller in its compact form: ``directory/compact.npz`` (:func:`compact_arrays`) and
    ``controller.json`` (config and ``meta``, with ``compact: true``); :func:`load_controller`
    reads it like a full one (Adam restarts, the targets start at the critics)."""
    check_finite(agent_state, directory)
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    tmp = d / f".{COMPACT_FILE}"
    with open(tmp, "wb") as f:
        np.savez_compressed(f, **compact_arrays(agent_state, with_critic))
    tmp.replace(d / COMPACT_FILE)
    write_record(d, CONTROLLER, cfg, compact=True, with_critic=with_critic, **meta)
    return d
