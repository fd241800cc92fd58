"""One body's SMAI controller trained under the curriculum, as ``experiments/low_level_train.py``
runs it (paper section `lowlevelpretrain`): :func:`remap_jax.low_level.make_low_level` in jitted
chunks until the curriculum has run its epochs or the env-step budget is spent, checkpoints and
resume, ``--continue-from`` a saved controller, and the end of a run (:func:`finish`: the
controller, its command evaluation and plots), which a group's members share."""

from __future__ import annotations

import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from remap_jax import plots
from remap_jax.checkpoint import Checkpointer
from remap_jax.config import CONTINUE_MAY_DIFFER, TASK_NAMES, LowLevelConfig, to_dict
from remap_jax.hparams import SACHParams
from remap_jax.low_level import (
    CONTROLLER,
    CommandSchedule,
    budget_spent,
    controller_record,
    evaluate_commands,
    load_controller,
    make_low_level,
    save_controller,
    training_done,
)
from remap_jax.report import write_json
from remap_jax.runs.driver import check_continuation, continuation, record_continuation, resume_state, run_chunks
from remap_jax.runs.runlog import RunDir
from remap_jax.sac.agent import AgentState
from remap_jax.sac.train import SACProgram, SACState

# fixed evaluation commands per channel (goal fwd, goal bwd, vel fwd, vel bwd)
FIXED_TARGETS = (3.0, -3.0, 2.0, -2.0)


