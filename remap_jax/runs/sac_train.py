"""SAC alone on one env, as ``experiments/sac_train.py`` runs it: :func:`remap_jax.env_train.make_env_train`
in jitted chunks, ``metrics.jsonl`` / TensorBoard after each, orbax checkpoints every
``checkpoint_every`` chunks and before ``max_wall_s`` runs out, resume, the final evaluation."""

from __future__ import annotations

from pathlib import Path

import jax
import numpy as np

from remap_jax.checkpoint import Checkpointer
from remap_jax.config import SACRunConfig, to_dict
from remap_jax.env_train import make_env_train
from remap_jax.hparams import SACHParams
from remap_jax.report import write_json
from remap_jax.runs.driver import resume_state, run_chunks
from remap_jax.runs.runlog import RunDir


def train(
    cfg: SACRunConfig, out: str | Path, seed: int = 0, resume: bool = False, max_wall_s: float | None = None,
    given: dict[str, float] | None = None, resume_step: int | None = None,
) -> dict:  # fmt: skip
    """The run of ``cfg`` into ``out`` with the SAC hyperparameters ``given`` (the defaults but
    for these; a resume must give the same); returns steps, env steps and the evaluation."""
    given = dict(given or {})
    out = Path(out)
    ck_config = {**to_dict(cfg), "hparams": given}  # a resume must use the same hyperparameters
    rd = RunDir(out, ck_config, resume=resume)
    write_json(out / "hparams.json", given)
    hp = SACHParams.default(**given)
    prog = make_env_train(cfg.env, cfg.sac, parallel=cfg.parallel)
    init, round_, evaluate = jax.jit(prog.init), jax.jit(prog.run_round, static_argnums=3), jax.jit(prog.evaluate)
    state = init(jax.random.PRNGKey(seed), hp)
    ck = Checkpointer(out / "checkpoints")
    state, start, wall_s = resume_state(ck, state, ck_config, resume, resume_step)

    def chunk_fn(state, c):
        state, m = round_(state, hp, jax.random.PRNGKey(10_000 + c), cfg.chunk_steps)
        m = {("eval_tracking_error_final" if k == "eval_tracking_error" else k): float(v) for k, v in m.items()}
        return state, {**m, "env_steps": int(state.env_steps), "grad_steps": int(state.agent.grad_steps)}

    state, chunks = run_chunks(
        state, chunk_fn, n_chunks=cfg.total_steps // cfg.chunk_steps, start=start // cfg.chunk_steps,
        steps_per_chunk=cfg.chunk_steps, rd=rd, ck=ck, config=ck_config, wall_s=wall_s,
        max_wall_s=max_wall_s, checkpoint_every=cfg.checkpoint_every, desc=f"SAC {cfg.env.name}", finite_keys=("critic_loss",),
        extra=lambda st: {"env_steps": int(st.env_steps)},
    )  # fmt: skip
    done_steps = chunks * cfg.chunk_steps
    rd.close()
    ev = evaluate(state, jax.random.PRNGKey(99))
    result = {
        "steps": done_steps,
        "env_steps": int(state.env_steps),
        "eval_return": float(ev["return"]),
        "eval_tracking_error": np.asarray(ev["tracking_error_per_step"]).tolist(),  # one transfer, not an op per element
    }
    return result
