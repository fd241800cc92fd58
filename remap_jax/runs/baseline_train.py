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
from remap_jax.paper import PAPER_HALFCHEETAH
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


def seed_names(cfg: BaselineRunConfig, seed: int) -> list[str]:
    """The training seeds' names, ``seed<k>`` for ``k = seed .. seed + cfg.seeds - 1``."""
    return [f"seed{seed + i}" for i in range(cfg.seeds)]


def shared_count(x: Any) -> int:
    """A count every training seed shares (env steps, updates): the first seed's."""
    return int(np.asarray(x).reshape(-1)[0])


def seed_metrics(m: dict, names: list[str]) -> dict[str, float]:
    """One chunk's metrics, each ``(seeds, ...)`` (averaged over the rest): under its own name
    with one seed, under ``<seed>/<name>`` with several (as a group's members are logged)."""
    per = {k: np.asarray(v, np.float64).reshape(len(names), -1).mean(axis=1) for k, v in m.items()}
    if len(names) == 1:
        return {k: float(v[0]) for k, v in per.items()}
    return {f"{n}/{k}": float(v[i]) for k, v in per.items() for i, n in enumerate(names)}


def method(cfg: BaselineRunConfig, seed: int) -> Method:
    """``cfg.method``'s :class:`Method`: ``cfg.seeds`` training seeds (``seed``, ``seed + 1``,
    ...) as one vmapped program, every state with a leading seed axis."""
    keys = jnp.stack([jax.random.PRNGKey(seed + i) for i in range(cfg.seeds)])
    names = seed_names(cfg, seed)
    if cfg.method in CONTEXT_METHODS:  # the context loop: PEARL, CEMRL, MELTS
        module, mcfg, hp, finite = CONTEXT_METHODS[cfg.method](cfg)
        env = envs.make_from_config(mcfg.env)
        prog = module.make_train(lambda n, training: envs.wrap(env, n, auto_reset=training), mcfg, tracking_metrics)
        chunk = jax.jit(jax.vmap(prog.run_chunk, in_axes=(0, None, None)), static_argnums=2)
        evaluate = jax.jit(jax.vmap(prog.evaluate, in_axes=(0, None)))
        n_chunks = cfg.total_steps // cfg.chunk_steps

        def context_chunk(state, c):
            state, m = chunk(state, hp, cfg.chunk_steps)
            row = {
                **seed_metrics(m, names),
                "env_steps": shared_count(state.env_steps),
                "grad_steps": shared_count(state.agent.agent.grad_steps),
            }
            if (c + 1) % cfg.eval_every == 0 or c + 1 == n_chunks:  # a horizon's episode on every env: not after every chunk at scale
                ev = evaluate(state, jax.random.PRNGKey(10_000 + c))
                row |= seed_metrics({"eval_return": ev["return"], "eval_tracking_error_final": ev["tracking_error_per_step"][:, -1]}, names)
            return state, row

        def context_final(state):
            ev = evaluate(state, jax.random.PRNGKey(99))
            ret, err = np.asarray(ev["return"]), np.asarray(ev["tracking_error_per_step"])
            per_seed = {} if len(names) == 1 else {"eval_return_per_seed": dict(zip(names, ret.tolist(), strict=True))}
            return {"eval_return": float(ret.mean()), "eval_tracking_error": err.mean(axis=0).tolist(), **per_seed}

        scorer = lambda e, r, k: module.make_eval(mcfg, e, r, k)  # noqa: E731
        init = jax.jit(jax.vmap(prog.init, in_axes=(0, None)))(keys, hp)
        return Method(mcfg.env, init, context_chunk, context_final, scorer, lambda s: s.agent, _per_seed(finite, names))
    env = envs.make_from_config(cfg.rl2.env)
    prog = rl2.make_train(lambda n: envs.wrap(env, n, auto_reset=False), cfg.rl2, tracking_metrics)
    n_updates = cfg.chunk_steps // cfg.rl2.rollout_len
    updates = jax.jit(jax.vmap(lambda st: jax.lax.scan(lambda s, _: prog.update(s), st, None, length=n_updates)))

    def rl2_chunk(state, c):
        state, m = updates(state)
        return state, {**seed_metrics(m, names), "env_steps": shared_count(state.env_steps), "updates": shared_count(state.updates)}

    scorer = lambda e, r, k: rl2.make_eval(cfg.rl2, e, r, k)  # noqa: E731
    return Method(cfg.rl2.env, jax.jit(jax.vmap(prog.init))(keys), rl2_chunk, lambda s: {}, scorer, lambda s: s.params,
                  _per_seed(("policy_loss", "value_loss"), names))  # fmt: skip


