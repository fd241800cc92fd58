"""Where a baseline's training time goes, as ``experiments/bench_baselines.py`` times it: each
part of a method's loop at a preset on a body, jitted apart and timed after its compiling call.

The context methods (PEARL, CEMRL, MELTS; :class:`remap_jax.baselines.context.ContextProgram`):

- ``posterior``: ``q(z | c)`` of every env's window (what each env step runs before it acts);
- ``env_step``: one vectorized step, the posterior included, no update;
- ``sample``: one replay batch with its contexts (``context_of``'s gathers);
- ``update``: one learner update (SAC on ``(s, z)`` and the method's encoder), its batch's
  sampling included;
- ``loop_step``: one step of the training loop (``steps``: an env step and its
  ``grad_updates_per_step`` updates);
- ``refit``: one refit of the learned prior (CEMRL, MELTS), which the loop runs every
  ``refit_every`` steps;
- ``evaluate``: the deterministic episode on every env that the driver runs after each chunk;
- with ``--seeds N``, ``loop_step_N_seeds``: the loop step of N training seeds as lanes of one
  vmapped program (``baseline_train.py --seeds N``), beside one seed's ``loop_step``.

RL2 (:class:`remap_jax.baselines.rl2.RL2Program`): ``rollout`` (``rollout_len`` steps of every
env) and ``update`` (a rollout and its PPO epochs).

Each part is scanned ``n`` times inside one call (so that one dispatch is not what is timed)
and its seconds per repeat are the median of ``repeats`` calls, each blocked until ready.
From them, ``chunk_s_estimate``: what a chunk of ``chunk_steps`` loop steps, its refits and
its evaluation should take.  Rows go to ``OUT/bench_baselines.json`` and, with ``--docs``,
a table to ``docs/benchmarks.md``."""

from __future__ import annotations

import argparse
import json
import statistics
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp

import envs
from remap_jax.baselines import rl2
from remap_jax.cli import RunArgs
from remap_jax.config import BaselineRunConfig, baseline_preset
from remap_jax.env_train import tracking_metrics
from remap_jax.report import BENCHMARKS, markdown_table, update_markdown_section, write_json
from remap_jax.runs.baseline_train import CONTEXT_METHODS
from remap_jax.runs.runlog import device_name, time_calls

COLUMNS = ["method", "part", "calls", "ms_per_call", "compile_s", "per_chunk", "share_of_chunk", "chunk_s_estimate"]


def timed(fn: Callable[[Any, jax.Array], Any], state: Any, repeats: int, seed: int) -> tuple[float, float]:
    """``(compile seconds, median seconds)`` of ``jax.jit(fn)(state, key)``: the benchmark
    scripts' timing loop (:func:`remap_jax.runs.runlog.time_calls`), each call with a key of its
    own, the keys made first (so that their ``fold_in`` is not timed)."""
    f = jax.jit(fn)
    keys = jax.block_until_ready([jax.random.fold_in(jax.random.PRNGKey(seed), i) for i in range(repeats + 1)])
    _, compile_s, times = time_calls(lambda _, i: f(state, keys[i]), None, repeats)
    return compile_s, statistics.median(times)


def repeated(one: Callable[[Any, jax.Array], Any], n: int, carries: bool) -> Callable[[Any, jax.Array], Any]:
    """``one(state, key)`` scanned ``n`` times with a key of its own each: a part that
    ``carries`` returns the next state, carried through the scan (the last one returned); one
    that does not returns an output, summed into a carried scalar (returned) so that it is not
    dead code, while the state stays a loop-invariant input of the scan (neither carried nor
    returned, so not copied; each call's key keeps the part itself from being
    loop-invariant)."""

    def run(state, key):
        keys = jax.random.split(key, n)
        if carries:
            return jax.lax.scan(lambda st, k: (one(st, k), None), state, keys)[0]

        def body(acc, k):
            return acc + sum(jnp.sum(jnp.asarray(x, jnp.float32)) for x in jax.tree_util.tree_leaves(one(state, k))), None

        return jax.lax.scan(body, jnp.float32(0.0), keys)[0]  # the state is not returned: no copy of it

    return run