def fixed_schedule(num_envs: int, steps: int) -> CommandSchedule:
    """Env ``i`` holds channel ``i % 4`` at its fixed target for the whole episode (four equal
    phases, so it shares the compiled rollout of :func:`switching_schedule`)."""
    ch = jnp.tile((jnp.arange(num_envs) % 4)[:, None], (1, 4)).astype(jnp.int32)
    return CommandSchedule(ch, jnp.asarray(FIXED_TARGETS)[ch], (jnp.arange(4) * (steps // 4)).astype(jnp.int32))


def switching_schedule(num_envs: int, steps: int) -> CommandSchedule:
    """Four phases per env cycling through the channels (goal 2 -> vel 1.5 -> goal -1 -> vel -1.5
    for env 0, shifted by one channel per env)."""
    order = jnp.array([0, 2, 1, 3])
    targets = jnp.array([2.0, -1.0, 1.5, -1.5])
    ch = order[(jnp.arange(num_envs)[:, None] + jnp.arange(4)[None]) % 4]
    return CommandSchedule(ch.astype(jnp.int32), targets[ch], (jnp.arange(4) * (steps // 4)).astype(jnp.int32))


def max_chunks(cfg: LowLevelConfig, env_steps: int = 0, start: int = 0) -> int:
    """Chunks the training needs at most, counting the ``start`` chunks already run: those of
    the curriculum (no episode ends early; one episode per env in flight when the last epoch
    completes) or of what is left of the env-step budget after ``env_steps`` (a resumed run's,
    or a continued one's, which count the saved controller's steps)."""
    steps = (cfg.epochs * cfg.rollouts_per_epoch + cfg.sac.num_envs) * max(cfg.curriculum.horizons)
    if cfg.max_env_steps:
        steps = min(steps, max(cfg.max_env_steps - env_steps, 0))
    return start + max(1, math.ceil(steps / (cfg.sac.num_envs * cfg.chunk_steps)) + 1)


def outcome(cfg: LowLevelConfig, epoch: int, env_steps: int) -> dict:
    """A body's training result fields: how far it got and whether (and why) it is over."""
    return {"epochs_done": epoch, "finished": bool(training_done(cfg, epoch, env_steps)),
            "budget_reached": bool(budget_spent(cfg.max_env_steps, env_steps)), "env_steps": env_steps}  # fmt: skip


def continued_env(cfg: LowLevelConfig, env_state, record: dict):
    """The batched env state with the curriculum at the saved controller's epoch (``record``:
    its ``controller.json``), and the episodes those epochs counted."""
    episodes = int(record["epochs"]) * cfg.rollouts_per_epoch
    info = env_state.info
    info = {
        **info,
        "episodes_total": jnp.full_like(info["episodes_total"], episodes),
        "epoch": jnp.full_like(info["epoch"], record["epochs"]),
    }
    return env_state.replace(info=info), episodes


def continue_from(prog: SACProgram, cfg: LowLevelConfig, state: SACState, directory: str | Path, record: dict) -> SACState:
    """``state`` with the agent of the controller in ``directory`` (``record``: its
    ``controller.json``), the curriculum at its epoch and the env-step count at its own plus
    this prefill."""
    agent = load_controller(directory, cfg, int(prog.stack.observation_size), int(prog.stack.unwrapped.action_size), CONTINUE_MAY_DIFFER)
    env_state, episodes = continued_env(cfg, state.env_state, record)
    return state._replace(agent=agent, env_state=env_state, env_steps=state.env_steps + int(record["env_steps"]),
                          episodes=state.episodes + episodes)  # fmt: skip


def train(
    cfg: LowLevelConfig, out: Path, seed: int = 0, resume: bool = False, max_wall_s: float | None = None, continue_dir: str | None = None,
    resume_step: int | None = None,
) -> dict:  # fmt: skip
    """The whole run of a config into ``out`` (``low_level_train.py`` parses its command line into
    it); ``continue_dir``: ``--continue-from``; ``resume_step``: ``--resume-step``."""
    if continue_dir is not None:
        continue_dir, record = controller_record(continue_dir)
        check_continuation(continue_dir, record, cfg)  # refused before anything is written
    rd = RunDir(out, cfg, resume=resume)
    hp = SACHParams.default()
    prog = make_low_level(cfg)
    init, chunk = jax.jit(prog.init), jax.jit(prog.run_chunk, static_argnums=2)
    state = init(jax.random.PRNGKey(seed), hp)
    ck = Checkpointer(out / "checkpoints")
    state, start, wall_s = resume_state(ck, state, to_dict(cfg), resume, resume_step)
    if continue_dir is not None and start == 0:
        state = continue_from(prog, cfg, state, continue_dir, record)
        record_continuation(out, continue_dir, record, cfg)

    def epoch_of(st) -> int:
        return int(st.env_state.info["epoch"][0])

    def chunk_fn(st, c):
        st, m = chunk(st, hp, cfg.chunk_steps)
        return st, {"env_steps": int(st.env_steps), "grad_steps": int(st.agent.grad_steps), "epoch": epoch_of(st),
                    "episodes": int(st.episodes), "horizon_mean": float(jnp.mean(st.env_state.info["horizon"])),
                    **{k: float(v) for k, v in m.items()}}  # fmt: skip

    def over(st) -> bool:
        return bool(training_done(cfg, epoch_of(st), int(st.env_steps)))

    if not over(state):
        first_chunk = start // cfg.chunk_steps
        state, _ = run_chunks(
            state, chunk_fn, n_chunks=max_chunks(cfg, int(state.env_steps), first_chunk), start=first_chunk, steps_per_chunk=cfg.chunk_steps,
            rd=rd, ck=ck,
            config=to_dict(cfg), wall_s=wall_s, max_wall_s=max_wall_s, checkpoint_every=cfg.checkpoint_every, desc=f"low-level {cfg.env.name}",
            finite_keys=("critic_loss",), extra=lambda st: {"env_steps": int(st.env_steps), "epoch": epoch_of(st)},
            stop=over,
        )  # fmt: skip
    rd.close()
    result = {"agent": cfg.env.name, **outcome(cfg, epoch_of(state), int(state.env_steps))}
    if (origin := continuation(out)) is not None:
        result["continued_from"] = origin
    return finish(prog, cfg, state.agent, out, result)


def finish(prog: SACProgram, cfg: LowLevelConfig, agent: AgentState, out: Path, result: dict, evaluate: bool = True) -> dict:
    """A run's end, also after a stop by --max-wall-s (``result["finished"]`` false: a partly
    trained controller is inspectable and deployable): ``out/controller/`` first (a run killed
    during the evaluation still leaves it), then ``eval_commands.json`` (``result`` plus the
    fixed and switching commands' errors; ``evaluate=False``: ``result`` alone, e.g. for a
    group's members before one is kept) and the plots from ``out/metrics.jsonl``."""
    save_controller(out / CONTROLLER.folder, cfg, agent, env_steps=result["env_steps"], epochs=result["epochs_done"],
                    obs_size=int(prog.stack.observation_size), act_size=int(prog.stack.unwrapped.action_size))  # fmt: skip
    if not evaluate:
        write_json(out / "eval_commands.json", result)
        plots.training_curves(out / "metrics.jsonl", out / "reward_curve.png", ["reward", "tracking_error", "epoch"], title=cfg.env.name)
        return result
    steps = min(cfg.env.horizon, 400)
    ev = jax.jit(lambda s, k, sch: evaluate_commands(prog, s, k, sch, steps))
    fixed = ev(agent, jax.random.PRNGKey(7), fixed_schedule(cfg.sac.num_envs, steps))
    switching = ev(agent, jax.random.PRNGKey(8), switching_schedule(cfg.sac.num_envs, steps))

    def per_channel(o):
        return {
            n: (None if not np.isfinite(v) else float(v)) for n, v in zip(TASK_NAMES, np.asarray(o["abs_error_per_channel"]), strict=True)
        }

    def final_error(o):
        err = np.abs(np.asarray(o["quantity"]) - np.asarray(o["target"]))[-20:]
        ch = np.asarray(o["channel"])[-20:]
        return {n: float(err[ch == i].mean()) if np.any(ch == i) else None for i, n in enumerate(TASK_NAMES)}

    dt = float(prog.stack.unwrapped.dt)
    result = {**result}
    result.update(
        fixed_commands={"targets": dict(zip(TASK_NAMES, FIXED_TARGETS, strict=True)), "abs_error_mean": per_channel(fixed),
                        "abs_error_last20": final_error(fixed), "fall_rate": float(1.0 - np.asarray(fixed["alive"])[-1].mean())},
        switching_commands={"abs_error_mean": per_channel(switching), "fall_rate": float(1.0 - np.asarray(switching["alive"])[-1].mean())},
        steps=steps, dt=dt,
    )  # fmt: skip
    write_json(out / "eval_commands.json", result)
    plots.training_curves(out / "metrics.jsonl", out / "reward_curve.png", ["reward", "tracking_error", "epoch"], title=cfg.env.name)
    plots.command_tracking(jax.tree_util.tree_map(np.asarray, switching), out / "command_tracking.png", dt=dt,
                           title=f"{cfg.env.name}: commands with switches")  # fmt: skip
    return result
