"""A baseline trained on one body (or the simplified agent), as ``experiments/baseline_train.py``
runs it: the method's loop (the context loop of PEARL, CEMRL and MELTS,
:func:`remap_jax.baselines.context.make_train`, or RL2's :func:`remap_jax.baselines.rl2.make_train`)
in jitted chunks, ``metrics.jsonl`` / TensorBoard after each, orbax checkpoints every ``checkpoint_every`` chunks and before ``max_wall_s`` runs
out, resume; then ``result.json`` and ``eval.json``, the method scored as the deployment
protocol scores ReMAP (the same task and target draws, seeds and episodes per task,
:func:`remap_jax.deploy.summarize`'s keys, and ``method``), which ``compare.py`` sets beside
ReMAP's and the paper's rows."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

import envs
from remap_jax.baselines import latent, pearl, rl2
from remap_jax.checkpoint import Checkpointer
from remap_jax.config import LATENT_METHODS, BaselineRunConfig, EnvConfig, to_dict, validate
from remap_jax.deploy import episode_tasks, summarize, target_table
from remap_jax.env_train import tracking_metrics
from remap_jax.hparams import MetaStageHParams, PearlStageHParams
from remap_jax.report import write_json
from remap_jax.runs.driver import resume_state, run_chunks
from remap_jax.runs.runlog import RunDir, device_name


class Method(NamedTuple):
    """A method's run: its env, first state, one chunk (state, chunk index) -> (state, metrics),
    the numbers of a final state for ``result.json``, and its protocol scorer with the part
    of the state it acts from."""

    env: EnvConfig
    state: Any
    chunk: Callable[[Any, int], tuple[Any, dict]]
    final: Callable[[Any], dict]
    scorer: Callable[[int, int, int], Callable]  # (episodes, records, record_every) -> run(acting, key, task)
    acting: Callable[[Any], Any]
    finite_keys: tuple[str, ...]


CONTEXT_METHODS: dict[str, Callable[[BaselineRunConfig], tuple[Any, Any, Any, tuple[str, ...]]]] = {
    # method -> (its module, its config, its hyperparameters, the metrics that must stay finite)
    "pearl": lambda cfg: (pearl, cfg.pearl, PearlStageHParams.default(), ("critic_loss", "encoder_loss")),
    **{
        name: (lambda cfg, name=name: (latent, getattr(cfg, name), MetaStageHParams.default(), ("critic_loss", "inference_loss")))
        for name in LATENT_METHODS
    },  # CEMRL, MELTS: one learner, each its own LatentConfig
}


def method(cfg: BaselineRunConfig, seed: int) -> Method:
    """``cfg.method``'s :class:`Method`."""
    key = jax.random.PRNGKey(seed)
    if cfg.method in CONTEXT_METHODS:  # the context loop: PEARL, CEMRL, MELTS
        module, mcfg, hp, finite = CONTEXT_METHODS[cfg.method](cfg)
        env = envs.make_from_config(mcfg.env)
        prog = module.make_train(lambda n, training: envs.wrap(env, n, auto_reset=training), mcfg, tracking_metrics)
        chunk, evaluate = jax.jit(prog.run_chunk, static_argnums=2), jax.jit(prog.evaluate)

        n_chunks = cfg.total_steps // cfg.chunk_steps

        def context_chunk(state, c):
            state, m = chunk(state, hp, cfg.chunk_steps)
            row = {
                **{k: float(v) for k, v in m.items()},
                "env_steps": int(state.env_steps),
                "grad_steps": int(state.agent.agent.grad_steps),
            }
            if (c + 1) % cfg.eval_every == 0 or c + 1 == n_chunks:  # a horizon's episode on every env: not after every chunk at scale
                ev = evaluate(state, jax.random.PRNGKey(10_000 + c))
                row |= {"eval_return": float(ev["return"]), "eval_tracking_error_final": float(ev["tracking_error_per_step"][-1])}
            return state, row

        def context_final(state):
            ev = evaluate(state, jax.random.PRNGKey(99))
            return {"eval_return": float(ev["return"]), "eval_tracking_error": np.asarray(ev["tracking_error_per_step"]).tolist()}

        scorer = lambda e, r, k: module.make_eval(mcfg, e, r, k)  # noqa: E731
        return Method(mcfg.env, jax.jit(prog.init)(key, hp), context_chunk, context_final, scorer, lambda s: s.agent, finite)
    env = envs.make_from_config(cfg.rl2.env)
    prog = rl2.make_train(lambda n: envs.wrap(env, n, auto_reset=False), cfg.rl2, tracking_metrics)
    n_updates = cfg.chunk_steps // cfg.rl2.rollout_len
    updates = jax.jit(lambda st: jax.lax.scan(lambda s, _: prog.update(s), st, None, length=n_updates))

    def rl2_chunk(state, c):
        state, m = updates(state)
        return state, {**{k: float(jnp.mean(v)) for k, v in m.items()}, "env_steps": int(state.env_steps), "updates": int(state.updates)}

    scorer = lambda e, r, k: rl2.make_eval(cfg.rl2, e, r, k)  # noqa: E731
    return Method(cfg.rl2.env, jax.jit(prog.init)(key), rl2_chunk, lambda s: {}, scorer, lambda s: s.params, ("policy_loss", "value_loss"))