def context_parts(cfg: BaselineRunConfig, seed: int, seeds: int = 1) -> tuple[Any, dict[str, tuple], dict[str, float]]:
    """The first state of ``cfg.method`` (a context method), its parts ``name -> (fn(state,
    key), calls per timed run[, the state it is timed on])``, and how often each runs in one
    chunk; with ``seeds > 1`` also ``loop_step_<seeds>_seeds``, the loop step of that many seeds
    vmapped, timed on their stacked states (none of a chunk)."""
    module, mcfg, hp, _ = CONTEXT_METHODS[cfg.method](cfg)
    env = envs.make_from_config(mcfg.env)
    prog = module.make_train(lambda n, training: envs.wrap(env, n, auto_reset=training), mcfg, tracking_metrics)
    state = jax.jit(prog.init)(jax.random.PRNGKey(seed), hp)
    batch, learner, n = mcfg.sac.batch_size, prog.learner, 10
    parts: dict[str, tuple] = {
        "posterior": (repeated(lambda st, k: learner.posterior(st.agent, st.ctx + 1e-6 * jax.random.uniform(k, ()), st.mask), n, False), n),
        "env_step": (repeated(lambda st, k: prog.env_step(st, k, False)[0], n, True), n),
        "sample": (repeated(lambda st, k: prog.sample_batch(st.buffer, k, batch), n, False), n),
        "update": (repeated(lambda st, k: st._replace(agent=learner.update(st.agent, prog.sample_batch(st.buffer, k, batch), hp, k)[0]), n, True), n),
        "loop_step": (lambda st, k: prog.steps(st._replace(key=k), hp, n), n),
        "evaluate": (lambda st, k: prog.evaluate(st, k), 1),
    }  # fmt: skip
    chunk = cfg.chunk_steps
    per_chunk = {"posterior": chunk, "env_step": chunk, "sample": chunk * mcfg.sac.grad_updates_per_step,
                 "update": chunk * mcfg.sac.grad_updates_per_step, "loop_step": chunk, "evaluate": 1}  # fmt: skip
    if prog.refit is not None:
        parts["refit"] = (lambda st, k: prog.refit(st._replace(key=k), hp), 1)
        per_chunk["refit"] = chunk // mcfg.refit_every
    if seeds > 1:  # the loop step of `seeds` training seeds as lanes of one vmapped program (baseline_train.py --seeds)
        lanes = jax.tree_util.tree_map(lambda x: jnp.stack([x] * seeds), state)
        one = jax.vmap(lambda st, k: prog.steps(st._replace(key=k), hp, n)[0], in_axes=(0, None))
        parts[f"loop_step_{seeds}_seeds"] = (one, n, lanes)  # timed on the lanes' state, not the one seed's
        per_chunk[f"loop_step_{seeds}_seeds"] = 0  # not a part of one seed's chunk
    return state, parts, per_chunk


def rl2_parts(cfg: BaselineRunConfig, seed: int) -> tuple[Any, dict[str, tuple], dict[str, float]]:
    """RL2's first state, its parts (a rollout; a rollout and its PPO epochs) and their counts
    in one chunk."""
    env = envs.make_from_config(cfg.rl2.env)
    prog = rl2.make_train(lambda n: envs.wrap(env, n, auto_reset=False), cfg.rl2, tracking_metrics)
    state = jax.jit(prog.init)(jax.random.PRNGKey(seed))
    per = cfg.chunk_steps // cfg.rl2.rollout_len
    return (
        state,
        {"rollout": (lambda st, k: prog.rollout(st), 1), "update": (lambda st, k: prog.update(st), 1)},
        {"rollout": per, "update": per},
    )


def bench_method(cfg: BaselineRunConfig, repeats: int, seed: int, seeds: int = 1) -> list[dict]:
    """One row per part of ``cfg.method``'s loop: ms per call, its compile seconds and its
    share of a chunk's estimate (the loop's steps, refits and evaluation); ``seeds`` (the
    context methods) adds the loop step of that many seeds vmapped."""
    state, parts, per_chunk = rl2_parts(cfg, seed) if cfg.method == "rl2" else context_parts(cfg, seed, seeds)
    rows = []
    for name, (fn, calls, *own) in parts.items():  # a part may bring its own state (the seeds' lanes)
        compile_s, s = timed(fn, own[0] if own else state, repeats, seed)
        rows.append({"method": cfg.method, "part": name, "calls": calls, "ms_per_call": 1e3 * s / calls, "compile_s": compile_s,
                     "per_chunk": per_chunk[name], "device": device_name()})  # fmt: skip
        print(f"{cfg.method:6s} {name:10s} {rows[-1]['ms_per_call']:10.3f} ms/call (compile {compile_s:6.1f} s)", flush=True)
    return with_shares(rows)


def with_shares(rows: list[dict]) -> list[dict]:
    """``rows`` of one method with ``chunk_s_estimate``, the seconds of a chunk (the context
    methods: its loop steps, refits and evaluation; RL2: its updates), and each part's
    ``share_of_chunk``, ``ms_per_call x per_chunk`` of it."""
    whole = ("update",) if rows[0]["method"] == "rl2" else ("loop_step", "refit", "evaluate")
    chunk_s = sum(r["ms_per_call"] * r["per_chunk"] for r in rows if r["part"] in whole) / 1e3
    return [{**r, "share_of_chunk": r["ms_per_call"] * r["per_chunk"] / 1e3 / chunk_s, "chunk_s_estimate": chunk_s} for r in rows]


def write_docs(rows: list[dict], preset: str, agent: str) -> str:
    table = markdown_table(rows, COLUMNS)
    dev = rows[0]["device"]
    update_markdown_section(
        BENCHMARKS,
        f"bench_baselines {dev} {preset} {agent}",
        f"### Where a baseline's chunk goes, {agent}, {dev} (`experiments/bench_baselines.py --preset {preset} --agent {agent}`)\n\n"
        f"`share_of_chunk`: of the chunk estimate, the loop's steps, refits and evaluation (parts inside `loop_step` are shares of it too).\n\n{table}\n",
        title="Benchmarks",
    )  # fmt: skip
    return table


def run(args: RunArgs, ns: argparse.Namespace) -> list[dict]:
    """The benchmark once its command line is read (``args``: the common flags, ``ns``: its own)."""
    if ns.docs_from:
        rows = json.loads(Path(ns.docs_from).read_text())
        print(write_docs(rows, args.preset, ns.agent))
        return rows
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows: list[dict] = []
    for m in ns.methods:
        cfg = baseline_preset(args.preset, m, ns.agent)
        rows += bench_method(cfg, ns.repeats, args.seed, ns.seeds)
        write_json(out / "bench_baselines.json", rows)
    print(markdown_table(rows, COLUMNS))
    if ns.docs:
        write_docs(rows, args.preset, ns.agent)
    return rows
