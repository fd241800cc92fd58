"""A baseline trained on one body (or the simplified agent), as ``experiments/baseline_train.py``
runs it: the method's loop (:func:`remap_jax.baselines.pearl.make_train`) in jitted chunks,
``metrics.jsonl`` / TensorBoard after each, orbax checkpoints every ``checkpoint_every`` chunks
and before ``max_wall_s`` runs out, resume; then ``result.json`` (the training's own evaluation)
and ``eval.json``, the method scored as the deployment protocol scores ReMAP (the same task and
target draws, seeds and episodes per task, :func:`remap_jax.deploy.summarize`'s keys, and
``method``), which ``compare.py`` sets beside ReMAP's and the paper's rows."""

from __future__ import annotations

from pathlib import Path

import jax
import numpy as np

import envs
from remap_jax.baselines import pearl
from remap_jax.checkpoint import Checkpointer
from remap_jax.config import BaselineRunConfig, to_dict, validate
from remap_jax.deploy import episode_tasks, summarize, target_table
from remap_jax.env_train import tracking_metrics
from remap_jax.hparams import PearlStageHParams
from remap_jax.report import write_json
from remap_jax.runs.driver import resume_state, run_chunks
from remap_jax.runs.runlog import RunDir, device_name


def train(cfg: BaselineRunConfig, out: str | Path, seed: int = 0, resume: bool = False, max_wall_s: float | None = None,
          resume_step: int | None = None, targets: tuple[tuple[float, ...], ...] | None = None) -> dict:  # fmt: skip
    """The run of ``cfg`` into ``out``; returns steps, env steps, the final evaluation (one
    deterministic episode per env on fresh tasks: the return and the tracking error per step)
    and, once the run is finished, the protocol's numbers (``eval.json``; ``targets``: per task
    a tuple of targets, :func:`remap_jax.runs.deploy_eval.parse_targets`, or None: sampled)."""
    validate(cfg)
    out = Path(out)
    ck_config = to_dict(cfg)
    rd = RunDir(out, ck_config, resume=resume)
    hp = PearlStageHParams.default()
    env = envs.make_from_config(cfg.pearl.env)
    prog = pearl.make_train(lambda n, training: envs.wrap(env, n, auto_reset=training), cfg.pearl, tracking_metrics)
    init, chunk, evaluate = jax.jit(prog.init), jax.jit(prog.run_chunk, static_argnums=2), jax.jit(prog.evaluate)
    state = init(jax.random.PRNGKey(seed), hp)
    ck = Checkpointer(out / "checkpoints")
    state, start, wall_s = resume_state(ck, state, ck_config, resume, resume_step)

    def chunk_fn(state, c):
        state, m = chunk(state, hp, cfg.chunk_steps)
        ev = evaluate(state, jax.random.PRNGKey(10_000 + c))
        m = {k: float(v) for k, v in m.items()}
        return state, {**m, "eval_return": float(ev["return"]), "eval_tracking_error_final": float(ev["tracking_error_per_step"][-1]),
                       "env_steps": int(state.env_steps), "grad_steps": int(state.agent.agent.grad_steps)}  # fmt: skip

    state, chunks = run_chunks(
        state, chunk_fn, n_chunks=cfg.total_steps // cfg.chunk_steps, start=start // cfg.chunk_steps,
        steps_per_chunk=cfg.chunk_steps, rd=rd, ck=ck, config=ck_config, wall_s=wall_s,
        max_wall_s=max_wall_s, checkpoint_every=cfg.checkpoint_every, desc=f"{cfg.method} {cfg.pearl.env.name}",
        finite_keys=("critic_loss", "encoder_loss"), extra=lambda st: {"env_steps": int(st.env_steps)},
    )  # fmt: skip
    rd.close()
    ev = evaluate(state, jax.random.PRNGKey(99))
    result = {
        "method": cfg.method,
        "agent": cfg.pearl.env.name,
        "steps": chunks * cfg.chunk_steps,
        "env_steps": int(state.env_steps),
        "eval_return": float(ev["return"]),
        "eval_tracking_error": np.asarray(ev["tracking_error_per_step"]).tolist(),
    }
    write_json(out / "result.json", result)
    if result["steps"] == cfg.total_steps:
        result["eval"] = protocol_eval(cfg, state.agent, int(state.env_steps), seed, targets)
        write_json(out / "eval.json", result["eval"])
    return result


def protocol_eval(cfg: BaselineRunConfig, agent: pearl.PearlState, env_steps: int, seed: int, targets) -> dict:
    """The deployment protocol's numbers of a trained PEARL (:func:`remap_jax.baselines.pearl.make_eval`):
    ``deploy.seeds`` seeds (vmapped) of ``deploy.episodes_per_task`` episodes per task."""
    dcfg, per_task = cfg.deploy, cfg.deploy.episodes_per_task
    run = pearl.make_eval(cfg.pearl, 4 * per_task, dcfg.high_level_steps, cfg.record_every)
    table = None if targets is None else target_table(targets, per_task)

    def one_seed(key):
        k_t, k_r = jax.random.split(key)
        return run(agent, k_r, episode_tasks(k_t, cfg.pearl.env.tasks, per_task, table))

    rec = jax.tree_util.tree_map(np.asarray, jax.jit(jax.vmap(one_seed))(jax.random.split(jax.random.PRNGKey(seed), dcfg.seeds)))
    return {"agent": cfg.pearl.env.name, "method": cfg.method, "target_source": "task", "seeds": dcfg.seeds, "episodes_per_task": per_task,
            "horizon": dcfg.high_level_steps, "record_every": cfg.record_every, **summarize(rec), "env_steps": {"training": env_steps},
            "device": device_name(), "targets_given": targets is not None, "targets": None if targets is None else [list(t) for t in targets],
            "protocol": "baseline"}  # fmt: skip