def train(cfg: BaselineRunConfig, out: str | Path, seed: int = 0, resume: bool = False, max_wall_s: float | None = None,
          resume_step: int | None = None, targets: tuple[tuple[float, ...], ...] | None = None) -> dict:  # fmt: skip
    """The run of ``cfg`` into ``out``; returns steps, env steps, the method's final numbers
    (PEARL: its own evaluation, one deterministic episode per env on fresh tasks) and, once the
    run is finished, the protocol's numbers (``eval.json``; ``targets``: per task a tuple of
    targets, :func:`remap_jax.runs.deploy_eval.parse_targets`, or None: sampled)."""
    validate(cfg)
    out = Path(out)
    ck_config = to_dict(cfg)
    rd = RunDir(out, ck_config, resume=resume)
    m = method(cfg, seed)
    ck = Checkpointer(out / "checkpoints")
    state, start, wall_s = resume_state(ck, m.state, ck_config, resume, resume_step)
    state, chunks = run_chunks(
        state, m.chunk, n_chunks=cfg.total_steps // cfg.chunk_steps, start=start // cfg.chunk_steps,
        steps_per_chunk=cfg.chunk_steps, rd=rd, ck=ck, config=ck_config, wall_s=wall_s,
        max_wall_s=max_wall_s, checkpoint_every=cfg.checkpoint_every, desc=f"{cfg.method} {m.env.name}",
        finite_keys=m.finite_keys, extra=lambda st: {"env_steps": int(st.env_steps)},
    )  # fmt: skip
    rd.close()
    result = {
        "method": cfg.method,
        "agent": m.env.name,
        "steps": chunks * cfg.chunk_steps,
        "env_steps": int(state.env_steps),
        **m.final(state),
    }
    write_json(out / "result.json", result)
    if result["steps"] == cfg.total_steps:
        rows = (out / "metrics.jsonl").read_text().splitlines()
        wall = float(json.loads(rows[-1])["wall_s"]) if rows else 0.0  # the whole run's training seconds, resumes included
        result["eval"] = {**protocol_eval(cfg, m, m.acting(state), int(state.env_steps), seed, targets), "train_wall_s": wall}
        write_json(out / "eval.json", result["eval"])
    return result


def protocol_eval(cfg: BaselineRunConfig, m: Method, acting: Any, env_steps: int, seed: int, targets) -> dict:
    """The deployment protocol's numbers of a trained method (its ``make_eval``):
    ``deploy.seeds`` seeds (vmapped) of ``deploy.episodes_per_task`` episodes per task."""
    dcfg, per_task = cfg.deploy, cfg.deploy.episodes_per_task
    run = m.scorer(4 * per_task, dcfg.high_level_steps, cfg.record_every)
    table = None if targets is None else target_table(targets, per_task)

    def one_seed(key):
        k_t, k_r = jax.random.split(key)
        return run(acting, k_r, episode_tasks(k_t, m.env.tasks, per_task, table))

    rec = jax.tree_util.tree_map(np.asarray, jax.jit(jax.vmap(one_seed))(jax.random.split(jax.random.PRNGKey(seed), dcfg.seeds)))
    return {"agent": m.env.name, "method": cfg.method, "target_source": "task", "seeds": dcfg.seeds, "episodes_per_task": per_task,
            "horizon": dcfg.high_level_steps, "record_every": cfg.record_every, **summarize(rec), "env_steps": {"training": env_steps},
            "device": device_name(), "targets_given": targets is not None, "targets": None if targets is None else [list(t) for t in targets],
            "protocol": "baseline"}  # fmt: skip