def _per_seed(keys: tuple[str, ...], names: list[str]) -> tuple[str, ...]:
    """The metric names :func:`seed_metrics` logs ``keys`` under."""
    return keys if len(names) == 1 else tuple(f"{n}/{k}" for k in keys for n in names)


def train(cfg: BaselineRunConfig, out: str | Path, seed: int = 0, resume: bool = False, max_wall_s: float | None = None,
          resume_step: int | None = None, targets: tuple[tuple[float, ...], ...] | None = None) -> dict:  # fmt: skip
    """The run of ``cfg`` into ``out`` (``cfg.seeds`` training seeds from ``seed``, vmapped);
    returns steps, env steps (a seed's), the method's final numbers (its own evaluation, one
    deterministic episode per env on fresh tasks, averaged over the seeds) and, once the run is
    finished, the protocol's numbers (``eval.json``, every seed's records pooled, and with
    several seeds each one's in ``<seed>/eval.json``; ``targets``: per task a tuple of targets,
    :func:`remap_jax.runs.deploy_eval.parse_targets`, or None: sampled)."""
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
        finite_keys=m.finite_keys, extra=lambda st: {"env_steps": shared_count(st.env_steps)},
    )  # fmt: skip
    rd.close()
    names = seed_names(cfg, seed)
    result = {
        "method": cfg.method,
        "agent": m.env.name,
        "steps": chunks * cfg.chunk_steps,
        "env_steps": shared_count(state.env_steps),
        **({} if len(names) == 1 else {"train_seeds": names}),
        **m.final(state),
    }
    write_json(out / "result.json", result)
    if result["steps"] == cfg.total_steps:
        rows = (out / "metrics.jsonl").read_text().splitlines()
        wall = float(json.loads(rows[-1])["wall_s"]) if rows else 0.0  # the whole run's training seconds, resumes included
        pooled, each = protocol_eval(cfg, m, m.acting(state), shared_count(state.env_steps), seed, targets, names)
        result["eval"] = {**pooled, "train_wall_s": wall}
        if len(names) > 1:
            for n, e in each.items():
                write_json(out / n / "eval.json", {**e, "train_wall_s": wall})
        write_json(out / "eval.json", result["eval"])
    return result


def protocol_eval(cfg: BaselineRunConfig, m: Method, acting: Any, env_steps: int, seed: int, targets,
                  names: list[str]) -> tuple[dict, dict[str, dict]]:  # fmt: skip
    """The deployment protocol's numbers of a trained method (its ``make_eval``): every
    training seed of ``acting`` (a leading axis, ``names``) scored on the same ``deploy.seeds``
    seeds (vmapped) of ``deploy.episodes_per_task`` episodes per task, the same task and target
    draws.  Returns the numbers of all seeds' records pooled (``*_std`` over every pair of a
    training and a deployment seed; with several training seeds, ``per_train_seed``: each
    one's headline numbers) and each training seed's own."""
    dcfg, per_task = cfg.deploy, cfg.deploy.episodes_per_task
    run = m.scorer(4 * per_task, dcfg.high_level_steps, cfg.record_every)
    table = None if targets is None else target_table(targets, per_task)
    keys = jax.random.split(jax.random.PRNGKey(seed), dcfg.seeds)

    def one_seed(a, key):
        k_t, k_r = jax.random.split(key)
        return run(a, k_r, episode_tasks(k_t, m.env.tasks, per_task, table))

    rec = jax.jit(jax.vmap(lambda a: jax.vmap(lambda k: one_seed(a, k))(keys)))(acting)
    rec = jax.tree_util.tree_map(np.asarray, rec)  # (training seeds, deployment seeds, ...)
    common = {"agent": m.env.name, "method": cfg.method, "target_source": "task", "seeds": dcfg.seeds, "episodes_per_task": per_task,
              "horizon": dcfg.high_level_steps, "record_every": cfg.record_every, "env_steps": {"training": env_steps},
              "device": device_name(), "targets_given": targets is not None, "targets": None if targets is None else [list(t) for t in targets],
              "protocol": "baseline", "train_seeds": names}  # fmt: skip
    each = {n: {**summarize(jax.tree_util.tree_map(lambda x, i=i: x[i], rec)), **common, "train_seeds": [n]} for i, n in enumerate(names)}
    pooled = {**summarize(jax.tree_util.tree_map(lambda x: x.reshape(-1, *x.shape[2:]), rec)), **common}
    if len(names) > 1:
        pooled["per_train_seed"] = {n: {k: e[k] for k in (*PAPER_HALFCHEETAH, "fall_rate")} for n, e in each.items()}
    return pooled, each
